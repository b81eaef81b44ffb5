"""Population PPO as one pure function (`make_train`): jit, vmap over seeds, the host loop's results."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.rl.config import PPOConfig
from misco_jax.rl.ppo import make_train, train

WALKER_BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]
BODIES = [WALKER_BODY, [[3, 3, 3], [3, 0, 3]]]
# MISCO's PPO settings (PPOConfig's defaults), 5 updates, evaluations at updates 0, 2 and 4
MISCO5 = PPOConfig(num_updates=5, eval_interval=2, block_updates=2)
# Equivalent programs round float32 differently: XLA-CPU vectorises a population of 2 unlike one of
# 3 or more, and training amplifies the last bits. Measured on Walker-v0 with these settings
# (DEVELOPERS.md, "Population PPO as one pure function"): after 1 update the parameters of the same
# members differ by <= 6e-8 (B = 2 against B = 3, and vmapped over 2 seeds against separate calls);
# after 5 updates by <= 0.0077 (B = 2 against B = 3 and 4) and <= 0.039 (vmapped against separate,
# these bodies and seeds). Another member's seed moves them by 0.9-1.1.
SPREAD_AFTER_5 = 0.04


def _params_diff(a, b):
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def walker():
    return misco_jax.make("Walker-v0")


def test_pure_train_equals_the_host_loop_and_reports_progress(walker):
    config = PPOConfig(num_envs=2, num_steps=16, num_minibatches=2, update_epochs=2, num_updates=5,
                       eval_interval=2, block_updates=2)
    keys = jax.random.split(jax.random.PRNGKey(7), len(BODIES))
    calls = []
    fn = jax.jit(make_train(walker, config, progress=lambda i, n: calls.append((int(i), int(n)))))
    out = fn(keys, walker.make_batch_params(BODIES))
    jax.block_until_ready(out)
    controllers, fitness, metrics = train(keys, walker, BODIES, config)
    assert _params_diff(out["controllers"], controllers) == 0.0  # the same blocks, bit for bit
    np.testing.assert_array_equal(np.asarray(out["fitness"]), fitness)
    for k in ("policy_loss", "value_loss", "train_return", "learning_rate"):
        np.testing.assert_array_equal(np.asarray(out[k]), metrics[k])
    np.testing.assert_array_equal(np.asarray(out["eval_return"]), metrics["eval_return"])
    assert np.asarray(out["eval_updates"]).tolist() == metrics["eval_updates"].tolist() == [0, 2, 4]
    assert calls == [(0, 1), (1, 2), (2, 2)]  # after each block, as config.blocks() schedules them


def test_vmap_over_seeds_equals_separate_calls_with_x64_off(walker, x64_off):
    """jit(vmap(train)) over 2 seeds against two separate jitted calls, MISCO's settings, 5 updates, in
    JAX's default configuration (x64 off): the simulator's state and the normalisers stay float64."""
    assert not jax.config.jax_enable_x64
    params = walker.make_batch_params(BODIES)
    seeds = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    fn = make_train(walker, MISCO5)
    together = jax.jit(jax.vmap(fn, in_axes=(0, None)))(seeds, params)
    single = jax.jit(fn)
    apart = [single(seeds[s], params) for s in range(2)]
    def first_update(out):  # what the first update computed, before training amplifies rounding
        return np.stack([np.asarray(out[k])[..., 0] for k in ("policy_loss", "value_loss", "entropy")])

    for s in range(2):
        mine = jax.tree.map(lambda x: x[s], together)
        np.testing.assert_allclose(first_update(mine), first_update(apart[s]), rtol=1e-5, atol=1e-6)
        assert _params_diff(mine["controllers"].params, apart[s]["controllers"].params) <= 2.5 * SPREAD_AFTER_5
        np.testing.assert_array_equal(np.asarray(mine["eval_updates"]), [0, 2, 4])
        assert np.all(np.isfinite(np.asarray(mine["fitness"])))
    # negative control: a member compared with the other seed's result fails both checks
    other = jax.tree.map(lambda x: x[0], together)
    assert _params_diff(other["controllers"].params, apart[1]["controllers"].params) > 5 * SPREAD_AFTER_5
    assert not np.allclose(first_update(other), first_update(apart[1]), rtol=1e-5, atol=1e-6)
    learner = apart[0]["learner"]
    assert learner.env_state.sim.pos.dtype == jnp.float64
    assert learner.obs_rms.mean.dtype == jnp.float64 and learner.ret_rms.var.dtype == jnp.float64
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(learner.params))
