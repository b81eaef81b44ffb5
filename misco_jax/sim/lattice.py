"""The fast physics' layout: one lattice of point slots, springs and cells shared by every body of a
batch, so that every gather and scatter of the substep has compile-time constant indices.

Slots: the (H+1)(W+1) vertices of the capacity box, then one extra slot per interior vertex, then the
task's movable objects' points (the same ids as in `SimState`: the robot's capacity is 2HW + 2 slots,
as many as the vertex and extra slots). Two cells that meet only at a corner (a diagonal-only pair,
the two other cells around the vertex empty) have one point each there: the upper cell keeps the
vertex slot and the lower one takes the extra slot. A lattice edge's end can sit on either, so every
end names both candidate slots (the same slot twice where no extra slot exists) and a body says which
one it uses.

Edges: the robot's 110 (5x5) lattice edges (horizontal sides, vertical sides, then the two diagonals
of each cell), then the objects' edges. Each slot sums a constant list of up to 8 edge-end terms; a
body's weights say which terms are live (sign, edge present, end on this slot). The rigid clamp runs
over a constant sequence of items in EvoGym's order (row-major cells, sides top, right, bottom, left,
then the objects'), cut into waves whose items touch disjoint candidate slots: a body's absent items
are no-ops, so the waves keep EvoGym's Gauss-Seidel order for every body.

EvoGym's point order appears only at the boundary: `point_of_slot` and `slot_of_point` map states in
and out once per env step."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from misco_jax.bodies import RIGID
from misco_jax.sim.body import BL, BOTTOM, BR, LEFT, RIGHT, TL, TOP, TR, ObjectTopology, as_body_grid, compile_object
from misco_jax.sim.scene import POINT_DEGREE, Capacity, FastBody, WorldSpec, moving_cells, moving_objects

_CORNER_DV = {TL: (0, 0), TR: (0, 1), BR: (1, 1), BL: (1, 0)}  # (dr, dc) of each corner's vertex


@dataclasses.dataclass(frozen=True, eq=False)
class LatticeTables:
    """Constant tables of one (world, capacity): numpy arrays baked into the compiled program."""

    height: int
    width: int
    n_slots: int  # robot slots + object points
    n_robot_edges: int
    edge_v: np.ndarray  # (E, 2) each end's vertex (or only) slot
    edge_x: np.ndarray  # (E, 2) each end's extra slot (== edge_v where there is none)
    term_edge: np.ndarray  # (S, 8) edge of each slot's candidate terms (-1 for none)
    term_end: np.ndarray  # (S, 8) which end of it (0 or 1)
    cell_v: np.ndarray  # (H*W, 4) each lattice cell's corner vertex slots TL, TR, BR, BL
    cell_x: np.ndarray  # (H*W, 4) ... and extra-slot candidates
    items: np.ndarray  # (I,) rigid-clamp items as edge ids, in EvoGym's order
    wave_edge: np.ndarray  # (Wn, S) the item edge each candidate slot belongs to in a wave (-1 none)
    wave_end: np.ndarray  # (Wn, S) which end of it
    wave_mate_v: np.ndarray  # (Wn, S) the other end's candidate slots (the slot itself where none)
    wave_mate_x: np.ndarray  # (Wn, S)
    wave_item: np.ndarray  # (Wn, S) the item's index in `items` (-1 none)
    contact_v: np.ndarray  # (Cd, 4) moving cells' corner slots: the lattice's H*W cells, then the objects'
    contact_x: np.ndarray  # (Cd, 4) ... extra-slot candidates (== contact_v for the objects)
    cell_object: np.ndarray  # (Cd,) object of each moving cell (the robot is 0)
    pair_i: np.ndarray  # (P,) the unordered moving-cell pairs i < j: the robot's own pairs first,
    pair_j: np.ndarray  # (P,) then robot-object pairs, then the objects' pairs
    n_robot_pairs: int

    @property
    def n_edges(self) -> int:
        return self.edge_v.shape[0]

    @property
    def n_waves(self) -> int:
        return self.wave_edge.shape[0]

    @functools.cached_property
    def wave_pad(self) -> tuple:
        """(wave, slot, padding) tables (Wn, M): each wave's touched slots, padded to the widest wave."""
        lists = [np.nonzero(self.wave_edge[k] >= 0)[0] for k in range(self.n_waves)]
        m = max([len(x) for x in lists] + [1])
        sl = np.zeros((self.n_waves, m), np.int32)
        pad = np.ones((self.n_waves, m), bool)
        for k, x in enumerate(lists):
            sl[k, : len(x)], pad[k, : len(x)] = x, False
        w = np.repeat(np.arange(self.n_waves, dtype=np.int32)[:, None], m, axis=1)
        return w, sl, pad


def vertex_slot(r: int, c: int, w: int) -> int:
    return r * (w + 1) + c


def extra_slot(r: int, c: int, h: int, w: int) -> int:
    """The extra slot at vertex (r, c), or its vertex slot on the boundary (no extra slot there)."""
    if 0 < r < h and 0 < c < w:
        return (h + 1) * (w + 1) + (r - 1) * (w - 1) + (c - 1)
    return vertex_slot(r, c, w)


def robot_edges(h: int, w: int) -> tuple[dict, list]:
    """The robot lattice's edges as vertex pairs, and the lattice edge of each (cell, side/diagonal)."""
    ends, of = [], {}
    for r in range(h + 1):
        for c in range(w):
            of[("h", r, c)] = len(ends)
            ends.append(((r, c), (r, c + 1)))
    for r in range(h):
        for c in range(w + 1):
            of[("v", r, c)] = len(ends)
            ends.append(((r, c), (r + 1, c)))
    for r in range(h):
        for c in range(w):
            of[("dA", r, c)] = len(ends)  # TR - BL, EvoGym's first diagonal
            ends.append(((r, c + 1), (r + 1, c)))
            of[("dB", r, c)] = len(ends)  # TL - BR
            ends.append(((r, c), (r + 1, c + 1)))
    return of, ends


def cell_edges(of: dict, r: int, c: int) -> dict:
    """Lattice edge of each side and diagonal of cell (r, c): keys TOP, RIGHT, BOTTOM, LEFT, 'dA', 'dB'."""
    return {
        TOP: of[("h", r, c)],
        BOTTOM: of[("h", r + 1, c)],
        LEFT: of[("v", r, c)],
        RIGHT: of[("v", r, c + 1)],
        "dA": of[("dA", r, c)],
        "dB": of[("dB", r, c)],
    }


def lattice_tables(spec: WorldSpec, capacity: Capacity) -> LatticeTables:
    """The constant tables of a world at a capacity (`Env.lattice` keeps one set per env)."""
    h, w = capacity.height, capacity.width
    of, ends = robot_edges(h, w)
    ev = [[vertex_slot(*a, w), vertex_slot(*b, w)] for a, b in ends]
    ex = [[extra_slot(*a, h, w), extra_slot(*b, h, w)] for a, b in ends]
    items = []
    for r in range(h):
        for c in range(w):
            e = cell_edges(of, r, c)
            items += [e[TOP], e[RIGHT], e[BOTTOM], e[LEFT]]
    n_robot_edges = len(ev)
    n_slots = capacity.points
    for m in moving_objects(spec, capacity):
        base = len(ev)
        for a, b in m.topo.edge_points:
            ev.append([a + m.start, b + m.start])
            ex.append([a + m.start, b + m.start])
        index = {tuple(sorted(p)): base + k for k, p in enumerate(m.topo.edge_points.tolist())}
        items += [index[tuple(sorted(p))] for p in m.topo.rigid_items.tolist()]
        n_slots = m.start + m.topo.n_points
    ev, ex = np.array(ev, np.int32).reshape(-1, 2), np.array(ex, np.int32).reshape(-1, 2)

    terms = [[] for _ in range(n_slots)]
    for e in range(len(ev)):
        for j in (0, 1):
            for s in {int(ev[e, j]), int(ex[e, j])}:
                terms[s].append((e, j))
    if max(len(t) for t in terms) > POINT_DEGREE:  # a guard: a lattice vertex has 4 sides and 4 diagonals
        raise ValueError("lattice slot with more than 8 incident edge ends")
    term_edge = np.full((n_slots, POINT_DEGREE), -1, np.int32)  # -1: no term
    term_end = np.zeros((n_slots, POINT_DEGREE), np.int32)
    for s, t in enumerate(terms):
        for k, (e, j) in enumerate(t):
            term_edge[s, k], term_end[s, k] = e, j

    # waves over the constant item sequence, each item touching both candidate slots of both ends
    touched = [{int(ev[e, 0]), int(ex[e, 0]), int(ev[e, 1]), int(ex[e, 1])} for e in items]
    last: dict[int, int] = {}
    waves = np.zeros(len(items), np.int64)
    for i, slots in enumerate(touched):
        waves[i] = max(last.get(s, -1) for s in slots) + 1
        for s in slots:
            last[s] = int(waves[i])
    n_waves = int(waves.max()) + 1 if len(items) else 0
    wave_edge = np.full((n_waves, n_slots), -1, np.int32)
    wave_end = np.zeros((n_waves, n_slots), np.int32)
    wave_item = np.full((n_waves, n_slots), -1, np.int32)
    wave_mate_v = np.tile(np.arange(n_slots, dtype=np.int32), (n_waves, 1))
    wave_mate_x = wave_mate_v.copy()
    for i, (e, wv) in enumerate(zip(items, waves)):
        for j in (0, 1):
            for s in {int(ev[e, j]), int(ex[e, j])}:
                wave_edge[wv, s], wave_end[wv, s], wave_item[wv, s] = e, j, i
                wave_mate_v[wv, s], wave_mate_x[wv, s] = ev[e, 1 - j], ex[e, 1 - j]
    cell_v = np.zeros((h * w, 4), np.int32)
    cell_x = np.zeros((h * w, 4), np.int32)
    for r in range(h):
        for c in range(w):
            for k, (dr, dc) in _CORNER_DV.items():
                cell_v[r * w + c, k] = vertex_slot(r + dr, c + dc, w)
                cell_x[r * w + c, k] = extra_slot(r + dr, c + dc, h, w)
    # contact cells: the lattice's, then the objects' moving cells (scene.compile_body_arrays' order)
    obj_cells = [m.topo.cell_points[moving_cells(m.topo)] + m.start for m in moving_objects(spec, capacity)]
    obj_ids = [np.full(len(c), m.index) for c, m in zip(obj_cells, moving_objects(spec, capacity))]
    obj_cells = np.concatenate([np.zeros((0, 4), np.int64)] + obj_cells).astype(np.int32)
    contact_v = np.concatenate([cell_v, obj_cells])
    contact_x = np.concatenate([cell_x, obj_cells])
    cell_object = np.concatenate([np.zeros(h * w, np.int64)] + obj_ids).astype(np.int32)
    cr, cd = h * w, len(contact_v)
    iu, ju = np.triu_indices(cd, k=1)
    robot_pair, obj_pair = (ju < cr), (iu >= cr)
    order = np.concatenate([np.nonzero(robot_pair)[0], np.nonzero(~robot_pair & ~obj_pair)[0], np.nonzero(obj_pair)[0]])
    iu, ju = iu[order].astype(np.int32), ju[order].astype(np.int32)
    n_robot_pairs = int(robot_pair.sum())
    return LatticeTables(
        h,
        w,
        n_slots,
        n_robot_edges,
        ev,
        ex,
        term_edge,
        term_end,
        cell_v,
        cell_x,
        np.array(items, np.int32),
        wave_edge,
        wave_end,
        wave_mate_v,
        wave_mate_x,
        wave_item,
        contact_v,
        contact_x,
        cell_object,
        iu,
        ju,
        n_robot_pairs,
    )


def corner_extra(grid: np.ndarray) -> np.ndarray:
    """(H*W, 4) bool over the capacity box: corner k of cell (r, c) sits on its vertex's extra slot,
    which is when the cell is the lower one of a diagonal-only pair there."""
    h, w = grid.shape
    full = lambda r, c: 0 <= r < h and 0 <= c < w and grid[r, c] != 0  # noqa: E731
    out = np.zeros((h * w, 4), bool)
    for r in range(h):
        for c in range(w):
            if not full(r, c):
                continue
            # TL: vertex (r, c); the cell is SE there: extra iff NW present and NE, SW empty
            out[r * w + c, TL] = full(r - 1, c - 1) and not full(r - 1, c) and not full(r, c - 1)
            # TR: vertex (r, c + 1); the cell is SW there: extra iff NE present and NW, SE empty
            out[r * w + c, TR] = full(r - 1, c + 1) and not full(r - 1, c) and not full(r, c + 1)
    return out


def fast_body_arrays(grid: np.ndarray, robot: ObjectTopology, arrays: dict, tables: LatticeTables) -> dict:
    """A body's data on the lattice (numpy), from its padded grid, its topology and the exact layout's
    arrays (`scene.compile_body_arrays`, which also hold the objects' edges and cells)."""
    h, w = tables.height, tables.width
    pm, n_slots, E = arrays["point_mask"].shape[0], tables.n_slots, tables.n_edges
    extra = corner_extra(grid)
    # robot cells of the body at their lattice cells
    rc = robot.cell_rc
    lat_cell = rc[:, 0] * w + rc[:, 1]
    corner_slot = np.where(extra, tables.cell_x, tables.cell_v)  # (H*W, 4)
    point_of_slot = np.zeros(n_slots, np.int32)
    slot_of_point = np.zeros(pm, np.int32)
    slot_live = np.zeros(n_slots, bool)
    for i, lc in enumerate(lat_cell):
        for k in range(4):
            s, p = corner_slot[lc, k], robot.cell_points[i, k]
            point_of_slot[s], slot_of_point[p] = p, s
            slot_live[s] = True
    pr = arrays["robot_init"].shape[0]
    obj = np.arange(pr, pm)
    point_of_slot[obj], slot_of_point[obj], slot_live[obj] = obj, obj, arrays["point_mask"][pr:]
    slot_mobile = slot_live & arrays["point_mobile"][point_of_slot]

    # edges: the body's robot edges at their lattice edges, then the objects' (same order as exact's)
    of, _ = robot_edges(h, w)
    live = np.zeros(E, bool)
    rest = np.full(E, 0.1)
    stiff = np.zeros(E)
    act = np.full((E, 2), -1, np.int32)
    end_slot = tables.edge_v.copy()
    diag0 = int(robot.cell_sides.max()) + 1 if robot.n_cells else 0  # first diagonal's edge id
    for i, (r, c) in enumerate(rc):
        lat = cell_edges(of, int(r), int(c))
        pairs = [(lat[s], robot.cell_sides[i, s]) for s in (TOP, RIGHT, BOTTOM, LEFT)]
        pairs += [(lat["dA"], diag0 + 2 * i), (lat["dB"], diag0 + 2 * i + 1)]
        for le, te in pairs:
            live[le], rest[le], stiff[le] = True, robot.edge_rest[te], robot.edge_stiffness[te]
            act[le] = robot.edge_actuators[te]
            for j in (0, 1):
                # the end's slot: whichever candidate holds one of the EvoGym edge's points
                cands = {int(tables.edge_v[le, j]), int(tables.edge_x[le, j])}
                hit = [slot_of_point[p] for p in robot.edge_points[te] if slot_of_point[p] in cands]
                end_slot[le, j] = hit[0]
    er = arrays["edge_rest"].shape[0] - (E - tables.n_robot_edges)  # the exact layout's robot edge slots
    objs = slice(tables.n_robot_edges, E)
    live[objs] = arrays["edge_mask"][er:]
    rest[objs], stiff[objs] = arrays["edge_rest"][er:], arrays["edge_stiffness"][er:]
    end_extra = end_slot != tables.edge_v

    term_w = np.zeros((n_slots, POINT_DEGREE))
    for s in range(n_slots):
        for k in range(POINT_DEGREE):
            e, j = tables.term_edge[s, k], tables.term_end[s, k]
            if e >= 0 and live[e] and end_slot[e, j] == s:  # F[end 0] -= s d, F[end 1] += s d
                term_w[s, k] = 1.0 if j == 1 else -1.0

    # rigid items: a robot item lives where its cell is rigid; the objects' always
    item_live = np.zeros(len(tables.items), bool)
    n_robot_items = 4 * h * w
    for r in range(h):
        for c in range(w):
            if grid[r, c] == RIGID:
                item_live[4 * (r * w + c) : 4 * (r * w + c) + 4] = True
    item_live[n_robot_items:] = True
    we = tables.wave_edge
    wj = np.where(we >= 0, tables.wave_end, 0)
    wec = np.maximum(we, 0)
    slots = np.arange(n_slots)[None, :]
    wave_active = (we >= 0) & item_live[np.maximum(tables.wave_item, 0)] & (end_slot[wec, wj] == slots)
    wave_mate_extra = end_extra[wec, 1 - wj] & (we >= 0)

    # contact cells: the lattice's robot cells (then the objects' moving cells, as in exact)
    cr = h * w
    ccells = arrays["cell_points"].shape[0]
    cell_points = np.zeros((ccells, 4), np.int32)
    cell_points[:cr] = corner_slot
    cell_points[cr:] = arrays["cell_points"][cr:]
    cell_surface = np.zeros(ccells, bool)
    cell_side = np.zeros((ccells, 4), bool)
    cell_object = np.full(ccells, -1, np.int32)
    cell_surface[lat_cell] = robot.cell_surface
    cell_side[lat_cell] = robot.cell_side_surface
    cell_object[lat_cell] = 0
    cell_surface[cr:], cell_side[cr:] = arrays["cell_surface"][cr:], arrays["cell_side_surface"][cr:]
    cell_object[cr:] = arrays["cell_object"][cr:]
    shared = np.any(cell_points[:, :, None, None] == cell_points[None, None, :, :], axis=-1)
    shared &= cell_surface[:, None, None] & cell_surface[None, None, :]
    unstable = np.zeros((cr, cr), bool)
    n = robot.n_cells
    unstable[np.ix_(lat_cell, lat_cell)] = arrays["unstable_pairs"][:n, :n]
    pr_ = tables.n_robot_pairs
    ri, rj = tables.pair_i[:pr_], tables.pair_j[:pr_]
    c_extra = np.zeros((ccells, 4), bool)
    c_extra[:cr] = extra
    return dict(
        point_of_slot=point_of_slot,
        slot_of_point=slot_of_point,
        slot_live=slot_live,
        slot_mobile=slot_mobile,
        edge_live=live,
        edge_rest=rest,
        edge_stiffness=stiff,
        edge_actuators=act,
        end_extra=end_extra,
        term_w=term_w,
        wave_active=wave_active,
        wave_mate_extra=wave_mate_extra,
        cell_points=cell_points,
        cell_surface=cell_surface,
        cell_side_surface=cell_side,
        cell_object=cell_object,
        cell_shared=shared,
        corner_extra=c_extra,
        pair_unstable=unstable[ri, rj],
    )


def lattice_body(body, tables: LatticeTables, arrays: dict) -> FastBody:
    """`FastBody` (numpy leaves) of a body, from the exact layout's `arrays` of it."""
    grid = as_body_grid(body, (tables.height, tables.width))
    padded = np.zeros((tables.height, tables.width), np.int64)
    padded[: grid.shape[0], : grid.shape[1]] = grid
    return FastBody(**fast_body_arrays(padded, compile_object(grid), arrays, tables))
