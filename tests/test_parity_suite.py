"""Parity of the further EvoGym tasks (docs/evogym.md#the-further-tasks) with EvoGym 2.0.0: one recorded
case per task, trimmed to 100 steps (tests/data/parity_suite, made by tests/data/make_parity_subset.py).

The full replay of every recorded case (`-m parity_full`, not run by CI) needs the full recorded sets
(not shipped; see CONTRIBUTING.md): it reads the folder named by MISCO_PARITY_DIR (an optional
development input, see REFERENCE below) and skips where it is missing."""

import glob
import os

import numpy as np
import pytest

import misco_jax
from conftest import DATA, FIRST_NINE
from misco_jax.envs import observations as ob

CASES = sorted(glob.glob(os.path.join(DATA, "parity_suite", "*.npz")))


def _replay(ref):
    kw = {k: tuple(int(x) for x in ref[k]) for k in ("start", "package_offset", "goals") if k in ref.files}
    return misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"], **kw)


def _errors(ref, got):
    """The drifts `misco_jax.parity` measures: over the first 50 steps, and the reward up to the last snapshot
    before a point reaches the ill-conditioned y = 0 plane (its `_horizon`)."""
    names = [str(n) for n in ref["object_names"]] if "object_names" in ref.files else []
    moving = [f"object_pos__{n}" for n in names] + (["package_pos"] if "package_pos" in ref.files else [])
    lows = [ref["robot_pos"][:, 1].min(axis=1)] + [ref[k][:, 1].min(axis=1) for k in moving]
    below = np.flatnonzero(np.minimum.reduce(lows) < 0.0)
    h = int(below[0]) if len(below) else len(ref["robot_pos"])
    r = {
        "pos_short": np.abs(got["robot_pos"][:51] - ref["robot_pos"][:51]).max(),
        "vel_short": np.abs(got["robot_vel"][:51] - ref["robot_vel"][:51]).max(),
        "obs_reset": np.abs(got["obs"][0] - ref["obs"][0]).max(),
        "obs_short": np.abs(got["obs"][1:51] - ref["obs"][1:51]).max(),
        "reward": abs(got["reward"][: h - 1].sum() - ref["reward"][: h - 1].sum()),
        "length_match": len(got["reward"]) == len(ref["reward"]),
    }
    for n in names:
        r[f"obj:{n}"] = np.abs(got["objects"][n][:51] - ref[f"object_pos__{n}"][:51]).max()
    if names:
        r["obj_short"] = max(r[f"obj:{n}"] for n in names)
    return r


@pytest.fixture(scope="module")
def results():
    return {os.path.basename(p): _errors(np.load(p), _replay(np.load(p))) for p in CASES}


def test_subset_has_one_case_per_further_task():
    tasks = [str(np.load(p)["task"]) for p in CASES]
    assert len(tasks) == len(set(tasks))
    assert set(tasks) == set(misco_jax.TASKS) - set(FIRST_NINE)
    assert sum(os.path.getsize(p) for p in CASES) < 2 * 1024 * 1024


def test_further_tasks_track_evogym_to_storage_precision(results):
    # the references are float32 (~3e-8 at these magnitudes); the bounds leave room above that
    for case, r in results.items():
        assert r["length_match"], (case, r)
        assert r["pos_short"] < 1e-6, (case, r)
        assert r["vel_short"] < 1e-5, (case, r)
        assert r["obs_reset"] < 1e-6, (case, r)  # the t = 0 orientation artefact included
        assert r["obs_short"] < 1e-5, (case, r)
        assert r["reward"] < 1e-6, (case, r)
        assert r.get("obj_short", 0.0) < 1e-6, (case, r)


def test_moving_objects_are_returned_in_their_own_point_order():
    ref = np.load(os.path.join(DATA, "parity_suite", "Thrower-v0__s0__sine.npz"))
    got = _replay(ref)
    assert set(got["objects"]) == {"package"}
    assert got["objects"]["package"].shape == ref["object_pos__package"].shape
    np.testing.assert_array_equal(got["objects"]["package"], got["package_pos"])


def test_every_object_of_a_large_scene_is_returned():
    ref = np.load(os.path.join(DATA, "parity_suite", "Traverser-v0__s1__sine.npz"))
    got = misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"][:3])
    assert sorted(got["objects"]) == sorted(str(n) for n in ref["object_names"])  # 27 blocks
    for n in ref["object_names"]:
        assert got["objects"][str(n)].shape[1:] == ref[f"object_pos__{n}"].shape[1:]


def test_bit_for_bit_with_evogyms_float64():
    # EvoGym's own float64 positions of every robot and moving object (tests/data/make_evogym_bits.py).
    # Bit-identity needs contact in EvoGym's tree-walk order (the pairs sorted by `walk_keys`, a robot's
    # self-pairs met twice, each hit as six updates), its double-normalised contact directions, gravity
    # added before the contact forces, and no XLA regrouping of either. Before those, the first bit
    # differed within 2-40 steps on most cases (DEVELOPERS.md, "Parity").
    bits = np.load(os.path.join(DATA, "evogym_bits.npz"))
    cases = sorted({k.split("/")[0] for k in bits.files})
    assert len(cases) == 5
    for case in cases:
        sub = "parity" if os.path.exists(os.path.join(DATA, "parity", case + ".npz")) else "parity_suite"
        ref = np.load(os.path.join(DATA, sub, case + ".npz"))
        names = [k.split("/")[1] for k in bits.files if k.startswith(case + "/")]
        steps = bits[f"{case}/robot"].shape[0] - 1
        got = misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"][:steps])
        for n in names:
            mine = got["robot_pos"] if n == "robot" else got["objects"][n]
            np.testing.assert_array_equal(mine, bits[f"{case}/{n}"], err_msg=f"{case} {n}")


def test_fixed_corners_of_a_soft_bridge_stay_put_and_the_rest_sags():
    from misco_jax.sim.scene import immobile_points
    from misco_jax.sim.body import compile_object

    ref = np.load(os.path.join(DATA, "parity_suite", "BridgeWalker-v0__s0__sine.npz"))
    got = misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"][:20])
    bridge = got["objects"]["new_object_2"]  # (T+1, 2, 320)
    obj = misco_jax.make("BridgeWalker-v0").world.dynamic_objects[0]
    fixed = immobile_points(compile_object(obj.grid, obj.connections))
    assert fixed.sum() == 182 and (~fixed).sum() == 138  # docs/evogym.md#reference-counts-and-golden-numbers
    np.testing.assert_array_equal(bridge[:, :, fixed], np.broadcast_to(bridge[:1, :, fixed], bridge[:, :, fixed].shape))
    assert np.abs(bridge[-1, 1, ~fixed] - bridge[0, 1, ~fixed]).max() > 1e-3  # the spans sag from t = 0


def test_wingspan_alias_and_goals_argument():
    assert misco_jax.make("WingspanMaximizer-v0").task.name == "WingspanMazimizer-v0"
    ref = np.load(CASES[0])
    with pytest.raises(ValueError, match="goals"):
        misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"][:2], goals=(30, 40))


def _gift_wrap_area(p):
    """EvoGym's own hull (docs/evogym.md#hull-area-and-extents): gift wrapping from the lowest-index
    leftmost point, then the shoelace formula."""
    start = int(np.flatnonzero(p[:, 0] == p[:, 0].min())[0])
    hull, cur = [start], start
    for _ in range(len(p)):
        cand = 0
        for k in range(1, len(p)):
            u, v = p[cand] - p[cur], p[k] - p[cur]
            side = u[0] * v[1] - u[1] * v[0]
            if cand == cur or np.all(p[cand] == p[cur]) or side < 0:
                cand = k
        if cand == start:
            break
        hull.append(cand)
        cur = cand
    else:
        raise AssertionError("gift wrapping did not close")
    v = p[hull]
    return 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])


def test_hull_area_matches_gift_wrapping_with_padding_and_collinear_points():
    import jax

    area = jax.jit(ob.hull_area)
    rng = np.random.default_rng(0)
    cap = 40
    for trial in range(30):
        k = int(rng.integers(4, cap))
        if trial % 2:  # lattice points: many collinear ones, as an undeformed body has
            p = rng.integers(0, 6, (k, 2)).astype(np.float64) * 0.1
            p[:4] = [[0, 0], [0.5, 0], [0.5, 0.5], [0, 0.5]]
            p = p[np.sort(np.unique(p, axis=0, return_index=True)[1])]  # distinct, as a body's points are
            k = len(p)
        else:
            p = rng.normal(size=(k, 2))
        padded = np.concatenate([p, np.repeat(p[:1] * 0 + 9.0, cap - k, axis=0)])  # padding far outside
        got = float(area(padded, np.arange(cap) < k))
        assert abs(got - _gift_wrap_area(p)) < 1e-12, (trial, got)


# ------------------------------------------------------------------------------------------------
# the full replay of every recorded case (`python -m pytest -m parity_full tests/test_parity_suite.py`;
# not run by CI: about 18 minutes on 2 cores), held to the strict parity level's per-task medians;
# MISCO_PARITY_DIR names the folder of recorded sets (optional; the default is a development layout)

REFERENCE = os.environ.get(
    "MISCO_PARITY_DIR", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference")
)
FULL = sorted(glob.glob(os.path.join(REFERENCE, "evogym-trajectories*", "*.npz")))
STRICT_MEDIANS = {"pos_short": 1e-6, "obs_short": 1e-5, "obj_short": 1e-5, "reward": 1e-4}


def _full_tasks():
    return sorted({os.path.basename(p).split("__")[0] for p in FULL if not os.path.basename(p).startswith("drop")})


@pytest.mark.parity_full
@pytest.mark.parametrize("task", _full_tasks() or ["(no reference folder)"])
def test_full_replay_meets_the_strict_medians(task):
    if not FULL:
        pytest.skip(f"no recorded cases under {REFERENCE} (set MISCO_PARITY_DIR)")
    rows = [
        _errors(ref, _replay(ref)) for ref in (np.load(p) for p in FULL if os.path.basename(p).startswith(task + "__"))
    ]
    missed = []
    for key, limit in STRICT_MEDIANS.items():
        vals = [r[key] for r in rows if key in r]
        if vals and np.median(vals) > limit:
            missed.append((key, float(np.median(vals))))
    assert missed == [], missed
