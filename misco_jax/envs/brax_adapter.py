"""A misco-jax env as a `brax.envs.Env`, for brax's trainers (an optional extra: `pip install -e ".[brax]"`).

    from misco_jax.envs.brax_adapter import to_brax
    from brax.training.agents.ppo import train as brax_ppo

    env = to_brax(misco_jax.make("Walker-v0"), body)
    make_policy, params, metrics = brax_ppo.train(environment=env, num_timesteps=..., episode_length=500, ...)

One body per adapter (brax trains one environment); the body is data inside it. brax's actions live in
[-1, 1] and map linearly onto EvoGym's [0.6, 1.6] (padded action slots stay at the rest length). brax's
wrappers end episodes at `episode_length`; use the task's `env.max_steps` for EvoGym's limit. The
simulator keeps float64 state, so run brax's training under `jax.enable_x64(True)`. Importing this
module imports brax, with the messages that MuJoCo's optional back ends print on import kept quiet;
nothing else in misco-jax imports brax.
"""

from __future__ import annotations

import contextlib
import functools
import io

import jax.numpy as jnp

from misco_jax.envs.env import ACTION_HIGH, ACTION_LOW, Env
from misco_jax.keys import raw_key


@functools.cache
def _brax_env_class():
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        from brax.envs import base  # MuJoCo's warp back end prints "Failed to import warp" when absent

    class BraxEnv(base.Env):
        """`env` with one body as a brax environment: `reset(rng)`, `step(state, action)`."""

        def __init__(self, env: Env, params):
            self._env, self._params = env, params

        def reset(self, rng) -> base.State:
            obs, state = self._env.reset(raw_key(rng), self._params)
            zero = jnp.zeros((), jnp.float32)
            return base.State(pipeline_state=state, obs=obs.astype(jnp.float32), reward=zero, done=zero)

        def step(self, state: base.State, action) -> base.State:
            mid, half = (ACTION_HIGH + ACTION_LOW) / 2, (ACTION_HIGH - ACTION_LOW) / 2
            action = jnp.clip(mid + half * action, ACTION_LOW, ACTION_HIGH)
            obs, sim, reward, terminated, _ = self._env.step_no_reset(state.pipeline_state, action, self._params)
            return state.replace(
                pipeline_state=sim,
                obs=obs.astype(jnp.float32),
                reward=reward.astype(jnp.float32),
                done=terminated.astype(jnp.float32),
            )

        @property
        def observation_size(self) -> int:
            return self._env.obs_size

        @property
        def action_size(self) -> int:
            return self._env.action_size

        @property
        def backend(self) -> str:
            return "misco-jax"

    return BraxEnv


def to_brax(env: Env, body):
    """A `brax.envs.Env` stepping `env` with `body` (a material grid, validated as `make_params` does)."""
    if not isinstance(env, Env):
        raise TypeError(f"to_brax needs a misco_jax Env (misco_jax.make), got {type(env).__name__}")
    return _brax_env_class()(env, env.make_params(body))
