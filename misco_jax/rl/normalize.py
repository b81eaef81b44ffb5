"""Running mean/variance with stable-baselines3's VecNormalize semantics, for observations and returns.

brax's `running_statistics` is not used: it starts from a zero count and normalises by a std clamped
to [1e-6, 1e6], while VecNormalize (which EvoGym v1's PPO uses) starts from mean 0, var 1 and a count
of 1e-4 and divides by sqrt(var + 1e-8); early in training, when observations barely vary, the two
give very different normalised inputs. Statistics are kept in float64, like VecNormalize's numpy."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from misco_jax.sim.numerics import with_x64


@struct.dataclass
class RunningMeanStd:
    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray


@with_x64
def init_rms(shape=(), dtype=jnp.float64) -> RunningMeanStd:
    return RunningMeanStd(jnp.zeros(shape, dtype), jnp.ones(shape, dtype), jnp.asarray(1e-4, dtype))


@with_x64
def update_rms(rms: RunningMeanStd, batch) -> RunningMeanStd:
    """Chan et al.'s parallel update with a batch along axis 0 (population variance, ddof 0)."""
    batch = jnp.asarray(batch, rms.mean.dtype)
    n = batch.shape[0]
    batch_mean = jnp.mean(batch, axis=0)
    batch_var = jnp.var(batch, axis=0)
    delta = batch_mean - rms.mean
    total = rms.count + n
    mean = rms.mean + delta * n / total
    m2 = rms.var * rms.count + batch_var * n + delta * delta * rms.count * n / total
    return RunningMeanStd(mean, m2 / total, total)


@with_x64
def normalize(rms: RunningMeanStd, x, clip, eps) -> jnp.ndarray:
    return jnp.clip((x - rms.mean) / jnp.sqrt(rms.var + eps), -clip, clip)


@with_x64
def scale_reward(rms: RunningMeanStd, reward, clip, eps) -> jnp.ndarray:
    """VecNormalize's reward scaling: divide by the running std of the discounted return, no centring."""
    return jnp.clip(reward / jnp.sqrt(rms.var + eps), -clip, clip)
