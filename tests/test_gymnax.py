"""gymnax 1.0 compatibility: spaces, `info["final_observation"]`, gymnax's own wrappers around an Env,
the five-value adapter, and training through it. gymnax is a dev dependency only."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.envs.compat import FiveTupleEnv, unwrap

gymnax = pytest.importorskip("gymnax")
from gymnax.environments import spaces  # noqa: E402
from gymnax.wrappers import LegacyStepAPIWrapper, LogWrapper  # noqa: E402

BODY = [[3, 3, 3], [3, 0, 3]]


@pytest.fixture(scope="module")
def env_and_params():
    env = misco_jax.make("Walker-v0")
    return env, env.make_params(BODY)


def test_spaces_are_gymnax_boxes_of_the_padded_shapes(env_and_params):
    env, params = env_and_params
    obs_space, act_space = env.observation_space(params), env.action_space(params)
    assert isinstance(obs_space, spaces.Box) and isinstance(act_space, spaces.Box)
    assert obs_space.shape == (env.obs_size,) and act_space.shape == (env.action_size,)
    assert (act_space.low, act_space.high) == (0.6, 1.6)
    obs, _ = env.reset(jax.random.PRNGKey(0), params)
    assert obs.shape == obs_space.shape
    assert int(env.obs_mask(params).sum()) < env.obs_size  # the mask marks the real entries
    assert bool(act_space.contains(act_space.sample(jax.random.PRNGKey(1))))


def test_gymnax_log_wrapper_and_legacy_api_run_an_env(env_and_params):
    """gymnax's own LogWrapper (as PureJaxRL uses it) counts episodes of an Env unchanged, and gymnax's
    LegacyStepAPIWrapper gives the same five values as FiveTupleEnv."""
    # LogWrapper keeps float32 counters, so it wraps a float32 env (a float64 env's rewards are float64)
    env = misco_jax.make("Walker-v0", precision="float32")
    params = env.make_params(BODY)
    logged = LogWrapper(env)
    obs, state = logged.reset(jax.random.PRNGKey(0), params)
    action = jnp.full(env.action_size, 1.6, env.dtype)

    def one(carry, key):
        state = carry
        obs, state, reward, terminated, truncated, info = logged.step(key, state, action, params)
        return state, (reward, terminated | truncated, info["returned_episode"], info["final_observation"])

    state, (rewards, done, returned, final) = jax.lax.scan(one, state, jax.random.split(jax.random.PRNGKey(1), 4))
    assert rewards.shape == (4,) and final.shape == (4, env.obs_size)
    assert not bool(done.any())
    np.testing.assert_allclose(float(state.episode_returns), float(np.sum(rewards)), rtol=1e-5)

    legacy = LegacyStepAPIWrapper(env)
    _, s0 = env.reset(jax.random.PRNGKey(2), params)
    a = legacy.step(jax.random.PRNGKey(3), s0, action, params)
    b = FiveTupleEnv(env).step(jax.random.PRNGKey(3), s0, action, params)
    assert len(a) == len(b) == 5
    for x, y in zip(a[:4], b[:4]):
        jax.tree.map(np.testing.assert_array_equal, x, y)
    assert b[4]["terminated"].shape == () and "final_observation" in b[4]


def test_training_takes_an_env_through_the_adapters(env_and_params):
    env, _ = env_and_params
    assert unwrap(FiveTupleEnv(env)) is env and unwrap(LegacyStepAPIWrapper(env)) is env
    from misco_jax.rl.config import PPOConfig
    from misco_jax.rl.ppo import train

    config = PPOConfig(num_envs=2, num_steps=8, num_minibatches=1, update_epochs=1, num_updates=1, eval_interval=1)
    _, fitness, metrics = train(jax.random.PRNGKey(0), FiveTupleEnv(env), [BODY], config)
    assert fitness.shape == (1,) and np.isfinite(fitness).all()
    assert metrics["policy_loss"].shape == (1, 1)
