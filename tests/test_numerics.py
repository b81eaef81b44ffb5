"""The simulator's exact arithmetic (misco_jax.sim.numerics) rounds like unfused C on this machine's ISA."""

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.sim import numerics as nm


def _data(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3, n) for _ in range(4)]


def test_guarded_products_round_like_unfused_c():
    a, b, c, d = _data()
    with jax.enable_x64(True):
        got = jax.jit(
            lambda a, b, c, d: (
                nm.mul(a, b) + c,
                c - nm.mul(a, b),
                nm.mul(a, b) + nm.mul(c, d),
                nm.dot2(jnp.stack([a, c], -1), jnp.stack([b, d], -1)),
                nm.cross(jnp.stack([a, c], -1), jnp.stack([b, d], -1)),
            )
        )(a, b, c, d)
    want = (a * b + c, c - a * b, a * b + c * d, a * b + c * d, a * d - c * b)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.asarray(g), w)


def test_exact_div_by_broadcast_values_is_ieee_division():
    a, b, _, _ = _data()
    n = np.int32(12)
    with jax.enable_x64(True):
        by_scalar = jax.jit(lambda x, n: nm.exact_div(x, n.astype(x.dtype)))(a, n)
        by_column = jax.jit(lambda x, y: nm.exact_div(jnp.stack([x, x], -1), y[:, None]))(a, b)
    np.testing.assert_array_equal(np.asarray(by_scalar), a / 12.0)
    np.testing.assert_array_equal(np.asarray(by_column), np.stack([a / b, a / b], -1))


def test_tanh_follows_the_c_library():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.standard_normal(4000) * s for s in (1e-17, 1e-6, 0.1, 0.3, 0.8, 1.5, 3, 10, 25)])
    x = np.concatenate([x, [0.0, -0.0, 1.0, -1.0, 22.0, np.log(2) / 2, 1.5 * np.log(2), np.inf, -np.inf]])
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(nm.tanh)(x))
        negated = np.asarray(jax.jit(nm.tanh)(-x))
    np.testing.assert_array_equal(got[-2:], [1.0, -1.0])
    assert np.signbit(got[np.nonzero(x == 0)[0][1]])  # -0 stays -0
    np.testing.assert_array_equal(got, -negated)  # odd, bit for bit
    ref = nm.c_library_tanh()
    want = ref(x) if ref is not None else np.tanh(x)
    ulp = np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))
    # glibc picks an FMA build of expm1 on CPUs with FMA: measured, 0.07 % of these differ, by <= 3 ulp
    assert ulp.max() <= 4.0
    assert np.mean(got != want) < 0.01
