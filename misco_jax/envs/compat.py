"""gymnax 1.0 compatibility: the five-value step API, and unwrapping adapters.

The envs already follow gymnax 1.0's functional API (`reset(key, params)`, `step(key, state, action,
params)` returning `(obs, state, reward, terminated, truncated, info)` with auto-reset and
`info["final_observation"]`), so gymnax's own wrappers (LogWrapper, LegacyStepAPIWrapper, ...) take an
`Env` as it is. Spaces live in `misco_jax.envs.spaces` (re-exported here)."""

from __future__ import annotations

from misco_jax.envs.env import Env
from misco_jax.envs.spaces import Box, box  # noqa: F401  (re-exported)


class FiveTupleEnv:
    """An `Env` through the five-value step of gymnax before 1.0 (and of PureJaxRL's wrappers):
    `step(key, state, action, params) -> (obs, state, reward, done, info)` with done = terminated |
    truncated; `info` keeps "terminated", "truncated" and "final_observation", so a learner can still
    bootstrap on truncation. Every other attribute is the env's. The training functions
    (`rl.ppo.make_train`, `train`) take an env through this adapter (or through gymnax's
    `LegacyStepAPIWrapper`, or any wrapper holding the env as `_env`) as the env itself."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def __hash__(self):
        return hash((FiveTupleEnv, self._env))

    def __eq__(self, other):
        return isinstance(other, FiveTupleEnv) and other._env == self._env

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self._env.step(key, state, action, params)
        info = dict(info, terminated=terminated, truncated=truncated)
        return obs, state, reward, terminated | truncated, info


def unwrap(env):
    """The misco-jax `Env` inside adapters and wrappers that hold it as `_env` (FiveTupleEnv, gymnax's
    wrappers); anything else is returned as it is."""
    seen = 0
    while not isinstance(env, Env) and hasattr(env, "_env") and seen < 32:
        env, seen = env._env, seen + 1
    return env
