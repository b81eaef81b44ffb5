"""The parity contract: replay an open-loop action sequence and return EvoGym-shaped numpy arrays."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.envs.env import Env, layout_for_offset
from misco_jax.envs.tasks import draw_goals
from misco_jax.sim.numerics import with_x64
from misco_jax.sim.scene import Capacity, moving_objects

CHUNK = 50  # env steps per compiled call; episodes of any length reuse the one program

_PROGRAMS: dict = {}  # (task, capacity, precision, physics) -> jitted chunk runner, so repeated replays reuse it


def _chunk_runner(env: Env):
    key = (env.task_name, env.capacity, env.precision, env.physics)
    if key not in _PROGRAMS:

        def run(state, actions, params):
            def one(st, a):
                obs, st, reward, terminated, info = env.step_no_reset(st, a, params)
                out = dict(
                    pos=st.sim.pos,
                    vel=st.sim.vel,
                    obs=obs,
                    reward=reward,
                    terminated=terminated,
                    overflow=info["contact_overflow"],
                )
                return st, out

            return jax.lax.scan(one, state, actions)

        _PROGRAMS[key] = jax.jit(run)
    return _PROGRAMS[key]


@with_x64
def replay(
    task,
    body,
    actions,
    *,
    start=None,
    package_offset=None,
    goals=None,
    precision="float64",
    capacity: Capacity | None = None,
    physics: str = "exact",
) -> dict:
    """Run `actions` (T, n_act) open loop in `task` from reset and return what EvoGym would report.

    Returns unpadded numpy arrays in EvoGym's point order and sim units: robot_pos and robot_vel
    (T'+1, 2, n), obs (T'+1, d), reward (T',), terminated (T',) and, for tasks with movable objects,
    objects {name: (T'+1, 2, m)} (each in its own EvoGym point order) and package_pos (T'+1, 2, m), all
    of them together; T' <= T stops at the first terminated step, as EvoGym's episode does. `goals`
    fixes BidirectionalWalker-v0's goal list (voxel x positions, as a recorded case stores them); other
    tasks take none.
    `physics` is "exact" by default (EvoGym's bits, the parity contract); "fast" replays in the fast
    physics.
    It runs with JAX's 64-bit types on (`with_x64`), so it works whether or not the caller enabled x64."""
    env = Env(task, capacity or Capacity(), precision, physics)
    if goals is not None and env.task.init_memo is not draw_goals:
        raise ValueError(f"{task} draws no goals at reset, so replay takes no goals=")
    params = env.make_params(body, start=start)
    acts = np.asarray(actions, dtype=np.float64)
    n_act = int(params.body.n_actuators)
    if acts.ndim != 2 or acts.shape[1] != n_act:
        raise ValueError(f"actions must have shape (T, {n_act}) for this body ({n_act} actuators), got {acts.shape}")
    if package_offset is not None:
        layout = layout_for_offset(env, package_offset)
    else:
        layout = int(env.draw_layout(jax.random.PRNGKey(0)))
    obs0, state = env.reset_to_layout(layout, params, goals=goals)
    init_pos = np.asarray(state.sim.pos)
    T = acts.shape[0]
    padded = np.ones((T + (-T) % CHUNK, env.action_size))
    padded[:T, :n_act] = acts
    runner = _chunk_runner(env)
    outs, steps = [], T
    for c0 in range(0, T, CHUNK):
        state, out = runner(state, jnp.asarray(padded[c0 : c0 + CHUNK], env.dtype), params)
        outs.append(jax.tree.map(np.asarray, out))
        term = np.nonzero(outs[-1]["terminated"][: T - c0])[0]
        if len(term):  # EvoGym's episode ends at the first terminated step
            steps = c0 + int(term[0]) + 1
            break

    def series(name, first):
        rest = [o[name] for o in outs]
        return np.concatenate(([first[None]] if first is not None else []) + rest)[: steps + (first is not None)]

    n = int(params.body.n_robot_points)
    pos = series("pos", init_pos)
    vel = series("vel", np.zeros_like(init_pos))
    result = {
        "robot_pos": np.transpose(pos[:, :n], (0, 2, 1)),
        "robot_vel": np.transpose(vel[:, :n], (0, 2, 1)),
        "obs": series("obs", np.asarray(obs0))[:, np.asarray(env.obs_mask(params))],
        "reward": series("reward", None) if outs else np.zeros(0),
        "terminated": series("terminated", None) if outs else np.zeros(0, bool),
    }
    if env.task.has_package:
        moving = np.transpose(pos[:, env.robot_points :], (0, 2, 1))
        result["package_pos"] = moving
        result["objects"] = {  # EvoGym's global order, each object in its own point order
            m.obj.name: moving[:, :, m.start - env.robot_points : m.start - env.robot_points + m.topo.n_points]
            for m in moving_objects(env.world, env.capacity)
        }
    if outs and series("overflow", None).any():
        raise RuntimeError(
            "a cell box spanned more voxels than the contact window holds (a cell box over "
            "twice a voxel wide; the clamps hold a cell to about 0.18); results would not be exact. Replay again with "
            "a larger Capacity(window=...)"
        )
    return result
