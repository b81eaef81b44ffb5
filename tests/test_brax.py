"""The brax adapter: a misco-jax env as a `brax.envs.Env` (brax is an optional extra)."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax

brax_training = pytest.importorskip("brax.envs.wrappers.training")
from misco_jax.envs.brax_adapter import to_brax  # noqa: E402

BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]


def test_brax_wrappers_step_the_env_and_reset_at_the_episode_length():
    """Under brax's own training wrappers (vmap, episode length 3, auto-reset) the adapter gives the
    env's rewards for the mapped actions ([-1, 1] -> [0.6, 1.6]) and starts over after 3 steps."""
    env = misco_jax.make("Walker-v0")
    benv = brax_training.wrap(to_brax(env, BODY), episode_length=3)
    assert benv.observation_size == env.obs_size and benv.action_size == env.action_size
    actions = jnp.stack([jnp.full(env.action_size, -1.0), jnp.full(env.action_size, 0.6)])
    with jax.enable_x64(True):
        state = jax.jit(benv.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
        step = jax.jit(benv.step)
        rewards, dones = [], []
        for _ in range(4):
            state = step(state, actions)
            rewards.append(np.asarray(state.reward))
            dones.append(np.asarray(state.done))
        # the same episode with misco-jax's own API: action -1 is 0.6, 0.6 is 1.4
        params = env.make_params(BODY)
        _, s = env.reset(jax.random.PRNGKey(0), params)
        own = []
        for _ in range(3):
            _, s, r, _, _ = env.step_no_reset(s, jnp.full(env.action_size, 0.6), params)
            own.append(float(r))
    assert [d.tolist() for d in dones] == [[0, 0], [0, 0], [1, 1], [0, 0]]
    np.testing.assert_allclose([r[0] for r in rewards[:3]], own, rtol=1e-6)
    assert rewards[0][0] != rewards[0][1]  # the two actions differ
    np.testing.assert_allclose(rewards[3], rewards[0])  # auto-reset: step 4 is step 1 again


def test_brax_ppo_trains_a_few_iterations():
    """brax's PPO on the adapter. brax 0.14.2 (the newest release) calls `jax.device_put_replicated`,
    which JAX 0.10 removed; with such a pair this test is an expected failure naming the error."""
    from brax.training.agents.ppo import train as brax_ppo

    env = to_brax(misco_jax.make("Walker-v0"), BODY)
    try:
        with jax.enable_x64(True):
            _, _, metrics = brax_ppo.train(
                environment=env,
                num_timesteps=512,
                episode_length=32,
                num_envs=4,
                batch_size=4,
                num_minibatches=2,
                unroll_length=8,
                num_updates_per_batch=1,
                num_evals=2,
                seed=0,
            )
    except AttributeError as e:
        if "device_put_replicated" in str(e):
            pytest.xfail(f"this brax release does not run on JAX {jax.__version__}: {e}")
        raise
    assert np.isfinite(float(metrics["eval/episode_reward"]))


def test_importing_misco_jax_never_imports_brax():
    code = "import sys, misco_jax, misco_jax.rl.ppo, misco_jax.algorithms.base; print('brax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "False" and "warp" not in out.stdout + out.stderr, out.stdout + out.stderr
