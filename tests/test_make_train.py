"""Population PPO as one pure function (`make_train`): jit, vmap over seeds, the host loop's results."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Equivalent programs round float32 differently: XLA-CPU vectorises a population of 2 unlike one of
# 3 or more, and training amplifies the last bits. Measured on Walker-v0 with these settings
# (DEVELOPERS.md, "Population PPO as one pure function"): after 1 update the parameters of the same
# members differ by <= 6e-8 (B = 2 against B = 3, and vmapped over 2 seeds against separate calls);
# after 5 updates by <= 0.0077 (B = 2 against B = 3 and 4) and <= 0.039 (vmapped against separate,
# these bodies and seeds). Another member's seed moves them by 0.9-1.1.
SPREAD_AFTER_5 = 0.04

# What both child scripts share: a fresh process in JAX's defaults (x64 off), the suite's persistent
# cache, the spread from argv, and the largest parameter difference between two pytrees.
PREAMBLE = r"""
import os
import sys
import jax, jax.numpy as jnp, numpy as np
import misco_jax
from misco_jax.rl.config import PPOConfig
from misco_jax.rl.ppo import make_train, train

if os.environ.get("MISCO_JAX_CACHE"):  # the suite's persistent cache
    misco_jax.configure(compilation_cache=os.environ["MISCO_JAX_CACHE"])
assert not jax.config.jax_enable_x64
spread = float(sys.argv[1])
WALKER_BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]

def diff(x, y):
    return max(float(np.max(np.abs(np.asarray(u, np.float64) - np.asarray(v, np.float64))))
               for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y)))
"""

SEEDS_SCRIPT = r"""
walker = misco_jax.make("Walker-v0")
bodies = [WALKER_BODY, [[3, 3, 3], [3, 0, 3]]]
params = walker.make_batch_params(bodies)
seeds = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
# MISCO's PPO settings (PPOConfig's defaults), 5 updates, evaluations at updates 0, 2 and 4
fn = make_train(walker, PPOConfig(num_updates=5, eval_interval=2, block_updates=2))
together = jax.jit(jax.vmap(fn, in_axes=(0, None)))(seeds, params)
single = jax.jit(fn)
apart = [single(seeds[s], params) for s in range(2)]

def first_update(out):  # what the first update computed, before training amplifies rounding
    return np.stack([np.asarray(out.metrics[k])[..., 0] for k in ("policy_loss", "value_loss", "entropy")])

for s in range(2):
    mine = jax.tree.map(lambda x: x[s], together)
    np.testing.assert_allclose(first_update(mine), first_update(apart[s]), rtol=1e-5, atol=1e-6)
    worst = diff(mine.controllers.params, apart[s].controllers.params)
    print("spread", worst)
    assert worst <= 2.5 * spread, worst
    np.testing.assert_array_equal(np.asarray(mine.metrics["eval_updates"]), [0, 2, 4])
    assert np.all(np.isfinite(np.asarray(mine.fitness)))
# negative control: a member compared with the other seed's result fails both checks
other = jax.tree.map(lambda x: x[0], together)
assert diff(other.controllers.params, apart[1].controllers.params) > 5 * spread
assert not np.allclose(first_update(other), first_update(apart[1]), rtol=1e-5, atol=1e-6)
learner = apart[0].metrics["learner"]
assert learner.env_state.sim.pos.dtype == jnp.float64
assert learner.obs_rms.mean.dtype == jnp.float64 and learner.ret_rms.var.dtype == jnp.float64
assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(learner.params))
print("OK")
"""


def _script(source, *args, env):
    """Runs PREAMBLE + source in a fresh interpreter; it must exit 0 and print OK last."""
    proc = subprocess.run(
        [sys.executable, "-X", "faulthandler", "-c", PREAMBLE + source, *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), proc.stdout[-2000:] + proc.stderr[-6000:]


def test_vmap_over_seeds_equals_separate_calls_with_x64_off(cli_env):
    """jit(vmap(train)) over 2 seeds against two separate jitted calls, MISCO's settings, 5 updates, in
    JAX's default configuration (x64 off) in a fresh process, as a user has it: the simulator's state
    and the normalisers stay float64. (Run in the suite's long-lived worker, this test's worker died
    twice, once segfaulting inside XLA's `serialize()` of this program for the persistent cache:
    DEVELOPERS.md, "CI and a crashed worker".)"""
    _script(SEEDS_SCRIPT, SPREAD_AFTER_5, env=cli_env)


MESH_SCRIPT = r"""
from misco_jax.sharding import body_mesh

assert len(jax.devices()) == 2
bodies = [WALKER_BODY, [[3, 3, 3], [3, 0, 3]], [[3, 4, 3], [3, 0, 3], [3, 0, 3]]]
env = misco_jax.make("Walker-v0")
params = env.make_batch_params(bodies)
config = PPOConfig(num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2, num_updates=5, eval_interval=2,
                   block_updates=2)
keys = jax.random.split(jax.random.PRNGKey(3), 3)
calls = []
mesh = body_mesh()
split = jax.jit(make_train(env, config, mesh=mesh, progress=lambda n: calls.append(int(n))))
a = split(keys, params)  # 3 members padded to 4: 2 per device
host_loop = train(keys, env, params, config)  # the host loop, the same 3 on one device
b_controllers, _, b = host_loop
assert a.fitness.shape == (3,) and calls == [1, 2, 2], (a.fitness.shape, calls)
learner = a.metrics["learner"]
assert learner.env_state.sim.pos.dtype == jnp.float64 and learner.obs_rms.mean.dtype == jnp.float64
assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(learner.params))

member = lambda params, m: jax.tree.map(lambda x: x[m], params)
first = lambda m: np.stack([np.asarray(m[k])[:, 0] for k in ("policy_loss", "value_loss", "entropy")])
np.testing.assert_allclose(first(a.metrics), first(b), rtol=1e-5, atol=1e-6)
worst = max(diff(member(a.controllers.params, m), member(b_controllers.params, m)) for m in range(3))
print("spread", worst)
assert worst <= spread, worst
# negative control: another member's result is far outside that spread
other = diff(member(a.controllers.params, 0), member(b_controllers.params, 2))
print("other member", other)
assert other > 10 * spread
# the host loop over the same sharded programs gives the same bits: controllers, fitness and curves
c, f, m = train(keys, env, params, config, mesh=mesh)
assert diff(c, a.controllers) == 0.0 and np.array_equal(f, np.asarray(a.fitness))
for k in ("policy_loss", "value_loss", "train_return", "learning_rate", "eval_return"):
    np.testing.assert_array_equal(np.asarray(a.metrics[k]), m[k])
assert np.asarray(a.metrics["eval_updates"]).tolist() == m["eval_updates"].tolist() == [0, 2, 4]
assert type(host_loop) is type(a)  # one result type: the host loop's is a TrainResult too
print("OK")
"""
# A member trained on 2 host devices (2 per device, one a padding copy) against the same 3 members on
# one device (where the host loop gives make_train's bits), 5 updates of these small settings:
# parameters differed by at most 1.07e-3 (float32 rounding of differently vectorised maths, amplified
# by training; measured on the 2-core AMD EPYC), another member's by 0.93. The test allows 3x the
# measured spread.
MESH_SPREAD = 3.3e-3


def test_population_split_over_two_host_devices(cli_env):
    """make_train(mesh=...) over 2 host devices, with x64 off in a fresh process, against the host loop on
    one device (within the spread) and on the same mesh (bit for bit, with progress after each block)."""
    env = dict(cli_env)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    _script(MESH_SCRIPT, MESH_SPREAD, env=env)
