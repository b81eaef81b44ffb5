"""Record Catcher-v0 reference trajectories from the real EvoGym 2.0.0, one per package layout.

Development only: this script imports `evogym`, which users and CI never have (see DEVELOPERS.md,
"Side-by-side comparisons with the real EvoGym", for how to build it). Its output,
`tests/data/catcher_layouts.npz`, is what gets committed.

Catcher-v0 draws its layout at every reset with `ox = random.randint(-6, 4)` then
`oy = random.randint(0, 5)` from Python's global `random` (evogym/envs/manipulate.py,
`CatchSmallRect.random_init`). This script forces each of the 11 x 6 = 66 offsets in turn by replacing
the `random` module seen by `evogym.envs.manipulate` with a stub whose `randint` returns the wanted
values, then checks that the package's initial points sit at voxel (21 + ox, 41 + oy) and that EvoGym's
`offsetx/offsety` are the forced ones.

For every layout, in float64 (nothing is cast), with the golden body of
docs/evogym.md#reference-counts-and-golden-numbers and the open-loop actions
`a[t, i] = 1.1 + 0.5 sin(0.3 t + i)` (t = 0..T-1, T = 50), it stores:

    body          (5, 5) int64           the robot
    actions       (T, 13) float64        the actions (the same for every layout)
    offsets       (66, 2) int64          (dx, dy), as `misco_jax.replay(..., package_offset=(dx, dy))` takes it,
                                         in misco_jax's layout order (dx in -6..4 outer, dy in 0..5 inner)
    obs           (66, T+1, 79) float64  observations, reset one first
    reward        (66, T) float64
    terminated    (66, T) bool
    package_pos   (66, T+1, 2, 12) float64  package points, sim units (object_pos_at_time)
    robot_pos     (66, T+1, 2, 36) float64  robot points, sim units

Rerun (from the repository root, with EvoGym importable; takes about a minute):

    python tests/data/make_catcher_layouts.py            # writes tests/data/catcher_layouts.npz
"""

from __future__ import annotations

import itertools
import os
import sys

import numpy as np

BODY = np.array([[1, 1, 1, 1, 1], [2, 2, 2, 2, 4], [3, 3, 2, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 4, 4]])
STEPS = 50
OFFSETS_X = range(-6, 5)
OFFSETS_Y = range(0, 6)
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "catcher_layouts.npz")


class _ForcedRandom:
    """Stands in for the `random` module inside evogym.envs.manipulate: randint returns queued values."""

    def __init__(self):
        self.queue: list[int] = []

    def randint(self, lo, hi):
        v = self.queue.pop(0)
        assert lo <= v <= hi, (lo, hi, v)
        return v


def main() -> None:
    import gymnasium as gym
    import evogym.envs  # noqa: F401  (registers the tasks)
    from evogym.envs import manipulate

    forced = _ForcedRandom()
    manipulate.random = forced

    n_act = int(np.isin(BODY, (3, 4)).sum())
    t = np.arange(STEPS)[:, None]
    actions = 1.1 + 0.5 * np.sin(0.3 * t + np.arange(n_act)[None, :])

    forced.queue = [0, 0]  # the layout drawn by the constructor; every reset below draws again
    env = gym.make("Catcher-v0", body=BODY)
    u = env.unwrapped

    rec = {k: [] for k in ("offsets", "obs", "reward", "terminated", "package_pos", "robot_pos")}
    for ox, oy in itertools.product(OFFSETS_X, OFFSETS_Y):
        forced.queue = [ox, oy]
        obs0, _ = env.reset()
        assert not forced.queue and (u.offsetx, u.offsety) == (ox, oy)
        pkg0 = u.object_pos_at_time(u.get_time(), "package")
        # the 3 x 2 package's corners: voxel x in [21 + ox, 24 + ox], y in [41 + oy, 43 + oy]
        np.testing.assert_allclose(pkg0.min(axis=1), np.array([21 + ox, 41 + oy]) * 0.1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pkg0.max(axis=1), np.array([24 + ox, 43 + oy]) * 0.1, rtol=0, atol=1e-12)

        obs, rew, term = [obs0], [], []
        pkg, rob = [pkg0], [u.object_pos_at_time(u.get_time(), "robot")]
        for a in actions:
            o, r, te, tr, _ = env.step(a)
            obs.append(o)
            rew.append(r)
            term.append(te)
            pkg.append(u.object_pos_at_time(u.get_time(), "package"))
            rob.append(u.object_pos_at_time(u.get_time(), "robot"))
            if te:
                raise RuntimeError(f"layout {(ox, oy)} terminated (unstable) at a step < {STEPS}")
        rec["offsets"].append((ox, oy))
        rec["obs"].append(np.asarray(obs, dtype=np.float64))
        rec["reward"].append(np.asarray(rew, dtype=np.float64))
        rec["terminated"].append(np.asarray(term, dtype=bool))
        rec["package_pos"].append(np.asarray(pkg, dtype=np.float64))
        rec["robot_pos"].append(np.asarray(rob, dtype=np.float64))
        print(
            f"layout ({ox:+d}, {oy}): package com y {rec['package_pos'][-1][-1][1].mean():.4f} after {STEPS} steps",
            file=sys.stderr,
        )
    env.close()

    data = {k: np.asarray(v) for k, v in rec.items()}
    assert data["obs"].dtype == np.float64 and data["package_pos"].dtype == np.float64
    np.savez_compressed(OUT, body=BODY.astype(np.int64), actions=actions, **data)
    print(f"wrote {OUT}: " + ", ".join(f"{k} {v.shape}" for k, v in np.load(OUT).items()))


if __name__ == "__main__":
    main()
