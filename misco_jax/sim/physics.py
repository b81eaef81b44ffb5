"""EvoGym 2.0.0's mass-spring step (contact, RK4, clamps, instability) as pure, vmappable JAX functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.sim.numerics import cross, dot2, exact_div, mul, opaque, tanh
from misco_jax.sim.scene import Capacity, SimBody, Terrain

DT = 1e-4
SUBSTEPS = 30
GRAVITY = 110.0
DRAG = 0.1
RELAX = 0.006
GLOBAL_MAX, GLOBAL_MIN, GLOBAL_GAIN = 1 + 0.25, 1 - 0.25, 0.8
RIGID_MAX, RIGID_MIN, RIGID_GAIN = 1 + 0.03, 1 - 0.03, 0.5
GROUND_K = 2e6 * 7
GROUND_FRICTION = 10 * 0.2
CONTACT_K = 3e5 * 7
CONTACT_OFFSET = 0.005
CONTACT_DAMPING = 140.0
FRICTION_MU = 0.2
FRICTION_GAIN = 150.0 * 8
PARALLEL_EPS = 1e-4


@struct.dataclass
class SimState:
    """Carried physics state: positions, integrated velocities, finite-difference velocities."""

    pos: jnp.ndarray  # (Pm, 2)
    vel: jnp.ndarray  # (Pm, 2)
    fd_vel: jnp.ndarray  # (Pm, 2) used only by object contact (docs/evogym.md#velocities-and-snapshots)


def _perp(v):
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def edge_accumulate(start: jnp.ndarray, values: jnp.ndarray, body: SimBody) -> jnp.ndarray:
    """start - v at every edge's a end + v at its b end, added one edge at a time in EvoGym's order.

    Eigen applies `F(:, a) -= v` edge by edge and then `F(:, b) += v`; the incidence slots of each
    point are stored in that order, so this gather reproduces the C++ sums bit for bit."""
    gathered = values[body.point_edges]  # (P, 8, 2)
    sign = body.point_edge_sign.astype(values.dtype)[..., None]
    acc = start
    for j in range(gathered.shape[1]):
        acc = acc + sign[:, j] * gathered[:, j]
    return acc


def actuation_targets(action: jnp.ndarray, body: SimBody) -> jnp.ndarray:
    """Target length of every edge: L0 times the mean action of the actuators touching it
    (docs/evogym.md#actuation)."""
    ids = body.edge_actuators
    valid = ids >= 0
    a = jnp.where(valid, action[jnp.maximum(ids, 0)], 0.0)
    count = valid.sum(axis=1)
    total = (0.0 + a[:, 0]) + a[:, 1]  # EvoGym sums the actions, then scales by L0 / count
    return jnp.where(count > 0, mul(total, body.edge_rest / jnp.maximum(count, 1)), body.edge_rest)


# ---------------------------------------------------------------------------------------------
# contact (docs/evogym.md#contact): candidate cell pairs, compacted twice, then the narrow phase, in chunks


# the two sides of a cell meeting at each corner (TL: top, left; TR: top, right; BR: bottom, right;
# BL: bottom, left), and each side's clockwise start and end corner
_PROBE_SIDES = np.array([[0, 3], [0, 1], [2, 1], [2, 3]], dtype=np.int32)
_SIDE_START = np.array([0, 1, 2, 3], dtype=np.int32)
_SIDE_END = np.array([1, 2, 3, 0], dtype=np.int32)


def _normalized(v: jnp.ndarray) -> jnp.ndarray:
    """Eigen's normalized() of (K, 2) vectors: each component divided by the norm (a zero vector
    stays), the quotient kept as a value of its own: XLA rewrites (a / b) / c as a / (b * c), which
    put the double normalisation (below) one ulp off EvoGym here and there."""
    norm = jnp.sqrt(dot2(v, v))
    q = exact_div(v, jnp.where(norm > 0, norm, 1.0)[:, None])
    return q + 0.0 * q


def _pick(values: jnp.ndarray, index: jnp.ndarray) -> jnp.ndarray:
    """values[k, index[k, ...]] along a small axis 1, as a chain of selects (vectorises and fuses,
    unlike a gather or a one-hot reduction, which each start a kernel of their own)."""
    n = values.shape[1]
    rest = values.shape[2:]
    idx = index.reshape(index.shape + (1,) * len(rest))
    lead = (values.shape[0],) + (1,) * (index.ndim - 1)
    out = jnp.broadcast_to(values[:, 0].reshape(lead + rest), index.shape + rest)
    for j in range(1, n):
        out = jnp.where(idx == j, values[:, j].reshape(lead + rest), out)
    return out


SEARCH_FROM = 4096  # slots x words from which `compact` finds words by binary search (measured crossover)


def compact(mask: jnp.ndarray, size: int, start=0):
    """Indices of the True entries of ranks start .. start + size - 1 of a 1-D mask (padded with 0)
    and the True count.

    The mask is packed into 32-bit words; slot k finds its word from the words' running popcounts and
    then the bit by a 5-step binary search on popcounts. Every step is elementwise over the slots, so
    it vectorises; a prefix scan with a scatter (the obvious way) costs ~2.7x more on XLA-CPU, where its
    ~10 levels are each a kernel of their own and the scatter is a scalar loop. Finding each slot's word
    by comparing it with every word's running count costs slots x words: fine for a contact chunk, but
    `contact_demand`'s single chunk compacts ~11,600 corner tests into as many slots (~4 M comparisons
    per env), so from SEARCH_FROM comparisons on the word is found by a binary search (`searchsorted`):
    the same indices, 30x faster there (105 -> 3.5 ms for 8 envs). `packed_mask` and `take_ranks` are
    the two halves, for a caller that takes several windows of one mask."""
    return take_ranks(packed_mask(mask), size, start)


def packed_mask(mask: jnp.ndarray) -> tuple:
    """A 1-D mask as `compact` reads it: (its 32-bit words, their popcounts, their running popcounts)."""
    n_words = -(-mask.shape[0] // 32)
    bits = jnp.pad(mask, (0, n_words * 32 - mask.shape[0])).reshape(n_words, 32).astype(jnp.uint32)
    words = jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=1, dtype=jnp.uint32)  # bits are disjoint
    counts = jax.lax.population_count(words).astype(jnp.int32)
    return words, counts, jnp.cumsum(counts, dtype=jnp.int32)  # True entries up to and including each word


def take_ranks(packed: tuple, size: int, start=0):
    """`compact` of a mask already packed by `packed_mask`."""
    words, counts, through = packed
    n_words = words.shape[0]
    total = through[-1]
    slot = start + jnp.arange(size, dtype=jnp.int32)
    if size * n_words < SEARCH_FROM:
        word = jnp.sum((through[None, :] <= slot[:, None]).astype(jnp.int32), axis=1)
    else:  # the number of words whose running count is <= slot, as above
        word = jnp.searchsorted(through, slot, side="right", method="scan_unrolled").astype(jnp.int32)
    word = jnp.minimum(word, n_words - 1)
    rank = slot - (through[word] - counts[word])  # the wanted True's rank inside its word
    w = words[word]
    bit = jnp.zeros(size, jnp.int32)
    for width in (16, 8, 4, 2, 1):
        low = w & jnp.uint32((1 << width) - 1)
        below = jax.lax.population_count(low).astype(jnp.int32)
        upper = rank >= below
        rank = jnp.where(upper, rank - below, rank)
        bit = jnp.where(upper, bit + width, bit)
        w = jnp.where(upper, w >> jnp.uint32(width), low)
    return jnp.where(slot < total, word * 32 + bit, 0), total


def _narrow_phase(a, b, valid, cell_corners, all_cells, all_sides, fd_vel, acc, hit_from, *, contacts: int):
    """One chunk of the narrow phase (docs/evogym.md#contact; `contact_forces` builds the inputs): the leaf
    visits (a, b) of EvoGym's tree walk, in the walk's order, each resolved in both directions, (a in b)
    right before (b in a) as `resolve_object_collisions` does, and their corner hits of ranks
    hit_from .. hit_from + contacts - 1, scattered into the forces `acc`. Returns acc and the number
    of hits of these visits. Chunks run in order add every hit's forces in the same order as one
    chunk holding them all; empty slots add exact zeros."""
    ids, forces, n_hits = hit_updates(
        a, b, valid, cell_corners, all_cells, all_sides, fd_vel, hit_from, contacts=contacts
    )
    # XLA-CPU's scatter applies its updates in order (a GPU's atomic scatter-add makes no promise of
    # order); terrain ids are >= pm and dropped
    return acc.at[ids].add(forces, mode="drop"), n_hits


def hit_updates(a, b, valid, cell_corners, all_cells, all_sides, fd_vel, hit_from, *, contacts: int):
    """The force updates of `_narrow_phase`'s hits, in the order EvoGym adds them: point ids
    (6 * contacts,) and forces (6 * contacts, 2), and the number of hits."""
    dtype, pm = fd_vel.dtype, fd_vel.shape[0]
    m_cell = jnp.stack([a, b], 1).reshape(-1)
    r_cell = jnp.stack([b, a], 1).reshape(-1)
    pvalid = jnp.stack([valid, valid], 1).reshape(-1)

    # stage 2: each corner P of M tested against cell Rf (shared corners skipped, closed inside test)
    m_pts = all_cells[m_cell]  # (K1, 4)
    r_pts = all_cells[r_cell]  # (K1, 4)
    p_pos = cell_corners[m_cell]  # (K1, 4, 2)
    r_pos = cell_corners[r_cell]  # (K1, 4, 2)
    shared = jnp.any(m_pts[:, :, None] == r_pts[:, None, :], axis=-1)  # (K1, 4)
    rel = r_pos[:, None, :, :] - p_pos[:, :, None, :]  # (K1, 4 corners P, 4 corners of Rf, 2)
    tl, tr, br, bl = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :], rel[..., 3, :]
    alpha, beta, gamma = cross(tl, tr), cross(tr, br), cross(br, tl)
    delta, eps = cross(tl, bl), cross(bl, br)
    halves = jnp.stack([(gamma * alpha >= 0) & (gamma * beta >= 0), (gamma * delta >= 0) & (gamma * eps >= 0)], -1)
    hit = jnp.any((pvalid[:, None] & ~shared)[..., None] & halves, axis=-1)  # (K1, 4) inside, as a reduction

    hsel, n_hits = compact(hit.reshape(-1), contacts, hit_from)
    hvalid = hit_from + jnp.arange(contacts) < n_hits
    pair_idx, corner = hsel // 4, hsel % 4
    w = hvalid.astype(dtype)
    m_p = m_pts[pair_idx]  # (K2, 4)
    r_p = r_pts[pair_idx]  # (K2, 4)
    pid = _pick(m_p, corner)
    m_pos = p_pos[pair_idx]  # (K2, 4, 2)
    P = _pick(m_pos, corner)  # (K2, 2)
    ra = r_pos[pair_idx]  # (K2, 4, 2): candidate side j runs from corner j to corner j + 1 (clockwise)
    rb = jnp.roll(ra, -1, axis=1)
    surface = all_sides[r_cell[pair_idx]]  # (K2, 4)

    # probe edges: M's two sides at corner P, in EvoGym's stored orientation (which decides the
    # rounding of the segment parameters at exact endpoint contacts). Sides run clockwise, except that
    # interior bottom and left sides keep their creation direction (left to right, top to bottom).
    m_surface = all_sides[m_cell[pair_idx]]  # (K2, 4)
    probe_side = jnp.asarray(_PROBE_SIDES)[corner]  # (K2, 2)
    pa_slot = jnp.asarray(_SIDE_START)[probe_side]
    pb_slot = jnp.asarray(_SIDE_END)[probe_side]
    flip = ~_pick(m_surface.astype(jnp.int32), probe_side).astype(bool) & (probe_side >= 2)
    pa_slot, pb_slot = jnp.where(flip, pb_slot, pa_slot), jnp.where(flip, pa_slot, pb_slot)
    a1 = _pick(m_pos, pa_slot)  # (K2, 2, 2)
    b1 = _pick(m_pos, pb_slot)

    # segment test of each probe edge e1 against each candidate side e2 (docs/evogym.md#narrow-phase)
    d1 = b1 - a1  # (K2, 2, 2)
    d2 = rb - ra  # (K2, 4, 2)
    d1e, d2e = d1[:, :, None, :], d2[:, None, :, :]
    det = -mul(d1e[..., 0], d2e[..., 1]) + mul(d2e[..., 0], d1e[..., 1])  # (K2, 2, 4)
    q = ra[:, None, :, :] - a1[:, :, None, :]
    safe = jnp.where(jnp.abs(det) < PARALLEL_EPS, 1.0, det)
    t = (-mul(d2e[..., 1], q[..., 0]) + mul(d2e[..., 0], q[..., 1])) / safe
    s = (-mul(d1e[..., 1], q[..., 0]) + mul(d1e[..., 0], q[..., 1])) / safe
    crosses = (jnp.abs(det) >= PARALLEL_EPS) & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)
    viable = surface & jnp.any(crosses, axis=1)  # (K2, 4)
    seg_len = jnp.sqrt(dot2(d2, d2))
    dist = jnp.where(
        seg_len < 1e-6, 1000.0, jnp.abs(cross(d2, P[:, None, :] - ra)) / jnp.where(seg_len < 1e-6, 1.0, seg_len)
    )
    # argmin over the 4 edges, first minimum winning ties, as an elementwise select chain: it fuses,
    # and unlike argmin's variadic reduction its lowering does not take a dtype from the process's x64
    # setting (argmin of float64 fails to lower in a jit called with x64 off)
    masked = jnp.where(viable, dist, jnp.inf)
    best, low = jnp.zeros(masked.shape[:1], jnp.int32), masked[:, 0]
    for k in range(1, 4):
        better = masked[:, k] < low
        best, low = jnp.where(better, k, best), jnp.where(better, masked[:, k], low)
    active = hvalid & jnp.any(viable, axis=1)
    depth = _pick(dist, best)
    ea = _pick(ra, best)
    eb = _pick(rb, best)
    a_id = _pick(r_p, best)
    b_id = _pick(r_p, (best + 1) % 4)

    # penalty, damping and friction (docs/evogym.md#contact-force), in the C++ order of operations
    n = _normalized(_perp(eb - ea))  # Edge::get_normal
    normal = mul(n * opaque(CONTACT_K, n), (CONTACT_OFFSET + depth)[:, None])
    n_mag = jnp.sqrt(dot2(normal, normal))
    # EvoGym's damping and friction directions normalise `Edge::get_normal` again, though it is
    # normalised already: the second division moves the last bit of about a third of all normals
    n = _normalized(n)

    def mobile_vel(ids):  # terrain points (ids >= pm) do not move
        return jnp.where((ids < pm)[:, None], fd_vel[jnp.minimum(ids, pm - 1)], 0.0)

    u_p, u_a, u_b = mobile_vel(pid), mobile_vel(a_id), mobile_vel(b_id)

    def along_n(u):
        return dot2(n, u)[:, None]

    damp_p = mul((n * -1.0) * along_n(u_p), CONTACT_DAMPING)
    damp_a = mul(n * along_n(u_a), CONTACT_DAMPING)
    damp_b = mul(n * along_n(u_b), CONTACT_DAMPING)
    tau = _perp(n)
    xi = dot2(tau, u_p)
    flip = xi < 0
    tau = jnp.where(flip[:, None], -tau, tau)
    xi = jnp.abs(xi)
    mu_n = jnp.where(active, FRICTION_MU * n_mag, 1.0)  # unused slots must not make 0/0
    fric = ((opaque(FRICTION_GAIN, tau) * tau) * -1.0) * opaque(FRICTION_MU, tau)
    fric = mul(fric * n_mag[:, None], tanh(xi / mu_n)[:, None])
    live = active[:, None]
    wa = w[:, None]
    # EvoGym adds each hit's forces as six updates, in this order: P += N + D_P, a -= N/2 + D_a/2,
    # b -= N/2 + D_b/2, then P += T, a -= T/2, b -= T/2
    parts = [
        (normal + damp_p, wa),
        (normal / 2 + damp_a / 2, -wa),
        (normal / 2 + damp_b / 2, -wa),
        (fric, wa),
        (fric / 2, -wa),
        (fric / 2, -wa),
    ]
    forces = jnp.stack([jnp.where(live, s * v, 0.0) for v, s in parts], 1).reshape(-1, 2)
    ids = jnp.stack([pid, a_id, b_id, pid, a_id, b_id], 1).reshape(-1)
    return ids, forces, n_hits


# margin of the corner-in-box test, far above the rounding of the narrow phase's cross products
REACH_MARGIN = 1e-5


def reach(corners, lo, hi, shared):
    """(Cd, Cd) whether some corner of cell i, not shared with cell j, lies in j's box widened by
    REACH_MARGIN; corners (Cd, 4, 2), boxes (Cd, 2), shared (Cd, 4, Cd) from the body.

    The narrow phase makes a contact only where a corner of one cell, not shared with the other, lies
    in the other cell (docs/evogym.md#broad-phase), hence in its box. A pair in which neither cell reaches
    the other produces no corner hit, and dropping it leaves the order of every other hit unchanged, so the
    forces keep their bits. Adjacent cells of one body always overlap as boxes but rarely reach each other:
    on Walker-v0 this leaves about 1 directed pair per substep of the 79 the box test keeps."""
    c = corners[:, :, None, :]  # (Cd, 4, 1, 2)
    inside = jnp.all((c >= lo[None, None] - REACH_MARGIN) & (c <= hi[None, None] + REACH_MARGIN), axis=-1)
    return jnp.any(inside & ~shared, axis=1)


def window_candidates(lo, hi, surf, occ, t_lo, t_hi, win: int):
    """Moving cells against terrain cells: a win x win window of world voxels anchored at each moving
    cell's floor(lo / 0.1) - 1 (docs/evogym.md#terrain-window). Returns the (Cd * win * win,) box-overlap
    mask, the window's terrain cell ids (Cd, win * win) (-1 where none) and whether some surface cell spans
    more voxels than the window holds. Candidates are ordered (cell, y, x), so a wider window keeps the
    relative order of the candidates a narrower one found, and hence the forces' bits."""
    cd = lo.shape[0]
    cell_lo = jnp.floor(exact_div(lo, 0.1)).astype(jnp.int32)
    anchor = cell_lo - 1  # (Cd, 2)
    offs = jnp.arange(win, dtype=jnp.int32)
    gx = anchor[:, 0, None, None] + offs[None, None, :]  # (Cd, 1, win)
    gy = anchor[:, 1, None, None] + offs[None, :, None]  # (Cd, win, 1)
    gh, gw = occ.shape
    inside = (gx >= 0) & (gx < gw) & (gy >= 0) & (gy < gh)
    sid = jnp.where(inside, occ[jnp.clip(gy, 0, gh - 1), jnp.clip(gx, 0, gw - 1)], -1).reshape(cd, -1)
    sidc = jnp.maximum(sid, 0)
    t_box = (lo[:, None] <= t_hi[sidc]) & (hi[:, None] >= t_lo[sidc])
    # ends in a reduction over every condition, so XLA computes the mask once instead of re-fusing it
    # into each consumer (optimisation barriers are dropped on CPU)
    ds_overlap = jnp.all(jnp.concatenate([t_box, ((sid >= 0) & surf[:, None])[..., None]], axis=-1), axis=-1)
    span = jnp.floor(exact_div(hi, 0.1)).astype(jnp.int32) - cell_lo
    return ds_overlap.reshape(-1), sid, jnp.any(surf[:, None] & (span > win - 2))


_narrow_phase_jit = jax.jit(_narrow_phase, static_argnames=("contacts",))

KEY_BITS = 31  # bits of the walk path per int32 key word (non-negative words compare as the bits do)
RANK_BASE = 1 << 12  # object ranks are below this (a pair's rank is rank_a * RANK_BASE + rank_b)


def node_areas(lo, hi, body: SimBody, terrain: Terrain, layout) -> jnp.ndarray:
    """The box area of every internal tree node this substep, as EvoGym's `recompute_bbs` refits
    them: [robot's | movable objects' | static objects' (fixed, from the host)]. A refit pass sets
    every internal node from its children; after as many passes as the tallest tree is high, each
    box is the union of its leaves' (min and max are exact in any order)."""
    t_lo, t_hi = terrain.cell_lo[layout].astype(lo.dtype), terrain.cell_hi[layout].astype(lo.dtype)
    children = jnp.concatenate([body.node_children, terrain.dyn_children[layout]])  # (N, 2)
    n = children.shape[0]

    def refit(_, boxes):
        n_lo, n_hi = boxes
        all_lo = jnp.concatenate([lo, n_lo, t_lo])
        all_hi = jnp.concatenate([hi, n_hi, t_hi])
        return (
            jnp.minimum(all_lo[children[:, 0]], all_lo[children[:, 1]]),
            jnp.maximum(all_hi[children[:, 0]], all_hi[children[:, 1]]),
        )

    zeros = jnp.zeros((n, 2), lo.dtype)
    levels = jnp.maximum(body.tree_levels, terrain.dyn_levels[layout])
    n_lo, n_hi = jax.lax.fori_loop(0, levels, refit, (zeros, zeros))
    ext = n_hi - n_lo
    return jnp.concatenate([ext[:, 0] * ext[:, 1], terrain.static_area[layout].astype(lo.dtype)])


def walk_keys(a, b, tables) -> tuple:
    """Sort keys of leaf visits (a, b) in EvoGym's tree-walk order (`resolve_collisions`).

    EvoGym walks the object pairs i <= j in its object order and, inside a pair, descends the two
    trees from their roots: at two internal nodes the one of larger area (the first on ties), at a
    leaf the other tree, child a before child b. Areas shrink down a path, so the walk merges the two
    root-to-leaf paths by area, largest first, the first tree's node first on ties: a visit's path is
    that merge's sequence of child bits, and visits come in the lexicographic order of their paths.
    The key is (pair rank, path bits packed from the most significant end of KEY_BITS-bit words)."""
    rank, depth, anc, bits, area = (tables[k] for k in ("rank", "depth", "anc", "bits", "area"))
    d = anc.shape[1]
    slot = jnp.arange(d)
    da, db = depth[a], depth[b]
    va, vb = slot[None] < da[:, None], slot[None] < db[:, None]  # (n, D)
    area_a, area_b = area[anc[a]], area[anc[b]]  # (n, D)
    # position of each path bit in the merge: its index plus the other path's nodes that go first
    before_a = jnp.sum(vb[:, None, :] & (area_b[:, None, :] > area_a[:, :, None]), axis=2)
    before_b = jnp.sum(va[:, :, None] & (area_a[:, :, None] >= area_b[:, None, :]), axis=1)
    pos_a, pos_b = slot[None] + before_a, slot[None] + before_b
    n_words = -(-2 * d // KEY_BITS)
    words = []
    for w in range(n_words):

        def packed(pos, valid, bit):
            here = valid & (pos // KEY_BITS == w)
            shift = (KEY_BITS - 1) - pos % KEY_BITS
            return jnp.sum(jnp.where(here, bit << shift, 0), axis=1)

        words.append(packed(pos_a, va, bits[a]) + packed(pos_b, vb, bits[b]))
    return tuple(k.astype(jnp.int32) for k in (rank[a] * RANK_BASE + rank[b], *words))


def _key_after(keys: tuple, threshold: tuple) -> jnp.ndarray:
    """keys > threshold, lexicographically."""
    gt = jnp.zeros(keys[0].shape, bool)
    eq = jnp.ones(keys[0].shape, bool)
    for k, t in zip(keys, threshold):
        gt = gt | (eq & (k > t))
        eq = eq & (k == t)
    return gt


def _visits(sel, c, sid, *, n_dd: int, win: int):
    """Decode candidate indices into leaf visits (a, b): the candidates are [moving-moving pairs i < j
    | moving-terrain window slots], then the same again reversed (kept for pairs inside one object
    only: EvoGym's walk of an object against itself meets both (x, y) and (y, x)). A pair of two
    objects is oriented as EvoGym's walk takes it: the earlier object in its order first."""
    cd = c["lo"].shape[0]
    n_ds = sid.size
    n1 = n_dd + n_ds
    rev = sel >= n1
    base = jnp.where(rev, sel - n1, sel)
    iu, ju = c["pairs"]
    is_dd = base < n_dd
    k_dd = jnp.clip(base, 0, n_dd - 1)
    k_ds = jnp.clip(base - n_dd, 0, n_ds - 1)
    first = jnp.where(is_dd, iu[k_dd], k_ds // (win * win))
    second = jnp.where(is_dd, ju[k_dd], sid.reshape(-1)[k_ds] + cd)
    rank = c["keys"]["rank"]
    swap = rev | (rank[second] < rank[first])
    return (jnp.where(swap, second, first).astype(jnp.int32), jnp.where(swap, first, second).astype(jnp.int32))


def _candidates(c, dd_mask, ds_mask, sid):
    """The candidate mask [forward | reversed]: the reversed copy keeps the pairs inside one object."""
    cd = c["lo"].shape[0]
    iu, ju = c["pairs"]
    obj = c["all_objects"]
    same_dd = obj[iu] == obj[ju]
    same_ds = obj[:cd][:, None] == obj[jnp.maximum(sid, 0) + cd]
    forward = jnp.concatenate([dd_mask, ds_mask])
    return jnp.concatenate([forward, forward & jnp.concatenate([same_dd, same_ds.reshape(-1)])])


def _ordered_contact(c, dd_mask, ds_mask, sid, fd_vel, capacity: Capacity):
    """Every leaf visit's forces, added in EvoGym's walk order (`walk_keys`), in passes.

    Each pass selects the next `capacity.sorted_visits` visits in key order: it streams over the candidates
    in blocks of `capacity.pairs / 2` (index order), merging each block into a sorted buffer of the
    smallest keys above the last pass's. The narrow phase then resolves the buffer `pairs / 2` visits
    at a time, their hits `capacity.contacts` at a time. So no buffer can overflow and the sizes set
    only the speed: the visits and their order do not depend on them. A substep of n visits streams
    about (n / block) * ceil(n / buffer) blocks: one on Walker-v0's bodies, about 6-16 on the large
    scenes (BridgeWalker-v0 about 90 visits at rest, which took 36 with a one-chunk buffer;
    DEVELOPERS.md, "Parity")."""
    n_dd = dd_mask.shape[0]
    win = capacity.window
    packed = packed_mask(_candidates(c, dd_mask, ds_mask, sid))  # once: each block takes a window of it
    n_total = packed[2][-1].astype(jnp.int32)
    h, kb = capacity.pairs // 2, capacity.sorted_visits(c["lo"].shape[0])
    n_keys = 1 + -(-2 * c["keys"]["anc"].shape[1] // KEY_BITS)
    top = jnp.iinfo(jnp.int32).max
    args = (c["cell_corners"], c["all_cells"], c["all_sides"], fd_vel)

    def next_visits(threshold):
        def block(carry):
            keys, a, b, valid, i = carry
            sel, _ = take_ranks(packed, h, i * h)
            fresh = i * h + jnp.arange(h) < n_total
            na, nb = _visits(sel, c, sid, n_dd=n_dd, win=win)
            nkeys = walk_keys(na, nb, c["keys"])
            fresh = fresh & _key_after(nkeys, threshold)
            all_valid = jnp.concatenate([valid, fresh])
            merged = jax.lax.sort(
                ((~all_valid).astype(jnp.int32),)
                + tuple(jnp.concatenate([k, nk]) for k, nk in zip(keys, nkeys))
                + (jnp.concatenate([a, na]), jnp.concatenate([b, nb])),
                num_keys=1 + n_keys,
            )
            out = tuple(m[:kb] for m in merged)
            return out[1 : 1 + n_keys], out[1 + n_keys], out[2 + n_keys], out[0] == 0, i + 1

        empty = (
            tuple(jnp.full(kb, top, jnp.int32) + batched for _ in range(n_keys)),
            jnp.zeros(kb, jnp.int32) + batched,
            jnp.zeros(kb, jnp.int32) + batched,
            jnp.zeros(kb, bool) | (batched > 0),
            batched,
        )
        return jax.lax.while_loop(lambda carry: carry[4] * h < n_total, block, empty)[:4]

    def one_pass(carry):
        acc, threshold, done, _ = carry
        keys, a, b, valid = next_visits(threshold)
        n_valid = jnp.sum(valid, dtype=jnp.int32)

        def chunk(cc):
            acc, j = cc
            ca, cb, cv = (jax.lax.dynamic_slice_in_dim(x, j * h, h) for x in (a, b, valid))

            def hits(hc):
                acc, hit_from, _ = hc
                acc, n_hits = _narrow_phase_jit(ca, cb, cv, *args, acc, hit_from, contacts=capacity.contacts)
                return acc, hit_from + capacity.contacts, hit_from + capacity.contacts < n_hits

            return jax.lax.while_loop(lambda hc: hc[2], hits, (acc, batched, n_total > 0))[0], j + 1

        acc = jax.lax.while_loop(lambda cc: cc[1] * h < n_valid, chunk, (acc, batched))[0]
        last = jnp.maximum(n_valid - 1, 0)
        return acc, tuple(k[last] for k in keys), done + n_valid, n_valid > 0

    # the loop constants depend on the candidates, so that under vmap they are batched from the start
    # (else vmap traces each loop body twice to find which carries are batched)
    batched = 0 * n_total
    init = (
        jnp.zeros_like(fd_vel),
        tuple(jnp.full((), -1, jnp.int32) + batched for _ in range(n_keys)),
        batched,
        n_total >= 0,
    )
    # keys are unique (two visits' paths differ where they part), so every pass takes a visit while
    # some are left; the last flag also ends the loop on a pass without one (non-finite areas)
    return jax.lax.while_loop(lambda carry: (carry[2] < n_total) & carry[3], one_pass, init)[0]


def _contact_inputs(pos: jnp.ndarray, body: SimBody, terrain: Terrain, layout) -> dict:
    """What the contact chunks (and `contact_demand`) read: each cell's corners and box, the moving
    cells' box-overlap matrix and its unordered pairs, the layout's terrain tables, and the tree
    tables of every cell ([moving | terrain]) with this substep's node areas (`walk_keys`)."""
    dtype = pos.dtype
    cd = body.cell_points.shape[0]
    t_points = terrain.points[layout].astype(dtype)
    corners = pos[body.cell_points]  # (Cd, 4, 2)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    surf = body.cell_surface
    # ends in a reduction, like the window mask (window_candidates)
    box = (lo[:, None, :] <= hi[None, :, :]) & (hi[:, None, :] >= lo[None, :, :])
    overlap = jnp.all(jnp.concatenate([box, (surf[:, None] & surf[None, :])[..., None]], axis=-1), axis=-1)
    iu, ju = np.triu_indices(cd, k=1)
    r = reach(corners, lo, hi, body.cell_shared)
    touch = overlap & (r | r.T)
    d = max(body.cell_anc.shape[-1], terrain.cell_anc.shape[-1])

    def widen(x):
        return jnp.pad(x, ((0, 0), (0, d - x.shape[-1])))

    keys = dict(
        rank=jnp.concatenate([body.cell_rank, terrain.cell_rank]),
        depth=jnp.concatenate([body.cell_depth, terrain.dyn_cell_depth[layout], terrain.cell_depth[layout]]),
        anc=jnp.concatenate(
            [widen(body.cell_anc), widen(terrain.dyn_cell_anc[layout]), widen(terrain.cell_anc[layout])]
        ),
        bits=jnp.concatenate(
            [widen(body.cell_bits), widen(terrain.dyn_cell_bits[layout]), widen(terrain.cell_bits[layout])]
        ),
        area=node_areas(lo, hi, body, terrain, layout),
    )
    return dict(
        lo=lo,
        hi=hi,
        surf=surf,
        overlap=overlap,
        keys=keys,
        dd_mask=touch.reshape(-1)[jnp.asarray(iu * cd + ju, dtype=jnp.int32)],  # unordered pairs i < j
        pairs=(jnp.asarray(iu, jnp.int32), jnp.asarray(ju, jnp.int32)),  # the moving cells of each of them
        # every cell's corner positions, gathered once: pairs then copy a cell's 4 corners in one slice
        cell_corners=jnp.concatenate([corners, t_points[terrain.cell_points]]),
        all_cells=jnp.concatenate([body.cell_points, terrain.cell_ids]),  # one id space (Terrain.cell_ids)
        all_sides=jnp.concatenate([body.cell_side_surface, terrain.cell_side_surface]),
        all_objects=jnp.concatenate([body.cell_object, terrain.cell_object]),
        occ=terrain.occupancy[layout],
        t_lo=terrain.cell_lo[layout].astype(dtype),
        t_hi=terrain.cell_hi[layout].astype(dtype),
    )


def contact_forces(pos: jnp.ndarray, fd_vel: jnp.ndarray, body: SimBody, terrain: Terrain, layout, capacity: Capacity):
    """Object-contact forces on the moving points, the moving cells' box-overlap matrix (for the
    instability check) and a flag raised only when a cell box spans more voxel boundaries than the
    terrain window holds (`window - 2`; a box under 0.2 wide never does, and the clamps hold a cell
    to about 0.18).

    The leaf visits are resolved in EvoGym's walk order, in chunks (`_ordered_contact`): no buffer
    can overflow, and the chunk sizes set only the speed. Under vmap the loops run until the env with
    the most chunks is done (vmapped `while_loop`s). The narrow phase is jitted per chunk size
    (`_narrow_phase_jit`): JAX traces it once and reuses the jaxpr at every call site; XLA inlines it."""
    c = _contact_inputs(pos, body, terrain, layout)
    ds_mask, sid, window_spill = window_candidates(
        c["lo"], c["hi"], c["surf"], c["occ"], c["t_lo"], c["t_hi"], capacity.window
    )
    contact = _ordered_contact(c, c["dd_mask"], ds_mask, sid, fd_vel, capacity)
    return contact, c["overlap"], window_spill


def contact_demand(pos: jnp.ndarray, fd_vel: jnp.ndarray, body: SimBody, terrain: Terrain, layout, capacity: Capacity):
    """What one substep's contact needs (diagnostics, benchmarks/contact_hunt.py): the directed cell
    pairs (two per leaf visit) and corner hits the narrow phase finds in one chunk holding every
    candidate, and the widest surface-cell box in voxels (floor(hi / 0.1) - floor(lo / 0.1)), against
    which the window of `capacity.window` holds spans up to `window - 2`."""
    c = _contact_inputs(pos, body, terrain, layout)
    win = capacity.window
    ds_mask, sid, _ = window_candidates(c["lo"], c["hi"], c["surf"], c["occ"], c["t_lo"], c["t_hi"], win)
    cand = _candidates(c, c["dd_mask"], ds_mask, sid)
    n = cand.shape[0]
    sel, n_visits = compact(cand, n)
    a, b = _visits(sel, c, sid, n_dd=c["dd_mask"].shape[0], win=win)
    valid = jnp.arange(n) < n_visits
    zero = jnp.zeros((), jnp.int32)
    _, n_hits = _narrow_phase(
        a,
        b,
        valid,
        c["cell_corners"],
        c["all_cells"],
        c["all_sides"],
        fd_vel,
        jnp.zeros_like(fd_vel),
        zero,
        contacts=8 * n,
    )
    lo, hi = c["lo"], c["hi"]
    span = jnp.floor(exact_div(hi, 0.1)).astype(jnp.int32) - jnp.floor(exact_div(lo, 0.1)).astype(jnp.int32)
    return 2 * n_visits, n_hits, jnp.max(jnp.where(c["surf"][:, None], span, 0))


def instability(overlap: jnp.ndarray, body: SimBody) -> jnp.ndarray:
    """EvoGym's self-collision detector on the start-of-substep boxes (docs/evogym.md#instability)."""
    cr = body.unstable_pairs.shape[0]
    count = jnp.sum(overlap[:cr, :cr] & body.unstable_pairs)
    return count > body.n_surface


# ---------------------------------------------------------------------------------------------
# integration


def _spring_and_body_forces(x, w, rest, contact, body: SimBody):
    a, b = body.edge_points[:, 0], body.edge_points[:, 1]
    d = x[a] - x[b]
    length = jnp.sqrt(dot2(d, d))
    safe = jnp.where(body.edge_mask, length, 1.0)
    s = jnp.where(body.edge_mask, (length - rest) * body.edge_stiffness / safe, 0.0)
    force = edge_accumulate(jnp.zeros_like(x), s[:, None] * d, body)
    force = force + mul(w, -DRAG)
    # gravity as a traced value: as a constant, XLA's simplifier moves it behind the contact forces,
    # ((S + D) + C) + G, where EvoGym adds ((S + D) + G) + C
    force = jnp.stack([force[:, 0], force[:, 1] + opaque(-GRAVITY, x[:, 1])], axis=-1)
    force = force + contact
    y = x[:, 1]
    normal = jnp.where(y < 0, mul(-GROUND_K, y), 0.0)
    fx = mul(-GROUND_FRICTION, mul(normal, tanh(mul(w[:, 0] * normal, 0.2))))
    return force + jnp.stack([fx, normal], axis=-1)


def _global_clamp(pos, body: SimBody):
    """EvoGym's simultaneous +-25 % clamp (docs/evogym.md#length-clamps); immobile points keep their
    positions."""
    a, b = body.edge_points[:, 0], body.edge_points[:, 1]
    d = pos[a] - pos[b]
    length = jnp.sqrt(dot2(d, d))
    safe = jnp.where(body.edge_mask, length, 1.0)
    strain = length / body.edge_rest
    excess = jnp.where(
        strain > GLOBAL_MAX,
        length - mul(GLOBAL_MAX, body.edge_rest),
        jnp.where(strain < GLOBAL_MIN, length - mul(GLOBAL_MIN, body.edge_rest), 0.0),
    )
    corr = (d * jnp.where(body.edge_mask, excess / (safe * 2), 0.0)[:, None]) * GLOBAL_GAIN
    return jnp.where(body.point_mobile[:, None], edge_accumulate(pos, corr, body), pos)


def _rigid_clamp(pos, body: SimBody):
    """EvoGym's sequential +-3% pass on rigid cells, bit-identical, as waves of point-disjoint items.

    Running the waves in order, each vectorised, is the sequential loop. Each wave is one pass over
    the points, each point reading its partner in the wave's item (an item seen from its other end
    gives -d, so both ends get EvoGym's update bit for bit): no scatter. x and y are carried as two
    arrays: each update then reads the per-point factor once, so XLA computes the square root and
    the divisions in one kernel instead of one kernel each (~8 % of a step for sampled bodies)."""

    def one_wave(k, xy):
        px, py = xy
        mate, has = body.wave_partner[k], body.wave_has[k]
        dx, dy = px - px[mate], py - py[mate]
        length = jnp.sqrt(mul(dx, dx) + mul(dy, dy))
        safe = jnp.where(has, length, 1.0)
        strain = exact_div(length, 0.1)
        over, under = strain >= RIGID_MAX, strain <= RIGID_MIN
        c1 = jnp.where(over, (length - 0.1 * RIGID_MAX) / (safe * 2), 0.0)
        c2 = jnp.where(under, (length - 0.1 * RIGID_MIN) / (safe * 2), 0.0)
        factor = jnp.where(has & (over | under), c1 + c2, 0.0)
        move = factor != 0  # EvoGym moves only these (a zero correction would move nothing either)
        return (
            jnp.where(move, px + -RIGID_GAIN * (dx * factor), px),
            jnp.where(move, py + -RIGID_GAIN * (dy * factor), py),
        )

    px, py = jax.lax.fori_loop(0, body.n_waves, one_wave, (pos[:, 0], pos[:, 1]))
    return jnp.stack([px, py], axis=-1)


def substep(state: SimState, targets, body: SimBody, terrain: Terrain, layout, capacity: Capacity):
    """One 1e-4 s substep in EvoGym's order (docs/evogym.md#integration); returns the new state and its
    flags."""
    pos, vel = state.pos, state.vel
    contact, overlap, overflow = contact_forces(pos, state.fd_vel, body, terrain, layout, capacity)
    unstable = instability(overlap, body)
    a, b = body.edge_points[:, 0], body.edge_points[:, 1]
    d = pos[a] - pos[b]
    length = jnp.sqrt(dot2(d, d))
    rest = length + mul(RELAX, targets - length)

    def f(x, w):
        return _spring_and_body_forces(x, w, rest, contact, body)

    k1x, k1v = mul(vel, DT), mul(f(pos, vel), DT)
    k2x, k2v = mul(vel + k1v * 0.5, DT), mul(f(pos + k1x * 0.5, vel + k1v * 0.5), DT)
    k3x, k3v = mul(vel + k2v * 0.5, DT), mul(f(pos + k2x * 0.5, vel + k2v * 0.5), DT)
    k4x, k4v = mul(vel + k3v, DT), mul(f(pos + k3x, vel + k3v), DT)
    # every point goes through the RK4 stages, immobile ones too (their stage drift reaches mobile
    # neighbours through springs, docs/evogym.md#integration); only the final increment of an immobile point
    # is dropped
    live = body.point_mobile[:, None]
    new_pos = pos + jnp.where(live, exact_div(k1x + 2 * k2x + 2 * k3x + k4x, 6.0), 0.0)
    new_vel = vel + jnp.where(live, exact_div(k1v + 2 * k2v + 2 * k3v + k4v, 6.0), 0.0)
    new_pos = _rigid_clamp(_global_clamp(new_pos, body), body)
    fd_vel = exact_div(new_pos - pos, DT)
    finite = jnp.all(jnp.isfinite(new_pos)) & jnp.all(jnp.isfinite(new_vel))
    return SimState(new_pos, new_vel, fd_vel), unstable | ~finite, overflow


def env_substeps(state: SimState, action, body: SimBody, terrain: Terrain, layout, capacity: Capacity):
    """30 substeps under one action. Returns (state, aborted, overflow).

    On an instability abort EvoGym stores no snapshot; here the pre-step state is returned, which is
    what every observation and reward of that step reads
    (docs/evogym.md#velocities-and-snapshots)."""
    targets = actuation_targets(action, body)

    def body_fn(carry, _):
        st, aborted, overflow = carry
        new, unstable, ovf = substep(st, targets, body, terrain, layout, capacity)
        keep = aborted | unstable
        st = jax.tree.map(lambda old, nw: jnp.where(keep, old, nw), st, new)
        return (st, aborted | unstable, overflow | (ovf & ~aborted)), None

    # The flags start False but depend on the state, so under vmap they carry its batch axis from the
    # start: from a constant False, vmap's scan rule would batch the substep twice to find the carry's
    # fixed point (the flags become batched after one substep), doubling the time to trace a step.
    false = jnp.isnan(state.pos[0, 0]) & False
    init = (state, false, false)
    (final, aborted, overflow), _ = jax.lax.scan(body_fn, init, None, length=SUBSTEPS)
    final = jax.tree.map(lambda old, nw: jnp.where(aborted, old, nw), state, final)
    return final, aborted, overflow
