"""An env batch split over host devices (split_over_devices, the shard_map every parallel program uses):
the same result per env as on one device."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import numpy as np, jax, jax.numpy as jnp
import misco_jax
from misco_jax.sharding import shard_batch, split_over_devices
from misco_jax.bodies import sample_robot

assert len(jax.local_devices()) == 2
env = misco_jax.make("Catcher-v0")  # a box, random layouts per env, and terrain shared by the batch
rng = np.random.default_rng(0)
bodies = [sample_robot(rng) for _ in range(6)]
params = env.make_batch_params(bodies)
keys = jax.random.split(jax.random.PRNGKey(1), 6)
step = jax.vmap(env.step, in_axes=(0, 0, 0, env.batch_axes()))

def rollout(keys, params):  # each env draws its actions from its own key, so slices are independent
    _, states = jax.vmap(env.reset, in_axes=(0, env.batch_axes()))(keys, params)
    mask = jax.vmap(env.action_mask, in_axes=(env.batch_axes(),))(params)
    def one(carry, t):
        states, keys = carry
        # float32 draws: this process keeps JAX's defaults (x64 off), as a user's does
        actions = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, t), mask.shape[1:], jnp.float32,
                                                        0.6, 1.6))(keys)
        actions = jnp.where(mask, actions, 1.0)
        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 1)
        _, states, reward, terminated, truncated, _ = step(keys, states, actions, params)
        return (states, keys), reward
    (states, _), rewards = jax.lax.scan(one, (states, keys), jnp.arange(40))
    return states.sim.pos, rewards.T

assert not jax.config.jax_enable_x64
one = jax.tree.map(np.asarray, jax.jit(rollout)(keys, params))
assert one[0].dtype == np.float64
sharded_params = shard_batch(params, env.batch_axes())
assert len(sharded_params.body.point_mask.sharding.device_set) == 2
split = jax.jit(split_over_devices(rollout, (0, env.batch_axes())))
two = jax.tree.map(np.asarray, split(shard_batch(keys), sharded_params))
for a, b in zip(one, two):
    np.testing.assert_array_equal(a, b)
try:
    shard_batch(keys[:5])
except ValueError as e:
    assert "does not split evenly over 2 devices" in str(e), e
else:
    raise AssertionError("an uneven batch was accepted")
print("OK")
"""


def test_a_batch_split_over_two_devices_matches_one_device(cli_env):
    """Catcher-v0 (a box, per-env layouts, shared terrain), 6 sampled bodies, 40 steps."""
    env = dict(cli_env)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), proc.stderr[-3000:]
