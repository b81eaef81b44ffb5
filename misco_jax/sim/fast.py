"""The `fast` physics: EvoGym's model (physics.py's equations, constants, contact pairs and clamp order)
without EvoGym's exact arithmetic.

What differs from `exact` is only how the floating point is evaluated (DEVELOPERS.md, "Two physics"):
- products may fuse into adds (no `mul`/`opaque` guards), divisions may become reciprocals, and
  `tanh` is XLA's;
- contact forces are added in the order the candidates are found, not in EvoGym's tree-walk order,
  so the walk keys, the tree refit and the sorted passes are gone; the hit set is the same (every
  corner of a moving cell inside another cell whose box overlaps it, both directions, pairs inside
  one object twice), and chunks loop until every visit and hit is done, so nothing is truncated;
- the double normalisation of the contact normal (a no-op in exact arithmetic) and the orientation
  of the probe edges (which only decides the rounding of endpoint contacts) are dropped.

The predicates whose sign decides a hit or an edge (the inside test's cross products, the segment
crossing, the nearest side, the clamps' strain thresholds) are computed with the same formulas as
`exact`, so they differ only where `exact`'s margin is at rounding level (a tie)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.sim.physics import (
    CONTACT_DAMPING,
    CONTACT_K,
    CONTACT_OFFSET,
    DRAG,
    DT,
    FRICTION_GAIN,
    FRICTION_MU,
    GLOBAL_GAIN,
    GLOBAL_MAX,
    GLOBAL_MIN,
    GRAVITY,
    GROUND_FRICTION,
    GROUND_K,
    PARALLEL_EPS,
    REACH_MARGIN,
    RELAX,
    RIGID_GAIN,
    RIGID_MAX,
    RIGID_MIN,
    SUBSTEPS,
    SimState,
    actuation_targets,
    packed_mask,
    take_ranks,
)
from misco_jax.sim.lattice import LatticeTables
from misco_jax.sim.numerics import cross, mul
from misco_jax.sim.scene import Capacity, SimBody, Terrain


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _perp(v):
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def _hits(a, b, valid, cell_corners, all_cells, all_sides, fd_vel, hit_from, *, contacts: int):
    """Force updates of the corner hits of ranks hit_from .. hit_from + contacts - 1 among the leaf
    visits (a, b), each resolved in both directions: point ids (6 * contacts,), forces
    (6 * contacts, 2), the number of hits and of active hits (a hit with a viable side)."""
    dtype, pm = fd_vel.dtype, fd_vel.shape[0]
    m_cell = jnp.concatenate([a, b])
    r_cell = jnp.concatenate([b, a])
    pvalid = jnp.concatenate([valid, valid])
    m_pts, r_pts = all_cells[m_cell], all_cells[r_cell]  # (K1, 4)
    p_pos, r_pos = cell_corners[m_cell], cell_corners[r_cell]  # (K1, 4, 2)
    shared = jnp.any(m_pts[:, :, None] == r_pts[:, None, :], axis=-1)
    rel = r_pos[:, None, :, :] - p_pos[:, :, None, :]
    tl, tr, br, bl = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :], rel[..., 3, :]
    # unfused (numerics.cross): a corner exactly on a side gives exactly 0, as in exact; a fused
    # product's rounding error would give it either sign (Traverser-v0's stacked blocks)
    alpha, beta, gamma = cross(tl, tr), cross(tr, br), cross(br, tl)
    delta, eps = cross(tl, bl), cross(bl, br)
    inside = ((gamma * alpha >= 0) & (gamma * beta >= 0)) | ((gamma * delta >= 0) & (gamma * eps >= 0))
    hit = pvalid[:, None] & ~shared & inside  # (K1, 4)

    hsel, n_hits = take_ranks(packed_mask(hit.reshape(-1)), contacts, hit_from)
    hvalid = hit_from + jnp.arange(contacts) < n_hits
    k, corner = hsel // 4, hsel % 4
    sel = corner[:, None] == jnp.arange(4)  # (K2, 4)
    pid = jnp.sum(jnp.where(sel, m_pts[k], 0), axis=1)
    mp = p_pos[k]  # (K2, 4, 2)
    P = jnp.sum(jnp.where(sel[..., None], mp, 0.0), axis=1)
    ra = r_pos[k]
    rb = jnp.roll(ra, -1, axis=1)
    surface = all_sides[r_cell[k]]  # (K2, 4)
    # the probe edges: M's two sides at corner P (docs/evogym.md#narrow-phase), from P to its neighbours
    prev_c, next_c = (corner + 3) % 4, (corner + 1) % 4
    q_prev = jnp.sum(jnp.where((prev_c[:, None] == jnp.arange(4))[..., None], mp, 0.0), axis=1)
    q_next = jnp.sum(jnp.where((next_c[:, None] == jnp.arange(4))[..., None], mp, 0.0), axis=1)
    a1 = jnp.stack([P, P], 1)  # (K2, 2, 2)
    d1 = jnp.stack([q_prev, q_next], 1) - a1
    d2 = rb - ra  # (K2, 4, 2)
    d1e, d2e = d1[:, :, None, :], d2[:, None, :, :]
    det = -mul(d1e[..., 0], d2e[..., 1]) + mul(d2e[..., 0], d1e[..., 1])
    q = ra[:, None, :, :] - a1[:, :, None, :]
    par = jnp.abs(det) < PARALLEL_EPS
    safe = jnp.where(par, 1.0, det)
    t = (-mul(d2e[..., 1], q[..., 0]) + mul(d2e[..., 0], q[..., 1])) / safe
    s = (-mul(d1e[..., 1], q[..., 0]) + mul(d1e[..., 0], q[..., 1])) / safe
    crosses = ~par & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)
    viable = surface & jnp.any(crosses, axis=1)
    seg_len = jnp.sqrt(_dot(d2, d2))
    short = seg_len < 1e-6
    dist = jnp.where(short, 1000.0, jnp.abs(cross(d2, P[:, None, :] - ra)) / jnp.where(short, 1.0, seg_len))
    masked = jnp.where(viable, dist, jnp.inf)
    # the first minimum wins ties, as in exact; a select chain, not argmin, whose lowering takes its
    # index type from the process's x64 setting (physics.hit_updates)
    best, low = jnp.zeros(masked.shape[:1], jnp.int32), masked[:, 0]
    for j in range(1, 4):
        better = masked[:, j] < low
        best, low = jnp.where(better, j, best), jnp.where(better, masked[:, j], low)
    bsel = best[:, None] == jnp.arange(4)
    active = hvalid & jnp.any(viable, axis=1)
    depth = jnp.sum(jnp.where(bsel, dist, 0.0), axis=1)
    ea = jnp.sum(jnp.where(bsel[..., None], ra, 0.0), axis=1)
    eb = jnp.sum(jnp.where(bsel[..., None], rb, 0.0), axis=1)
    rp = r_pts[k]
    a_id = jnp.sum(jnp.where(bsel, rp, 0), axis=1)
    b_id = jnp.sum(jnp.where(jnp.roll(bsel, 1, axis=1), rp, 0), axis=1)

    # penalty, damping and friction (docs/evogym.md#contact-force)
    e = _perp(eb - ea)
    norm = jnp.sqrt(_dot(e, e))
    n = e / jnp.where(norm > 0, norm, 1.0)[:, None]
    normal = n * (CONTACT_K * (CONTACT_OFFSET + depth))[:, None]
    n_mag = jnp.sqrt(_dot(normal, normal))

    def mobile_vel(ids):  # terrain points (ids >= pm) do not move
        return jnp.where((ids < pm)[:, None], fd_vel[jnp.minimum(ids, pm - 1)], 0.0)

    u_p, u_a, u_b = mobile_vel(pid), mobile_vel(a_id), mobile_vel(b_id)
    damp_p = -CONTACT_DAMPING * n * _dot(n, u_p)[:, None]
    damp_a = CONTACT_DAMPING * n * _dot(n, u_a)[:, None]
    damp_b = CONTACT_DAMPING * n * _dot(n, u_b)[:, None]
    tau = _perp(n)
    xi = _dot(tau, u_p)
    tau = jnp.where((xi < 0)[:, None], -tau, tau)
    mu_n = jnp.where(active, FRICTION_MU * n_mag, 1.0)  # unused slots must not make 0/0
    fric = tau * (-FRICTION_GAIN * FRICTION_MU * n_mag * jnp.tanh(jnp.abs(xi) / mu_n))[:, None]
    w = jnp.where(active, 1.0, 0.0).astype(dtype)[:, None]
    on_p = w * (normal + damp_p + fric)
    on_a = -w * (0.5 * (normal + damp_a + fric))
    on_b = -w * (0.5 * (normal + damp_b + fric))
    ids = jnp.concatenate([pid, a_id, b_id])
    return ids, jnp.concatenate([on_p, on_a, on_b]), n_hits, jnp.sum(active, dtype=jnp.int32)


def _resolve_inputs(cand, corners, cell_points, cell_sides, layout, terrain: Terrain, dtype):
    t_points = terrain.points[layout].astype(dtype)
    cell_corners = jnp.concatenate([corners, t_points[terrain.cell_points]])
    all_cells = jnp.concatenate([cell_points, terrain.cell_ids])
    all_sides = jnp.concatenate([cell_sides, terrain.cell_side_surface])
    return packed_mask(cand), (cell_corners, all_cells, all_sides)


def _first_chunk(
    cand, first, second, corners, cell_points, cell_sides, fd_vel, layout, terrain: Terrain, capacity: Capacity
):
    """One env's forces from its first `pairs / 2` candidate visits and their first `contacts` hits,
    with the active hit count and whether anything is left (more visits or hits)."""
    packed, tables = _resolve_inputs(cand, corners, cell_points, cell_sides, layout, terrain, fd_vel.dtype)
    n_total = packed[2][-1].astype(jnp.int32)
    h, kh = capacity.pairs // 2, capacity.contacts
    sel, _ = take_ranks(packed, h, 0)
    valid = jnp.arange(h) < n_total
    ids, forces, n_hits, n_active = _hits(first[sel], second[sel], valid, *tables, fd_vel, 0, contacts=kh)
    acc = jnp.zeros_like(fd_vel).at[ids].add(forces, mode="drop")
    return acc, n_active, (n_total > h) | (n_hits > kh)


def _resolve(
    cand, first, second, corners, cell_points, cell_sides, fd_vel, layout, terrain: Terrain, capacity: Capacity
):
    """One env's contact forces (S, 2) and active hit count from its candidate leaf visits (mask, first
    and second cell ids over [moving cells | terrain cells]), in chunks of `pairs / 2` visits and
    `contacts` hits until every one is done, added in the order they are found."""
    packed, tables = _resolve_inputs(cand, corners, cell_points, cell_sides, layout, terrain, fd_vel.dtype)
    n_total = packed[2][-1].astype(jnp.int32)
    h, kh = capacity.pairs // 2, capacity.contacts
    batched = 0 * n_total  # loop carries batched from the start under vmap (see physics._ordered_contact)

    def chunk(carry):
        acc, count, i = carry
        sel, _ = take_ranks(packed, h, i * h)
        valid = i * h + jnp.arange(h) < n_total
        a, b = first[sel], second[sel]

        def hits(hc):
            acc, count, hit_from, _ = hc
            ids, forces, n_hits, n_active = _hits(a, b, valid, *tables, fd_vel, hit_from, contacts=kh)
            acc = acc.at[ids].add(forces, mode="drop")
            return acc, count + n_active, hit_from + kh, hit_from + kh < n_hits

        acc, count = jax.lax.while_loop(lambda hc: hc[3], hits, (acc, count, batched, n_total >= 0))[:2]
        return acc, count, i + 1

    acc, count, _ = jax.lax.while_loop(
        lambda carry: carry[2] * h < n_total, chunk, (jnp.zeros_like(fd_vel), batched, batched)
    )
    return acc, count


def _lattice_contact(px, py, fd_b, fl, pre, terrain: Terrain, layout, t: LatticeTables, capacity: Capacity):
    """Object contact for a batch: the candidates on batch-minor arrays with constant indices
    (`_candidates`), then each env's narrow phase (`_resolve`, vmapped). Returns the forces (S, 2, B),
    the self-collision count (B,), the window spill flag (B,) and the active hit count (B,)."""
    inputs, unstable_count, spill = _candidates(px, py, fl, pre, terrain, layout, t, capacity)
    axes = (0, None, 0, 0, 0, 0, 0, 0)
    first = jax.vmap(functools.partial(_first_chunk, terrain=terrain, capacity=capacity), in_axes=axes)
    acc, count, more = first(*inputs, fd_b, layout)
    # the loop over further chunks only where some env of the batch needs it (a scalar predicate, so
    # the common case runs no loop at all)
    every = jax.vmap(functools.partial(_resolve, terrain=terrain, capacity=capacity), in_axes=axes)
    acc, count = jax.lax.cond(jnp.any(more), lambda: every(*inputs, fd_b, layout), lambda: (acc, count))
    return _batch_minor(acc), unstable_count, spill, count


def _candidates(px, py, fl, pre, terrain: Terrain, layout, t: LatticeTables, capacity: Capacity):
    """The batch's candidate leaf visits on batch-minor arrays with constant indices: cell boxes, the
    pairs' box and corner-in-box tests, the terrain window. Returns `_resolve`'s per-env inputs
    (batch-major), the self-collision count and the window spill flag."""
    cxs = jnp.where(fl.corner_extra, px[t.contact_x], px[t.contact_v])  # (Cd, 4, B)
    cys = jnp.where(fl.corner_extra, py[t.contact_x], py[t.contact_v])
    lox, hix, loy, hiy = cxs.min(1), cxs.max(1), cys.min(1), cys.max(1)  # (Cd, B)
    surf = fl.cell_surface
    cd = lox.shape[0]
    iu, ju = t.pair_i, t.pair_j
    # dense over ordered cell pairs (broadcasts, no gathers), then the unordered pairs' entries
    ov_all = (
        (lox[:, None] <= hix[None])
        & (hix[:, None] >= lox[None])
        & (loy[:, None] <= hiy[None])
        & (hiy[:, None] >= loy[None])
        & surf[:, None]
        & surf[None]
    )  # (Cd, Cd, B)
    m = REACH_MARGIN
    # some corner of cell i, not shared with j, in j's widened box: (Cd i, Cd j, B)
    inside = (
        (cxs[:, :, None] >= (lox - m)[None, None])
        & (cxs[:, :, None] <= (hix + m)[None, None])
        & (cys[:, :, None] >= (loy - m)[None, None])
        & (cys[:, :, None] <= (hiy + m)[None, None])
    )
    r = jnp.any(inside & ~pre["shared"], axis=1)
    touch = ov_all & (r | jnp.swapaxes(r, 0, 1))
    flat = jnp.asarray(iu * cd + ju)
    cd2 = cd * cd
    ov = ov_all.reshape(cd2, -1)[flat]
    dd = touch.reshape(cd2, -1)[flat]  # (P, B)
    pr = t.n_robot_pairs
    unstable_count = 2 * jnp.sum(ov[:pr] & fl.pair_unstable, axis=0, dtype=jnp.int32)

    # the terrain window: win x win world voxels from each moving cell's floor(lo / 0.1) - 1, read as
    # one slice per cell from the padded box grid (`_terrain_grid`), batch-major from here on
    win = capacity.window
    grid_box, grid_id = pre["grid_box"], pre["grid_id"]
    ax = jnp.floor(lox / 0.1).astype(jnp.int32) - 1  # (Cd, B)
    ay = jnp.floor(loy / 0.1).astype(jnp.int32) - 1

    def window(lay, y0, x0):
        at = (lay.astype(jnp.int32), y0 + win, x0 + win)
        return (
            jax.lax.dynamic_slice(grid_box, at + (jnp.int32(0),), (1, win, win, 4))[0],
            jax.lax.dynamic_slice(grid_id, at, (1, win, win))[0],
        )

    per_cell = jax.vmap(window, in_axes=(None, 0, 0))
    boxes, sid = jax.vmap(per_cell, in_axes=(0, 1, 1))(layout, ay, ax)  # (B, Cd, win, win, 4), (B, Cd, win, win)
    box = lambda x: _batch_major(x)[:, :, None, None]  # noqa: E731  (B, Cd, 1, 1)
    ds = (
        (box(lox) <= boxes[..., 2])
        & (box(hix) >= boxes[..., 0])
        & (box(loy) <= boxes[..., 3])
        & (box(hiy) >= boxes[..., 1])
        & box(surf)
    )
    b = ds.shape[0]
    ds, sid = ds.reshape(b, -1), sid.reshape(b, -1)  # (B, Cd * win^2) ordered (cell, y, x)
    sidc = jnp.maximum(sid, 0)
    span = jnp.maximum(jnp.floor(hix / 0.1).astype(jnp.int32) - ax - 1, jnp.floor(hiy / 0.1).astype(jnp.int32) - ay - 1)
    spill = jnp.any(surf & (span > win - 2), axis=0)

    # candidates [pairs | window] and again for pairs inside one object (met twice by EvoGym's walk)
    obj = np.repeat(t.cell_object, win * win)
    same_dd = jnp.asarray(t.cell_object[iu] == t.cell_object[ju])
    same_ds = jnp.asarray(obj) == terrain.cell_object[sidc]
    dd = _batch_major(dd)
    forward = jnp.concatenate([dd, ds], axis=1)
    cand = jnp.concatenate(
        [forward, forward & jnp.concatenate([jnp.broadcast_to(same_dd, dd.shape), same_ds], axis=1)], axis=1
    )
    first = np.concatenate([iu, np.repeat(np.arange(cd, dtype=np.int32), win * win)])
    first = jnp.asarray(np.concatenate([first, first]))
    second = jnp.concatenate([jnp.broadcast_to(jnp.asarray(ju), dd.shape), sidc + cd], axis=1)
    second = jnp.concatenate([second, second], axis=1)
    corners = _batch_major(jnp.stack([cxs, cys], axis=2))  # (B, Cd, 4, 2)
    cell_points = _batch_major(fl.cell_points)  # (B, Cd, 4)
    cell_sides = _batch_major(fl.cell_side_surface)
    return (cand, first, second, corners, cell_points, cell_sides), unstable_count, spill


def _terrain_grid(terrain: Terrain, win: int, dtype):
    """Each layout's terrain cell box and id per world voxel (L, GH, GW, 4 | -), padded by `win` voxels
    of empty space on every side, so that a window slice never leaves the grid where it matters (a
    clamped slice of a cell far outside lies wholly in the padding)."""
    occ = terrain.occupancy
    idx = jnp.maximum(occ, 0)
    lay = jnp.arange(occ.shape[0])[:, None, None]
    lo, hi = terrain.cell_lo.astype(dtype)[lay, idx], terrain.cell_hi.astype(dtype)[lay, idx]
    boxes = jnp.concatenate([lo, hi], axis=-1)  # (L, GH, GW, 4): lo x, lo y, hi x, hi y
    empty = jnp.array([jnp.inf, jnp.inf, -jnp.inf, -jnp.inf], dtype)
    boxes = jnp.where((occ >= 0)[..., None], boxes, empty)
    pad = ((0, 0), (win, win), (win, win))
    grid_box = jnp.concatenate(
        [jnp.pad(boxes[..., k], pad, constant_values=empty[k])[..., None] for k in range(4)], axis=-1
    )
    return grid_box, jnp.pad(occ, pad, constant_values=-1)


def _contact_pre(fl, t: LatticeTables, terrain: Terrain, capacity: Capacity, dtype):
    """The contact's tables that hold for a whole env step: the cells' corner-sharing flags (Cd, 4, Cd, B)
    and the terrain's padded box grid."""
    grid_box, grid_id = _terrain_grid(terrain, capacity.window, dtype)
    return dict(shared=fl.cell_shared, grid_box=grid_box, grid_id=grid_id)


# ---------------------------------------------------------------------------------------------
# the lattice kernel: batch-minor arrays (slots or edges first, the batch last), constant indices


def _ends(v, fl, t: LatticeTables):
    """Both ends' values (E, 2, B) of a per-slot array v (S, B): each end on its chosen slot."""
    return jnp.where(fl.end_extra, v[t.edge_x], v[t.edge_v])


def _to_slots(values, fl, t: LatticeTables):
    """Per-slot sums of per-edge values (E, B): -v at each edge's end 0, +v at its end 1."""
    return jnp.sum(fl.term_w * values[np.maximum(t.term_edge, 0)], axis=1)


def _lengths(px, py, fl, t):
    ex, ey = _ends(px, fl, t), _ends(py, fl, t)
    dx, dy = ex[:, 0] - ex[:, 1], ey[:, 0] - ey[:, 1]
    length = jnp.sqrt(dx * dx + dy * dy)
    return dx, dy, length, jnp.where(fl.edge_live, length, 1.0)


def _lattice_forces(px, py, vx, vy, rest, cx, cy, fl, t):
    dx, dy, length, safe = _lengths(px, py, fl, t)
    s = jnp.where(fl.edge_live, (length - rest) * fl.edge_stiffness / safe, 0.0)
    fx = _to_slots(s * dx, fl, t) + cx - DRAG * vx
    fy = _to_slots(s * dy, fl, t) + cy - DRAG * vy
    normal = jnp.where(py < 0, -GROUND_K * py, 0.0)
    return fx - GROUND_FRICTION * normal * jnp.tanh(vx * normal * 0.2), fy + (normal - GRAVITY)


def _lattice_global_clamp(px, py, fl, t):
    dx, dy, length, safe = _lengths(px, py, fl, t)
    rest = fl.edge_rest
    strain = length / rest
    excess = jnp.where(
        strain > GLOBAL_MAX, length - GLOBAL_MAX * rest, jnp.where(strain < GLOBAL_MIN, length - GLOBAL_MIN * rest, 0.0)
    )
    f = GLOBAL_GAIN * jnp.where(fl.edge_live, excess / (safe * 2), 0.0)
    mobile = fl.slot_mobile
    return (jnp.where(mobile, px + _to_slots(f * dx, fl, t), px), jnp.where(mobile, py + _to_slots(f * dy, fl, t), py))


def _wave_tables(fl, t: LatticeTables):
    """Each wave's per-body flags at its touched slots (done once per env step, outside the
    substeps): (active, mate on its extra slot), each (Wn, M, B); padding is inactive."""
    w, sl, pad = t.wave_pad
    return fl.wave_active[w, sl] & ~pad[..., None], fl.wave_mate_extra[w, sl]


def _lattice_rigid_clamp(px, py, flags, t: LatticeTables):
    """EvoGym's sequential rigid clamp as the constant waves (lattice.py): each touched slot of a wave
    reads its item's other end and moves by the item's correction, the waves in EvoGym's item order.
    A wave's slot lists are padded with a spare row past the slots (index S), written and never read."""
    if t.n_waves == 0:
        return px, py
    active_all, extra_all = flags
    w, sl, pad = t.wave_pad
    slots = jnp.asarray(np.where(pad, t.n_slots, sl).astype(np.int32))
    mv_all = jnp.asarray(t.wave_mate_v[w, sl])
    mx_all = jnp.asarray(t.wave_mate_x[w, sl])
    spare = jnp.zeros((1,) + px.shape[1:], px.dtype)

    def one_wave(k, xy):
        px, py = xy
        s, mv, mx, active, extra = slots[k], mv_all[k], mx_all[k], active_all[k], extra_all[k]
        x, y = px[s], py[s]
        dx = x - jnp.where(extra, px[mx], px[mv])
        dy = y - jnp.where(extra, py[mx], py[mv])
        length = jnp.sqrt(dx * dx + dy * dy)
        strain = length / 0.1
        over, under = strain >= RIGID_MAX, strain <= RIGID_MIN
        target = jnp.where(over, 0.1 * RIGID_MAX, 0.1 * RIGID_MIN)
        factor = jnp.where(active & (over | under), (length - target) / (jnp.where(active, length, 1.0) * 2), 0.0)
        return px.at[s].set(x - RIGID_GAIN * dx * factor), py.at[s].set(y - RIGID_GAIN * dy * factor)

    px, py = jax.lax.fori_loop(0, t.n_waves, one_wave, (jnp.concatenate([px, spare]), jnp.concatenate([py, spare])))
    return px[:-1], py[:-1]


def instability(count, n_surface):
    """EvoGym's self-collision detector (physics.instability): more ordered far surface pairs whose
    boxes overlap than the robot has surface cells."""
    return count > n_surface


def _batch_minor(x):
    return jnp.moveaxis(x, 0, -1)


def _batch_major(x):
    return jnp.moveaxis(x, -1, 0)


def _substeps_batched(
    state: SimState,
    action,
    parts,
    terrain: Terrain,
    layout,
    t: LatticeTables,
    capacity: Capacity,
    substeps: int = SUBSTEPS,
):
    """env_substeps for a batch (leading axis B of state, action, body parts and layout; the terrain
    shared): the body's parts are (its FastBody, its surface-cell count, its point mask)."""
    lat, n_surface, point_mask = parts
    take = jax.vmap(lambda x, idx: x[idx])
    # into the lattice (EvoGym's point order only here, once per env step)
    to_lat = lambda x: _batch_minor(take(x, lat.point_of_slot))  # noqa: E731  (S, 2, B)
    pos, vel, fdv = to_lat(state.pos), to_lat(state.vel), to_lat(state.fd_vel)
    targets = _batch_minor(jax.vmap(actuation_targets)(action, lat))  # (E, B)
    fl = jax.tree.map(_batch_minor, lat)
    waves = _wave_tables(fl, t)
    pre = _contact_pre(fl, t, terrain, capacity, state.pos.dtype)

    def substep(carry, _):
        (px, py, vx, vy, fx_, fy_), aborted, overflow = carry
        fd_b = _batch_major(jnp.stack([fx_, fy_], axis=1))  # (B, S, 2)
        contact, count, spill, _ = _lattice_contact(px, py, fd_b, fl, pre, terrain, layout, t, capacity)
        unstable = instability(count, n_surface)
        cx, cy = contact[:, 0], contact[:, 1]
        dx, dy, length, _ = _lengths(px, py, fl, t)
        rest = length + RELAX * (targets - length)

        def f(x, y, u, v):
            return _lattice_forces(x, y, u, v, rest, cx, cy, fl, t)

        h = 0.5
        a1x, a1y = f(px, py, vx, vy)
        k1 = (vx * DT, vy * DT, a1x * DT, a1y * DT)
        a2x, a2y = f(px + h * k1[0], py + h * k1[1], vx + h * k1[2], vy + h * k1[3])
        k2 = ((vx + h * k1[2]) * DT, (vy + h * k1[3]) * DT, a2x * DT, a2y * DT)
        a3x, a3y = f(px + h * k2[0], py + h * k2[1], vx + h * k2[2], vy + h * k2[3])
        k3 = ((vx + h * k2[2]) * DT, (vy + h * k2[3]) * DT, a3x * DT, a3y * DT)
        a4x, a4y = f(px + k3[0], py + k3[1], vx + k3[2], vy + k3[3])
        k4 = ((vx + k3[2]) * DT, (vy + k3[3]) * DT, a4x * DT, a4y * DT)
        inc = [jnp.where(fl.slot_mobile, (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) / 6.0, 0.0) for i in range(4)]
        nx, ny = px + inc[0], py + inc[1]
        nvx, nvy = vx + inc[2], vy + inc[3]
        nx, ny = _lattice_rigid_clamp(*_lattice_global_clamp(nx, ny, fl, t), waves, t)
        finite = jnp.all(jnp.isfinite(nx) & jnp.isfinite(ny) & jnp.isfinite(nvx) & jnp.isfinite(nvy), axis=0)
        bad = unstable | ~finite
        keep = aborted | bad
        new = (nx, ny, nvx, nvy, (nx - px) / DT, (ny - py) / DT)
        old = (px, py, vx, vy, fx_, fy_)
        st = tuple(jnp.where(keep, o, n) for o, n in zip(old, new))
        return (st, aborted | bad, overflow | (spill & ~aborted)), None

    false = jnp.zeros(layout.shape, bool)
    init = ((pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1], fdv[:, 0], fdv[:, 1]), false, false)
    (st, aborted, overflow), _ = jax.lax.scan(substep, init, None, length=substeps)

    # back to EvoGym's point order; padded points keep their place
    def back(x, y, old):
        lat_xy = _batch_major(jnp.stack([x, y], axis=1))  # (B, S, 2)
        out = take(lat_xy, lat.slot_of_point)
        real = point_mask[..., None]
        return jnp.where(real, out, old)

    new = SimState(back(st[0], st[1], state.pos), back(st[2], st[3], state.vel), back(st[4], st[5], state.fd_vel))
    final = jax.tree.map(lambda o, n: jnp.where(aborted.reshape((-1,) + (1,) * (o.ndim - 1)), o, n), state, new)
    return final, aborted, overflow


@functools.lru_cache(maxsize=None)
def _stepper(t: LatticeTables, capacity: Capacity, substeps: int):
    """The per-env env_substeps of one (tables, capacity), whose vmap (nested too) runs the batched
    kernel: a custom_vmap rule merges every batch axis into the kernel's one."""

    def kernel(state, action, body, terrain, layout):
        return _substeps_batched(state, action, body, terrain, layout, t, capacity, substeps)

    def one_env(fn, state, action, body, terrain, layout):
        one = jax.tree.map(lambda x: x[None], (state, action, body, layout))
        return jax.tree.map(lambda x: x[0], fn(one[0], one[1], one[2], terrain, one[3]))

    batched = jax.custom_batching.custom_vmap(kernel)
    per_env = jax.custom_batching.custom_vmap(functools.partial(one_env, batched))

    @batched.def_vmap
    def _(n, in_batched, *args):
        return _merge_rule(batched, kernel, n, in_batched, args, lead=1)

    @per_env.def_vmap
    def _(n, in_batched, *args):
        return _merge_rule(batched, functools.partial(one_env, kernel), n, in_batched, args, lead=0)

    return per_env


def _merge_rule(batched, plain, n, in_batched, args, lead: int):
    """vmap rule: the new batch axis (axis 0, size n) and the `lead` batch axes already there become the
    kernel's one batch axis. The terrain is shared; a batched terrain falls back to vmapping `plain`."""
    state, action, body, terrain, layout = args
    b_state, b_action, b_body, b_terrain, b_layout = in_batched
    if any(jax.tree.leaves(b_terrain)):
        axes = tuple(jax.tree.map(lambda f: 0 if f else None, ib) for ib in in_batched)
        out = jax.vmap(plain, in_axes=axes)(*args)
        return out, jax.tree.map(lambda _: True, out)
    pos = state.pos
    inner = pos.shape[1 : 1 + lead] if b_state.pos else pos.shape[:lead]

    def flat(x, was):
        x = x if was else jnp.broadcast_to(x, (n,) + x.shape)
        return x.reshape((-1,) + x.shape[1 + lead :])

    merged = [
        jax.tree.map(flat, x, b) for x, b in ((state, b_state), (action, b_action), (body, b_body), (layout, b_layout))
    ]
    out = batched(merged[0], merged[1], merged[2], terrain, merged[3])
    out = jax.tree.map(lambda x: x.reshape((n,) + tuple(inner) + x.shape[1:]), out)
    return out, jax.tree.map(lambda _: True, out)


def env_substeps(
    state: SimState,
    action,
    body: SimBody,
    terrain: Terrain,
    layout,
    tables: LatticeTables,
    capacity: Capacity,
    substeps: int = SUBSTEPS,
):
    """`substeps` (30: one env step) substeps under one action on the lattice: (state, aborted,
    overflow), as `physics.env_substeps`. The state stays in EvoGym's point order; vmap runs the
    batched kernel."""
    parts = (body.lattice, body.n_surface, body.point_mask)
    return _stepper(tables, capacity, substeps)(state, action, parts, terrain, jnp.asarray(layout, jnp.int32))
