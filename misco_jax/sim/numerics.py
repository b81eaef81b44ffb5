"""Arithmetic that rounds like EvoGym's C++ build on every CPU, whatever XLA's instruction set.

EvoGym's simulator is compiled without fused multiply-adds, so every `a * b + c` rounds twice. XLA's
CPU compiler always allows LLVM to contract a product that feeds an add into one FMA (one rounding)
when the ISA has FMA (AVX2 and later), and no compile option of a single program turns that off; the
flag `--xla_cpu_max_isa=AVX` does, but only for the whole process and only before JAX starts. Measured
with FMA contraction, strict parity (`python -m misco_jax.parity --level strict`) is missed (the
exact-touching drops by 2.6e-2, Catcher's package orientation at reset, Flipper's reward), so the
simulator's own arithmetic is written so that LLVM has nothing to contract:

- `mul(a, b)` is `a * b + 0.0 * (a * b)`: where LLVM contracts it, it becomes fma(a, b, +-0) or
  fma(0, p, p), both exactly the rounded product; a later add then sees no bare multiply.
- A product that is exact anyway (by 0.5, 2, +-1, a 0/1 mask) needs no guard: an FMA of it rounds
  the same.
- XLA rewrites x / broadcast(y) into x * (1 / y); `exact_div` keeps IEEE division.
- `tanh` is glibc's algorithm (fdlibm's tanh over expm1) with guarded products, so it gives the same
  bits on every ISA; XLA's own tanh is another approximation whose bits also change with the ISA.

Products whose result only feeds a comparison, a square root, a division or nothing additive need
no guard either. tests/test_numerics.py checks that each guarded expression matches numpy's
(unfused) arithmetic bit for bit on the machine that runs the suite.

Float64 is explicit too: importing misco_jax leaves `jax_enable_x64` alone, and the code that needs
64-bit types (the float64 simulator, the normalisers, the pool, the GP) runs inside `x64_scope()`
through `with_x64`. JAX keys its trace and compile caches on the scope, and float64 arrays made in it
stay float64 when a caller with x64 off passes them back in, even through the caller's own jit."""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np


def x64_scope(enabled: bool = True):
    """A context in which JAX's 64-bit types are on (a no-op context when not `enabled`)."""
    return jax.enable_x64(True) if enabled else contextlib.nullcontext()


def with_x64(fn):
    """`fn`, traced and run with JAX's 64-bit types on, whatever the caller's configuration."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return wrapped


def mul(a, b):
    """a * b, rounded once, that XLA cannot fuse into a following add or subtract."""
    p = a * b
    return p + 0.0 * p


def opaque(c, like):
    """The constant c at like's shape, as a value XLA's simplifier cannot fold into other constants.

    XLA reassociates products with constants, which EvoGym's C++ (each operation rounded left to right)
    does not: ((1200 * t) * -1) * 0.2 became t * -240, and (n * K) * y became n * (K * y), in the
    optimised HLO. 0 * like is not simplified away (it is NaN for an infinite like)."""
    return c + 0.0 * like


def exact_div(x, divisor):
    """x / divisor as IEEE division, for a constant or an array that broadcasts to x's shape.

    XLA rewrites division by a broadcast value (a constant, a traced scalar, a (K, 1) column) into
    multiplication by its reciprocal, which is not bit-identical to EvoGym's C++ division; a divisor
    computed at x's full shape is left alone."""
    return x / (divisor + 0.0 * x)


def dot2(a, b):
    """a . b over a last axis of 2, as EvoGym computes it (two rounded products, one add); written
    elementwise, XLA fuses it into its producer and consumers (a reduction starts a kernel of its own)."""
    return mul(a[..., 0], b[..., 0]) + mul(a[..., 1], b[..., 1])


def cross(a, b):
    """a x b (the z component) over a last axis of 2, two rounded products and one subtraction."""
    return mul(a[..., 0], b[..., 1]) - mul(a[..., 1], b[..., 0])


# glibc 2.36's sysdeps/ieee754/dbl-64/s_expm1.c and s_tanh.c (Sun's fdlibm), constants as there
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e00
_Q1 = -3.33333333333331316428e-02
_Q2 = 1.58730158725481460165e-03
_Q3 = -7.93650757867487942473e-05
_Q4 = 4.00821782732936239552e-06
_Q5 = -2.01099218183624371326e-07


def _high_word(x):
    """The upper 32 bits of a float64 with the sign cleared (fdlibm's `hx & 0x7fffffff`)."""
    return (jax.lax.bitcast_convert_type(x, jnp.int64) >> 32) & 0x7FFFFFFF


def _pow2(k):
    """2**k for integer k in the normal range, exactly (the exponent field set directly)."""
    return jax.lax.bitcast_convert_type((k.astype(jnp.int64) + 1023) << 52, jnp.float64)


def _expm1(x):
    """fdlibm's expm1 for float64 |x| < 56 ln2, every branch computed and the right one selected."""
    hx = _high_word(x)
    neg = x < 0
    near = hx < 0x3FF0A2B2  # |x| < 1.5 ln2: k = +-1
    k_far = jnp.trunc(mul(_INVLN2, x) + jnp.where(neg, -0.5, 0.5))
    hi = jnp.where(near, jnp.where(neg, x + _LN2_HI, x - _LN2_HI), x - mul(k_far, _LN2_HI))
    lo = jnp.where(near, jnp.where(neg, -_LN2_LO, _LN2_LO), mul(k_far, _LN2_LO))
    reduce = hx > 0x3FD62E42  # |x| > 0.5 ln2
    xr_red = hi - lo
    k = jnp.where(reduce, jnp.where(near, jnp.where(neg, -1.0, 1.0), k_far), 0.0).astype(jnp.int32)
    xr = jnp.where(reduce, xr_red, x)
    c = jnp.where(reduce, (hi - xr_red) - lo, 0.0)

    hfx = 0.5 * xr
    hxs = mul(xr, hfx)
    h2 = mul(hxs, hxs)  # glibc evaluates fdlibm's polynomial in this split order
    h4 = mul(h2, h2)
    r1 = ((1.0 + mul(hxs, _Q1)) + mul(h2, _Q2 + mul(hxs, _Q3))) + mul(h4, _Q4 + mul(hxs, _Q5))
    t = 3.0 - mul(r1, hfx)
    e = mul(hxs, (r1 - t) / (6.0 - mul(xr, t)))
    out_k0 = xr - (mul(xr, e) - hxs)

    e = (mul(xr, e - c) - c) - hxs
    out_m1 = 0.5 * (xr - e) - 0.5
    out_p1 = jnp.where(xr < -0.25, -2.0 * (e - (xr + 0.5)), 1.0 + 2.0 * (xr - e))
    twopk = _pow2(jnp.clip(k, -1022, 1023))
    out_big = mul(1.0 - (e - xr), twopk) - 1.0  # k <= -2 or k > 56
    inv = _pow2(-jnp.clip(k, 1, 60))
    out_small = (1.0 - inv - (e - xr)) * twopk  # k < 20: t = 1 - 2^-k (exact); times 2^k is exact
    out_mid = ((xr - (e + inv)) + 1.0) * twopk  # 20 <= k <= 56: t = 2^-k
    out = jnp.where(k < 20, out_small, out_mid)
    out = jnp.where((k <= -2) | (k > 56), out_big, out)
    out = jnp.where(k == 1, out_p1, out)
    out = jnp.where(k == -1, out_m1, out)
    out = jnp.where(k == 0, out_k0, out)
    return jnp.where(hx < 0x3C900000, x, out)  # |x| < 2^-54: x


def tanh(x):
    """tanh by glibc's algorithm for float64 (the same bits on every ISA); XLA's tanh for float32.

    Against this machine's libm (glibc 2.36) it agreed on all but about 0.07 % of random arguments,
    which differ by at most 3 ulp, around |x| in 0.1..0.25: glibc selects an FMA build of expm1 on CPUs
    with FMA (`expm1` is an IFUNC there), whose contractions are not reproduced here. XLA's float64
    tanh differed from it on about half of all arguments, by up to 6 ulp."""
    if x.dtype != jnp.float64:
        return jnp.tanh(x)
    hx = _high_word(x)
    ax = jnp.abs(x)
    big = hx >= 0x3FF00000  # |x| >= 1
    t = _expm1(jnp.where(big, 2.0 * ax, -2.0 * ax))
    z = jnp.where(big, 1.0 - 2.0 / (t + 2.0), -t / (t + 2.0))
    z = jnp.where(hx < 0x3C800000, mul(ax, 1.0 + ax), z)  # |x| < 2^-55
    z = jnp.where(hx >= 0x40360000, 1.0, z)  # |x| >= 22: 1 - tiny rounds to 1
    out = jnp.where(x < 0, -z, z)
    return jnp.where((x == 0) | jnp.isnan(x), x, out)


def c_library_tanh():
    """The C library's tanh through ctypes (for tests), or None where libm cannot be loaded."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("m")
    if name is None:
        return None
    lib = ctypes.CDLL(name)
    lib.tanh.restype = ctypes.c_double
    lib.tanh.argtypes = [ctypes.c_double]
    return np.vectorize(lib.tanh, otypes=[np.float64])
