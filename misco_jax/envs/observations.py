"""EvoGym's observation helpers (docs/evogym.md#observations) on padded point arrays with masks, in sim
units."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from misco_jax.sim.numerics import cross, dot2, exact_div, mul

TRUNC_PI = 3.1415926  # EvoGym's orientation uses this truncated value (docs/evogym.md#orientation)


def sequential_sum(values: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Sum over the leading axis in index order, skipping masked-out rows.

    EvoGym's means are sequential sums (numpy over an F-ordered array, Eigen's rowwise sum), and at
    t = 0 threshold tests (the floor sensor at a half-voxel COM) depend on their last bit."""
    vals = jnp.where(mask.reshape(mask.shape + (1,) * (values.ndim - 1)), values, 0.0)
    total = vals[0]
    for i in range(1, vals.shape[0]):
        total = total + vals[i]
    return total


def com_voxels(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Mean of the masked points in voxel units, as EvoGym's Python helpers compute it."""
    n = jnp.maximum(mask.sum(), 1).astype(points.dtype)
    total = sequential_sum(exact_div(points, 0.1), mask)
    return exact_div(total, n)


def com(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Unweighted mean of the masked points in sim units, computed like EvoGym (voxels, then back)."""
    return mul(com_voxels(points, mask), 0.1)  # guarded: rewards subtract two of these


def relative_positions(points, mask, center_voxels):
    """EvoGym's relpos block: all x then all y (padded slots are 0), each of length P.

    Computed like EvoGym: in voxel units relative to the voxel COM, then scaled back to sim units."""
    rel = jnp.where(mask[:, None], mul(exact_div(points, 0.1) - center_voxels, 0.1), 0.0)
    return rel[:, 0], rel[:, 1]


def eigen_sum(points: jnp.ndarray, n) -> jnp.ndarray:
    """Sum of the first n rows of `points` (n >= 1, traced) in the order of Eigen 3.3.90's vectorised
    partial reduction, which EvoGym's C++ orientation helper uses for its centre of mass
    (docs/evogym.md#orientation): s = p0; s += (p_i + p_i+1) + (p_i+2 + p_i+3) for i = 1, 5, ... < L
    with L = (n - 1) & ~3; then s += p_i one by one up to n - 1. At an undeformed shape (Catcher's
    package, any body at reset) the sign of the orientation's cross sum is decided by these bits."""
    cap = points.shape[0]
    pad = jnp.concatenate([points, jnp.zeros((4,) + points.shape[1:], points.dtype)])
    n = jnp.asarray(n, jnp.int32)
    last = ((n - 1) // 4) * 4
    total = pad[0]
    for i in range(1, cap, 4):
        group = (pad[i] + pad[i + 1]) + (pad[i + 2] + pad[i + 3])
        total = jnp.where(i < last, total + group, total)
    for j in range(3):  # the (n - 1) % 4 rows after the groups
        k = last + 1 + j
        total = jnp.where(k < n, total + pad[jnp.minimum(k, cap + 3)], total)
    return total


def orientation(points, ref_points, mask) -> jnp.ndarray:
    """Counter-clockwise rotation estimate in [0, 2pi) relative to the reference shape
    (docs/evogym.md#orientation).

    The real points must come first (EvoGym's point order, padding after them). Arithmetic as described
    there: the centre of mass in Eigen's reduction order, each dot product as two rounded products and
    one addition."""
    count = jnp.maximum(mask.sum(), 1)
    n = count.astype(points.dtype)
    c_now, c_ref = exact_div(eigen_sum(points, count), n), exact_div(eigen_sum(ref_points, count), n)
    r = points - c_now
    q = ref_points - c_ref
    m = jnp.sqrt(dot2(r, r))
    m0 = jnp.sqrt(dot2(q, q))
    r_hat = exact_div(r, m[:, None])  # 0/0 -> NaN for a point at the centroid, as in EvoGym
    q_hat = exact_div(q, m0[:, None])
    cos = dot2(r_hat, q_hat)
    cos = jnp.where(m * m0 < 1e-7, 0.99999, cos)
    cos = jnp.where(cos > 1, 0.99999, cos)
    cos = jnp.where(cos < -1, -0.99999, cos)
    angle = jnp.sum(jnp.where(mask, mul(jnp.arccos(cos), m0), 0.0)) / jnp.sum(jnp.where(mask, m0, 0.0))
    chi = jnp.sum(jnp.where(mask, cross(r_hat, q_hat), 0.0))
    return jnp.where(chi > 0, 2 * TRUNC_PI - angle, angle)


def _column_sensor(center_voxels, points, reach: int, span: float, below: bool) -> jnp.ndarray:
    """Distances (sim units, 0..span / 10) from the COM to the nearest points below (the floor sensor)
    or above it (the ceiling sensor; docs/evogym.md#floor-and-ceiling-sensors) in 2*reach+1 columns,
    k = -reach..reach. Computed in voxel units, with EvoGym's strict window tests c + (k -+ 0.5), so
    points exactly on a column edge count in neither column, as in EvoGym."""
    c = center_voxels
    t = exact_div(points, 0.1)
    tx, ty = t[:, 0], t[:, 1]
    side = (ty < c[1]) if below else (ty > c[1])
    near = (tx > c[0] - (reach + 0.5)) & (tx < c[0] + (reach + 0.5)) & side
    ks = jnp.arange(-reach, reach + 1, dtype=c.dtype)
    lo, hi = c[0] + (ks - 0.5), c[0] + (ks + 0.5)
    in_col = near[None, :] & (tx[None, :] > lo[:, None]) & (tx[None, :] < hi[:, None])
    found = jnp.any(in_col, axis=1)
    if below:  # the highest point below the COM, c_y - span where there is none
        top = jnp.max(jnp.where(in_col, ty[None, :], -jnp.inf), axis=1)
        gap = c[1] - jnp.where(found, top, -span + c[1])
    else:  # the lowest point above it, c_y + span where there is none
        bottom = jnp.min(jnp.where(in_col, ty[None, :], jnp.inf), axis=1)
        gap = jnp.where(found, bottom, c[1] + span) - c[1]
    return mul(jnp.clip(gap, 0.0, span), 0.1)


def floor_sensor(center_voxels, terrain_points, reach: int, span: float = 5.0) -> jnp.ndarray:
    """Heights (sim units, 0..0.5) of the terrain below the body at 2*reach+1 columns
    (docs/evogym.md#floor-and-ceiling-sensors).

    `center_voxels` is the body's COM in voxel units; window edges use EvoGym's c + (k - 0.5)."""
    return _column_sensor(center_voxels, terrain_points, reach, span, below=True)


def ceiling_sensor(center_voxels, terrain_points, reach: int, span: float = 5.0) -> jnp.ndarray:
    """Clearances (sim units, 0..0.5) to the terrain above the body at 2*reach+1 columns
    (docs/evogym.md#floor-and-ceiling-sensors; CaveCrawler-v0 and Climber-v2): side walls count, as in
    EvoGym."""
    return _column_sensor(center_voxels, terrain_points, reach, span, below=False)


def readback(points: jnp.ndarray) -> jnp.ndarray:
    """Positions as EvoGym's `object_pos_at_time` returns them to the task code: divided by the voxel
    size and multiplied by it again (docs/evogym.md#readback)."""
    return mul(exact_div(points, 0.1), 0.1)


def hull_area(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Area of the convex hull of the masked points (docs/evogym.md#hull-area-and-extents),
    counter-clockwise.

    EvoGym marches around the hull by gift wrapping; any exact hull gives the same area to rounding
    (measured <= 3e-16), so this is Andrew's monotone chain: points sorted by (x, y), then a
    lower and an upper chain, each a stack popped while the last turn is not counter-clockwise. Each
    keep-or-pop decision is one sign test, so nearly collinear points cannot make the chains disagree
    (an all-pairs edge test can count an edge twice). The shoelace sum runs over both chains."""
    cap = points.shape[0]
    big = jnp.asarray(jnp.inf, points.dtype)
    order = jnp.lexsort((points[:, 1], jnp.where(mask, points[:, 0], big)))
    pts = points[order]
    n = mask.sum()

    def turn(o, a, b):
        return cross(a - o, b - o)

    def chain(indices):
        def push(i, carry):
            stack, size = carry
            k = indices[i]
            p = pts[k]
            live = k < n  # padding slots (sorted last) neither pop nor push

            def bad(c):
                st, sz = c
                return live & (sz >= 2) & (turn(st[jnp.maximum(sz - 2, 0)], st[jnp.maximum(sz - 1, 0)], p) <= 0)

            stack, size = jax.lax.while_loop(bad, lambda c: (c[0], c[1] - 1), (stack, size))
            stack = jnp.where(live, stack.at[size].set(p), stack)
            return stack, jnp.where(live, size + 1, size)

        return jax.lax.fori_loop(0, cap, push, (jnp.zeros((cap + 1, 2), points.dtype), jnp.int32(0)))

    ks = jnp.arange(cap)
    lower, n_lower = chain(ks)
    upper, n_upper = chain(jnp.where(ks < n, n - 1 - ks, ks))  # the real points right to left

    def edges(stack, size):
        j = jnp.arange(cap)
        terms = cross(stack[:-1], stack[1:])
        return jnp.sum(jnp.where(j < size - 1, terms, 0.0))

    return (edges(lower, n_lower) + edges(upper, n_upper)) * 0.5


def extents(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """(width, height) of the masked points' bounding box (WingspanMazimizer-v0, HeightMaximizer-v0)."""
    hi = jnp.max(jnp.where(mask[:, None], points, -jnp.inf), axis=0)
    lo = jnp.min(jnp.where(mask[:, None], points, jnp.inf), axis=0)
    return hi - lo
