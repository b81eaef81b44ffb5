"""The parity contract: replay an open-loop action sequence and return EvoGym-shaped numpy arrays."""
from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.envs.env import Env, layout_for_offset
from misco_jax.sim.scene import Capacity

CHUNK = 50  # env steps per compiled call; episodes of any length reuse the one program

_PROGRAMS: dict = {}  # (task, capacity, precision) -> jitted chunk runner, so repeated replays reuse it


def _chunk_runner(env: Env):
    key = (env.task_name, env.capacity, env.precision)
    if key not in _PROGRAMS:
        pr = env.robot_points

        def run(state, actions, params):
            def one(st, a):
                obs, st, reward, terminated, info = env.step_no_reset(st, a, params)
                out = dict(pos=st.sim.pos, vel=st.sim.vel, obs=obs, reward=reward, terminated=terminated,
                           overflow=info["contact_overflow"])
                return st, out
            return jax.lax.scan(one, state, actions)

        _PROGRAMS[key] = jax.jit(run)
    return _PROGRAMS[key]


def replay(task, body, actions, *, start=None, package_offset=None, precision="float64",
           capacity: Capacity | None = None) -> dict:
    """Run `actions` (T, n_act) open loop in `task` from reset and return what EvoGym would report.

    Returns unpadded numpy arrays in EvoGym's point order and sim units: robot_pos and robot_vel
    (T'+1, 2, n), obs (T'+1, d), reward (T',), terminated (T',) and, for tasks with a box,
    package_pos (T'+1, 2, 12); T' <= T stops at the first terminated step, as EvoGym's episode does.
    float64 runs inside `jax.enable_x64(True)`, so it works whether or not the caller enabled x64."""
    ctx = jax.enable_x64(True) if precision == "float64" else contextlib.nullcontext()
    with ctx:
        env = Env(task, capacity or Capacity(), precision)
        params = env.make_params(body, start=start)
        acts = np.asarray(actions, dtype=np.float64)
        n_act = int(params.body.n_actuators)
        if acts.ndim != 2 or acts.shape[1] != n_act:
            raise ValueError(f"actions must have shape (T, {n_act}) for this body ({n_act} actuators), "
                             f"got {acts.shape}")
        if package_offset is not None:
            layout = layout_for_offset(env, package_offset)
        else:
            layout = int(env.draw_layout(jax.random.PRNGKey(0)))
        obs0, state = env.reset_to_layout(layout, params)
        T = acts.shape[0]
        padded = np.ones((T + (-T) % CHUNK, env.action_size))
        padded[:T, :n_act] = acts
        runner = _chunk_runner(env)
        outs = []
        done_at = None
        for c0 in range(0, max(T, 1) if T else 0, CHUNK):
            state, out = runner(state, jnp.asarray(padded[c0:c0 + CHUNK], env.dtype), params)
            out = jax.tree.map(np.asarray, out)
            outs.append(out)
            term = np.nonzero(out["terminated"][: max(0, T - c0)])[0]
            if len(term):
                done_at = c0 + int(term[0]) + 1
                break
        steps = done_at if done_at is not None else T
        cat = {k: np.concatenate([o[k] for o in outs])[:steps] if outs else None for k in
               ("pos", "vel", "obs", "reward", "terminated", "overflow")}
        n = int(params.body.n_robot_points)
        pr = env.robot_points
        pos0 = np.asarray(state.sim.pos if False else params.body.robot_init)
        first_pos = np.concatenate([np.asarray(env._initial_state(layout, params).sim.pos)[None]]
                                   + ([cat["pos"]] if steps else []))
        first_vel = np.concatenate([np.zeros_like(first_pos[:1])] + ([cat["vel"]] if steps else []))
        mask = np.asarray(env.obs_mask(params))
        obs = np.concatenate([np.asarray(obs0)[None]] + ([cat["obs"]] if steps else []))[:, mask]
        result = {
            "robot_pos": np.transpose(first_pos[:, :n], (0, 2, 1)),
            "robot_vel": np.transpose(first_vel[:, :n], (0, 2, 1)),
            "obs": obs,
            "reward": cat["reward"] if steps else np.zeros(0),
            "terminated": cat["terminated"] if steps else np.zeros(0, bool),
        }
        if env.task.has_package:
            result["package_pos"] = np.transpose(first_pos[:, pr:], (0, 2, 1))
        if steps and cat["overflow"].any():
            raise RuntimeError("a contact buffer overflowed during the replay; results would not be exact. "
                               "Replay again with a larger Capacity(pairs=..., contacts=...)")
        return result
