"""Padded, fixed-capacity device arrays for one robot body plus its world (host-built, then pure data)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.bodies import FIXED
from misco_jax.sim.body import ObjectTopology, as_body_grid, compile_object, max_edges, max_points, rigid_waves
from misco_jax.sim.bvh import BoxTree, build_tree
from misco_jax.sim.world import PlacedObject

POINT_DEGREE = 8  # a point is shared by at most 4 cells: 4 sides + 4 diagonals


@dataclasses.dataclass(frozen=True)
class Capacity:
    """Static sizes of one compiled program: the largest body box, the contact chunks and window.

    Contact keeps the cell pairs in which a corner of one cell lies in the other's box
    (`physics.reach`), then resolves them in EvoGym's tree-walk order, in chunks of `pairs / 2`
    leaf visits (each in both directions) and `contacts` corner hits, until every visit and hit is
    done (a batch runs as many chunks as its busiest env needs); each selection pass sorts the next
    `visits` of them (None: `sorted_visits` picks one or eight chunks from the scene's size). No
    buffer can overflow; the sizes set only the speed, never the results (the same bits whatever the
    sizes). `window` is the side, in voxels, of the terrain lookup window around each moving cell:
    it holds any cell box spanning up to `window - 2` voxel boundaries, which every box under
    0.1 * (window - 2) wide does; the clamps hold a cell to about 0.18
    (benchmarks/contact_hunt.py records the widest span: 2 in 1.7 million substeps). Only past that
    does `info["contact_overflow"]` rise."""

    height: int = 5
    width: int = 5
    pairs: int = 32
    contacts: int = 16
    window: int = 4
    visits: int | None = None  # None: `sorted_visits` picks from the scene

    def __post_init__(self):
        sizes = ("height", "width", "pairs", "contacts", "window") + (("visits",) if self.visits is not None else ())
        for f in sizes:
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"Capacity.{f} must be a positive integer, got {v!r}")
        if self.pairs % 2:
            raise ValueError(f"Capacity.pairs must be even (each leaf visit runs in both directions), got {self.pairs}")
        if self.visits is not None and self.visits % (self.pairs // 2):
            raise ValueError(
                f"Capacity.visits must be a multiple of pairs / 2 = {self.pairs // 2} (the "
                f"sorted buffer is resolved pairs / 2 visits at a time), got {self.visits}"
            )
        if self.window < 4:
            raise ValueError("Capacity.window must be at least 4 voxels (a clamped cell spans up to 0.18)")

    def sorted_visits(self, moving_cells: int) -> int:
        """The contact's sorted buffer, in leaf visits (`physics._ordered_contact`): `visits` where set,
        else one chunk (`pairs / 2`) for scenes of up to 64 moving cells and 8 chunks above. Every
        selection pass streams over all candidates and a pass fills the buffer, so the large scenes
        (Traverser-v0, BridgeWalker-v0, CaveCrawler-v0, Climber-v1: 150-196 moving object cells,
        about 100 visits a substep) need fewer passes with a large one, while the sort of a large
        buffer slows the small scenes, whose few visits fit one chunk (DEVELOPERS.md, "Parity")."""
        if self.visits is not None:
            return self.visits
        return (self.pairs // 2) * (8 if moving_cells > 64 else 1)

    @property
    def cells(self) -> int:
        return self.height * self.width

    @property
    def points(self) -> int:
        return max_points(self.height, self.width)

    @property
    def edges(self) -> int:
        return max_edges(self.height, self.width)

    @property
    def waves(self) -> int:
        """Bound on rigid-clamp items (at most 4 per cell), hence on their waves."""
        return 4 * self.cells


@struct.dataclass
class Terrain:
    """The immobile world (surface cells, points, occupancy grid) and the start of its movable objects.

    Leading axis L of the layout-dependent fields: Catcher-v0 has 66 layouts, other tasks one."""

    points: jnp.ndarray  # (L, Pt, 2) terrain point positions (static objects, then the mixed objects' start)
    static_points: jnp.ndarray  # (Pt,) bool points of all-fixed objects (the mixed objects' move with the state)
    cell_points: jnp.ndarray  # (Ct, 4) terrain point ids TL, TR, BR, BL of each surface cell
    cell_ids: jnp.ndarray  # (Ct, 4) the same corners in the contact's id space: a mixed object's points by
    # their mobile index (< Pm), so corners it shares with its moving cells are recognised as shared;
    # static objects' points as Pm + their terrain index
    cell_object: jnp.ndarray  # (Ct,) int32 object of each cell (same-object contacts count twice)
    cell_side_surface: jnp.ndarray  # (Ct, 4) bool
    cell_lo: jnp.ndarray  # (L, Ct, 2) box of each terrain cell
    cell_hi: jnp.ndarray  # (L, Ct, 2)
    occupancy: jnp.ndarray  # (L, GH, GW) int32 terrain cell id or -1, world voxel (x, y) at [y, x]
    dynamic_init: jnp.ndarray  # (L, Pd, 2) start positions of the movable non-robot objects
    layout_offsets: jnp.ndarray  # (L, 2) int32 (dx, dy) that produced each layout
    # EvoGym's box trees of the non-robot objects (bvh.py; physics.walk_keys): per cell its object's
    # rank in EvoGym's object order, its leaf's depth, the internal nodes above it from the root down
    # (ids into the substep's node areas: the robot's, then the movable objects', then the static ones')
    # and the child bit below each. A tree depends on the exact start positions, hence on the layout.
    cell_rank: jnp.ndarray  # (Ct,) int32
    cell_depth: jnp.ndarray  # (L, Ct) int32
    cell_anc: jnp.ndarray  # (L, Ct, Dt) int32
    cell_bits: jnp.ndarray  # (L, Ct, Dt) int32
    dyn_cell_depth: jnp.ndarray  # (L, Cdo) int32 the movable objects' moving cells (after the robot's)
    dyn_cell_anc: jnp.ndarray  # (L, Cdo, Dt) int32
    dyn_cell_bits: jnp.ndarray  # (L, Cdo, Dt) int32
    dyn_children: jnp.ndarray  # (L, Nd, 2) int32 children of the movable objects' internal nodes, as
    # ids into [moving cells | internal nodes (robot's, movable objects') | terrain cells]
    dyn_levels: jnp.ndarray  # (L,) int32 height of the tallest movable-object tree
    static_area: jnp.ndarray  # (L, Ns) area of each static object's internal node (they never move)


@struct.dataclass
class FastBody:
    """A body on the fast physics' shared lattice (lattice.py): masks and per-slot constants."""

    point_of_slot: jnp.ndarray  # (S,) int32 the state's point at each slot (0 where none)
    slot_of_point: jnp.ndarray  # (Pm,) int32 the slot of each state point
    slot_live: jnp.ndarray  # (S,) bool
    slot_mobile: jnp.ndarray  # (S,) bool
    edge_live: jnp.ndarray  # (E,) bool
    edge_rest: jnp.ndarray  # (E,)
    edge_stiffness: jnp.ndarray  # (E,)
    edge_actuators: jnp.ndarray  # (E, 2) int32 action ids, -1 for none
    end_extra: jnp.ndarray  # (E, 2) bool the end sits on its extra slot
    term_w: jnp.ndarray  # (S, 8) sign of each candidate term, 0 where it is not this body's
    wave_active: jnp.ndarray  # (Wn, S) bool the slot is moved by its item in the wave
    wave_mate_extra: jnp.ndarray  # (Wn, S) bool the item's other end sits on its extra slot
    cell_points: jnp.ndarray  # (Cd, 4) int32 corner slots of the lattice cells, then the objects' cells
    cell_surface: jnp.ndarray  # (Cd,) bool
    cell_side_surface: jnp.ndarray  # (Cd, 4) bool
    cell_object: jnp.ndarray  # (Cd,) int32
    cell_shared: jnp.ndarray  # (Cd, 4, Cd) bool
    corner_extra: jnp.ndarray  # (Cd, 4) bool the cell's corner sits on its vertex's extra slot
    pair_unstable: jnp.ndarray  # (Pr,) bool the robot's own pairs (lattice.py) that count for the
    # self-collision detector


@struct.dataclass
class SimBody:
    """One robot (padded) together with the task's movable objects, in one mobile index space."""

    robot_init: jnp.ndarray  # (Pr, 2) robot start positions
    point_mask: jnp.ndarray  # (Pm,) bool real points (robot then dynamic objects)
    n_robot_points: jnp.ndarray  # () int32
    edge_points: jnp.ndarray  # (Em, 2) int32
    edge_rest: jnp.ndarray  # (Em,)
    edge_stiffness: jnp.ndarray  # (Em,)
    edge_mask: jnp.ndarray  # (Em,) bool
    edge_actuators: jnp.ndarray  # (Em, 2) int32 action ids, -1 for none
    point_edges: jnp.ndarray  # (Pm, 8) int32 incident edges
    point_edge_sign: jnp.ndarray  # (Pm, 8) -1 where the point is the edge's a, +1 for b, 0 padding
    point_mobile: jnp.ndarray  # (Pm,) bool real points that move (docs/evogym.md#fixed-points)
    cell_points: jnp.ndarray  # (Cd, 4) int32 mobile point ids TL, TR, BR, BL
    cell_object: jnp.ndarray  # (Cd,) int32 object of each cell: 0 the robot, then 1, 2, ... (padding -1)
    cell_side_surface: jnp.ndarray  # (Cd, 4) bool
    cell_surface: jnp.ndarray  # (Cd,) bool surface cells of real cells
    cell_shared: jnp.ndarray  # (Cd, 4, Cd) bool corner k of cell i is a point of cell j (host-built:
    # comparing point ids every substep cost 3-5 us per env substep more)
    wave_partner: jnp.ndarray  # (Wn, Pm) int32 each point's partner in the wave's item (itself if none)
    wave_has: jnp.ndarray  # (Wn, Pm) bool point belongs to an item of the wave
    n_waves: jnp.ndarray  # () int32
    unstable_pairs: jnp.ndarray  # (Cr, Cr) bool surface pairs at grid Chebyshev distance >= 2
    n_surface: jnp.ndarray  # () int32 robot surface cells
    actuator_mask: jnp.ndarray  # (Cr,) bool real action slots
    n_actuators: jnp.ndarray  # () int32
    grid: jnp.ndarray  # (H, W) int32 body, padded with 0 (for rendering and logging)
    # the robot's box tree (bvh.py; the objects' are in Terrain): ranks in EvoGym's object order for
    # every moving cell (the robot is 0), and for the robot's cells their leaf depth, the internal
    # nodes above (ids 0 .. Nr - 1 of the node areas, Nr = max(Cr - 1, 1)) and the child bits;
    # children of the robot's internal nodes as ids into [moving cells | internal nodes | terrain cells]
    cell_rank: jnp.ndarray  # (Cd,) int32
    cell_depth: jnp.ndarray  # (Cr,) int32
    cell_anc: jnp.ndarray  # (Cr, Nr) int32
    cell_bits: jnp.ndarray  # (Cr, Nr) int32
    node_children: jnp.ndarray  # (Nr, 2) int32
    tree_levels: jnp.ndarray  # () int32 height of the robot's tree
    lattice: FastBody | None = None  # the same body on the fast physics' lattice (lattice.py)


@dataclasses.dataclass(frozen=True)
class WorldSpec:
    """Host description of a task world: static and movable objects per layout, and the robot start."""

    robot_start: tuple[int, int]
    layouts: tuple[tuple[PlacedObject, ...], ...]
    layout_offsets: tuple[tuple[int, int], ...] = ((0, 0),)

    @property
    def dynamic_objects(self) -> tuple[PlacedObject, ...]:
        """Every object with a point that can move: soft or rigid ones, and those mixing fixed cells with
        soft ones (BridgeWalker's bridge): all their points are state, the fixed corners frozen."""
        return tuple(o for o in self.layouts[0] if not o.is_static)

    @property
    def static_objects(self) -> tuple[PlacedObject, ...]:
        return tuple(o for o in self.layouts[0] if o.is_static)


def _terrain_surface_tables(objs: Sequence[PlacedObject], topos: Sequence[ObjectTopology]):
    cell_points, side_surface, cell_xy = [np.zeros((0, 4), np.int64)], [np.zeros((0, 4), bool)], [np.zeros((0, 2))]
    base = 0
    for obj, topo in zip(objs, topos):
        h = obj.grid.shape[0]
        surf = topo.cell_surface
        cell_points.append(topo.cell_points[surf] + base)
        side_surface.append(topo.cell_side_surface[surf])
        rc = topo.cell_rc[surf]
        cell_xy.append(np.stack([obj.x + rc[:, 1], obj.y + (h - 1 - rc[:, 0])], axis=1))
        base += topo.n_points
    return (
        np.concatenate(cell_points).astype(np.int32),
        np.concatenate(side_surface),
        np.concatenate(cell_xy).astype(np.int64),
    )


def immobile_points(topo: ObjectTopology) -> np.ndarray:
    """(n,) bool: corners of the object's fixed cells (docs/evogym.md#fixed-points)."""
    out = np.zeros(topo.n_points, dtype=bool)
    out[topo.cell_points[topo.cell_material == FIXED].reshape(-1)] = True
    return out


def moving_cells(topo: ObjectTopology) -> np.ndarray:
    """(C,) bool cells with a corner that moves: the moving objects' cells for contact. A mixed object's
    all-fixed cells take part as terrain (the window lookup), exactly as EvoGym's pairs of two
    all-immobile cells are skipped and forces on immobile points only feed their RK4 stages."""
    return ~immobile_points(topo)[topo.cell_points].all(axis=1)


@dataclasses.dataclass(frozen=True)
class MovingObject:
    """A movable object of a world, its topology and the index of its first point in the state (after
    the robot's capacity of points), the one place that lays the movable objects out."""

    obj: PlacedObject
    topo: ObjectTopology
    start: int
    index: int  # its object number in contact (the robot is 0)


def moving_objects(spec: WorldSpec, capacity: Capacity) -> list[MovingObject]:
    """The world's movable objects in EvoGym's global order, laid out after the robot's points."""
    out, start = [], capacity.points
    for i, o in enumerate(spec.dynamic_objects):
        topo = compile_object(o.grid, o.connections)
        out.append(MovingObject(o, topo, start, i + 1))
        start += topo.n_points
    return out


def robot_nodes(capacity: Capacity) -> int:
    """Internal-node slots of the robot's tree (a tree of n leaves has n - 1), at least one."""
    return max(capacity.cells - 1, 1)


def object_rank(spec: WorldSpec, obj: PlacedObject) -> int:
    """An object's place in EvoGym's object order: the robot is 0, then the layout's sorted objects."""
    return 1 + [o.name for o in spec.layouts[0]].index(obj.name)


def _cell_boxes(cell_points: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) of each cell from its corners' point ids and the point positions."""
    corners = pos[cell_points]
    return corners.min(axis=1), corners.max(axis=1)


def _tree_paths(tree: BoxTree, n_cells: int, area_base: int, depth_slots: int):
    """Each object cell's leaf depth, the ids of the node areas above it and its child bits, padded."""
    depth, anc, bits = tree.paths(n_cells)
    out_anc = np.zeros((n_cells, depth_slots), np.int64)
    out_bits = np.zeros((n_cells, depth_slots), np.int64)
    d = anc.shape[1]
    if d > depth_slots:  # a guard: the slots are sized from the trees
        raise ValueError(f"box tree of depth {d} over {depth_slots} slots")
    out_anc[:, :d] = anc + area_base
    out_bits[:, :d] = bits
    return depth, out_anc, out_bits


def _tree_children(tree: BoxTree, cell_box: np.ndarray, node_box_base: int) -> np.ndarray:
    """Children of the internal nodes as box ids: a leaf's cell via cell_box, an internal node k as
    node_box_base + k."""
    nl = tree.n_leaves
    ids = np.where(
        tree.children < nl,
        cell_box[tree.leaf_cell[np.minimum(tree.children, nl - 1)]],
        node_box_base + tree.children - nl,
    )
    return ids.reshape(-1, 2)


def build_terrain(spec: WorldSpec, capacity: Capacity = Capacity()) -> Terrain:
    """The terrain tables of a world: its all-fixed objects, then the all-fixed surface cells of the objects
    that mix fixed and moving cells (whose points are part of the state, after the robot's)."""
    statics0 = spec.static_objects
    moving = moving_objects(spec, capacity)
    topos = [compile_object(o.grid, o.connections) for o in statics0]
    cell_points, side_surface, _ = _terrain_surface_tables(statics0, topos)
    n_static = sum(t.n_points for t in topos)
    pm = capacity.points + sum(m.topo.n_points for m in moving)
    cell_ids = cell_points.astype(np.int64) + pm
    cell_object = np.concatenate(
        [np.full(int(t.cell_surface.sum()), 1000 + i) for i, t in enumerate(topos)] + [np.zeros(0, np.int64)]
    )
    # the mixed objects' fixed surface cells: positions from their start (frozen), ids their mobile ones;
    # their points follow the static objects' in the terrain's point table
    mixed, base = [], n_static
    for m in moving:
        if not immobile_points(m.topo).any():
            continue
        t = m.topo
        keep = t.cell_surface & ~moving_cells(t)
        cell_points = np.concatenate([cell_points, (t.cell_points[keep] + base).astype(np.int32)])
        side_surface = np.concatenate([side_surface, t.cell_side_surface[keep]])
        cell_ids = np.concatenate([cell_ids, t.cell_points[keep] + m.start])
        cell_object = np.concatenate([cell_object, np.full(int(keep.sum()), m.index)])
        mixed.append((m.obj, t, keep))
        base += t.n_points
    static_points = np.concatenate([np.ones(n_static, bool)] + [np.zeros(t.n_points, bool) for _, t, _ in mixed])
    points, lo, hi, occ, dyn = [], [], [], [], []
    for layout in spec.layouts:
        statics = [o for o in layout if o.is_static]
        pos = np.concatenate(
            [np.zeros((0, 2))]
            + [t.positions(o.x, o.y) for o, t in zip(statics, topos)]
            + [t.positions(o.x, o.y) for o, t, _ in mixed]
        )
        _, _, xy = _terrain_surface_tables(statics, topos)
        for o, t, keep in mixed:
            rc = t.cell_rc[keep]
            xy = np.concatenate([xy, np.stack([o.x + rc[:, 1], o.y + (o.grid.shape[0] - 1 - rc[:, 0])], axis=1)])
        points.append(pos)
        box_lo, box_hi = _cell_boxes(cell_points, pos)
        lo.append(box_lo)
        hi.append(box_hi)
        occ.append(xy)
        dynamics = [o for o in layout if not o.is_static]
        dyn.append(
            np.concatenate([compile_object(o.grid, o.connections).positions(o.x, o.y) for o in dynamics])
            if dynamics
            else np.zeros((0, 2))
        )
    trees = _object_trees(spec, capacity, moving, topos, mixed, n_terrain=len(cell_points))
    gw = max(int(xy[:, 0].max()) for xy in occ) + 1
    gh = max(int(xy[:, 1].max()) for xy in occ) + 1
    grids = np.full((len(occ), gh, gw), -1, dtype=np.int32)
    for li, xy in enumerate(occ):
        if (xy < 0).any():
            raise ValueError("terrain cells at negative voxel coordinates are not supported")
        grids[li, xy[:, 1], xy[:, 0]] = np.arange(len(xy), dtype=np.int32)
    return Terrain(
        points=jnp.asarray(np.stack(points)),
        static_points=jnp.asarray(static_points),
        cell_points=jnp.asarray(cell_points),
        cell_ids=jnp.asarray(cell_ids.astype(np.int32)),
        cell_object=jnp.asarray(cell_object.astype(np.int32)),
        cell_side_surface=jnp.asarray(side_surface),
        cell_lo=jnp.asarray(np.stack(lo)),
        cell_hi=jnp.asarray(np.stack(hi)),
        occupancy=jnp.asarray(grids),
        dynamic_init=jnp.asarray(np.stack(dyn)),
        layout_offsets=jnp.asarray(np.array(spec.layout_offsets, dtype=np.int32)),
        **{k: jnp.asarray(v) for k, v in trees.items()},
    )


def _object_trees(
    spec: WorldSpec, capacity: Capacity, moving: list[MovingObject], static_topos, mixed, n_terrain: int
) -> dict:
    """The Terrain's tree tables (see its fields): every non-robot object's tree, per layout."""
    statics0 = spec.static_objects
    cr, nr = capacity.cells, robot_nodes(capacity)
    dyn_cells = [moving_cells(m.topo) for m in moving]
    cd = cr + sum(int(c.sum()) for c in dyn_cells)
    nd = sum(max(int(m.topo.cell_surface.sum()) - 1, 0) for m in moving)
    terrain_box = cd + nr + nd  # box id of terrain cell 0
    # terrain cell index of each static object's surface cells, then of the mixed objects' fixed ones
    t_index, base = [], 0
    for t in static_topos:
        idx = np.full(t.n_cells, -1, np.int64)
        idx[t.cell_surface] = base + np.arange(int(t.cell_surface.sum()))
        t_index.append(idx)
        base += int(t.cell_surface.sum())
    mixed_index = {}
    for o, t, keep in mixed:
        idx = np.full(t.n_cells, -1, np.int64)
        idx[keep] = base + np.arange(int(keep.sum()))
        mixed_index[o.name] = idx
        base += int(keep.sum())
    cell_rank = np.zeros(n_terrain, np.int64)
    for o, idx in zip(statics0, t_index):
        cell_rank[idx[idx >= 0]] = object_rank(spec, o)
    for m in moving:
        if m.obj.name in mixed_index:
            idx = mixed_index[m.obj.name]
            cell_rank[idx[idx >= 0]] = object_rank(spec, m.obj)

    per_layout, built = [], {}  # an object at the same place in two layouts has the same tree
    for layout in spec.layouts:
        by_name = {o.name: o for o in layout}
        trees = {}
        for o in statics0 + tuple(m.obj for m in moving):
            placed_o = by_name[o.name]
            key = (o.name, placed_o.x, placed_o.y)
            if key not in built:
                topo = compile_object(placed_o.grid, placed_o.connections)
                lo, hi = _cell_boxes(topo.cell_points, topo.positions(placed_o.x, placed_o.y))
                built[key] = (topo, build_tree(topo.cell_rc, topo.cell_side_surface, lo, hi), lo, hi)
            trees[o.name] = built[key]
        per_layout.append(trees)
    depth_slots = max(
        [1] + [max(int(tr.paths(tp.n_cells)[0].max()), 1) for trees in per_layout for tp, tr, _, _ in trees.values()]
    )

    out = {
        k: []
        for k in (
            "cell_depth",
            "cell_anc",
            "cell_bits",
            "dyn_cell_depth",
            "dyn_cell_anc",
            "dyn_cell_bits",
            "dyn_children",
            "dyn_levels",
            "static_area",
        )
    }
    for trees in per_layout:
        depth = np.full(n_terrain, -1, np.int64)
        anc = np.zeros((n_terrain, depth_slots), np.int64)
        bits = np.zeros((n_terrain, depth_slots), np.int64)
        d_depth = np.full(cd - cr, -1, np.int64)
        d_anc = np.zeros((cd - cr, depth_slots), np.int64)
        d_bits = np.zeros((cd - cr, depth_slots), np.int64)
        children, areas, levels = [np.zeros((0, 2), np.int64)], [np.zeros(0)], 0
        node = nr  # area id of the next movable-object internal node
        c0 = 0
        for m, cells in zip(moving, dyn_cells):
            topo, tree, _, _ = trees[m.obj.name]
            cell_box = np.full(topo.n_cells, -1, np.int64)
            cell_box[cells] = cr + c0 + np.arange(int(cells.sum()))
            if m.obj.name in mixed_index:
                idx = mixed_index[m.obj.name]
                cell_box[idx >= 0] = terrain_box + idx[idx >= 0]
            dep, a, b = _tree_paths(tree, topo.n_cells, node, depth_slots)
            rows = c0 + np.arange(int(cells.sum()))
            d_depth[rows], d_anc[rows], d_bits[rows] = dep[cells], a[cells], b[cells]
            if m.obj.name in mixed_index:
                idx = mixed_index[m.obj.name]
                depth[idx[idx >= 0]], anc[idx[idx >= 0]], bits[idx[idx >= 0]] = dep[idx >= 0], a[idx >= 0], b[idx >= 0]
            children.append(_tree_children(tree, cell_box, cd + node))
            levels = max(levels, int(dep.max()))
            node += len(tree.children)
            c0 += int(cells.sum())
        for o, idx in zip(statics0, t_index):
            topo, tree, lo, hi = trees[o.name]
            dep, a, b = _tree_paths(tree, topo.n_cells, node + sum(len(x) for x in areas), depth_slots)
            depth[idx[idx >= 0]], anc[idx[idx >= 0]], bits[idx[idx >= 0]] = dep[idx >= 0], a[idx >= 0], b[idx >= 0]
            nlo, nhi = tree.boxes(lo[tree.leaf_cell], hi[tree.leaf_cell])
            areas.append((nhi[:, 0] - nlo[:, 0]) * (nhi[:, 1] - nlo[:, 1]))
        if node != nr + nd:  # a guard
            raise ValueError("movable-object tree sizes disagree")
        for k, v in (
            ("cell_depth", depth),
            ("cell_anc", anc),
            ("cell_bits", bits),
            ("dyn_cell_depth", d_depth),
            ("dyn_cell_anc", d_anc),
            ("dyn_cell_bits", d_bits),
            ("dyn_children", np.concatenate(children)),
            ("dyn_levels", levels),
            ("static_area", np.concatenate(areas)),
        ):
            out[k].append(v)
    res = {k: np.stack(v) for k, v in out.items()}
    for k in res:
        if k != "static_area":
            res[k] = res[k].astype(np.int32)
    res["cell_rank"] = cell_rank.astype(np.int32)
    return res


def compile_body_arrays(body, spec: WorldSpec, capacity: Capacity = Capacity(), start=None) -> dict:
    """Validate a body and lay it out, with the task's movable objects, as padded numpy arrays."""
    grid = as_body_grid(body, (capacity.height, capacity.width))
    robot = compile_object(grid)
    moving = moving_objects(spec, capacity)
    dyn_topos = [m.topo for m in moving]
    pr, er, cr = capacity.points, capacity.edges, capacity.cells
    if robot.n_points > pr or robot.n_edges > er:  # cannot happen for connected bodies; kept as a guard
        raise ValueError(f"body needs {robot.n_points} points / {robot.n_edges} edges, over the capacity")
    pd = sum(t.n_points for t in dyn_topos)
    ed = sum(t.n_edges for t in dyn_topos)
    dyn_cells = [moving_cells(t) for t in dyn_topos]  # a mixed object's all-fixed cells are terrain
    cd = sum(int(m.sum()) for m in dyn_cells)
    pm, em, cm = pr + pd, er + ed, cr + cd

    edge_points = np.zeros((em, 2), dtype=np.int32)
    edge_points[:, 1] = 1  # padded edges join two distinct real points; their stiffness is 0
    edge_rest = np.full(em, 0.1)
    edge_k = np.zeros(em)
    edge_mask = np.zeros(em, dtype=bool)
    edge_act = np.full((em, 2), -1, dtype=np.int32)
    cell_points = np.zeros((cm, 4), dtype=np.int32)
    cell_side_surface = np.zeros((cm, 4), dtype=bool)
    cell_surface = np.zeros(cm, dtype=bool)
    cell_object = np.full(cm, -1, dtype=np.int32)
    point_mask = np.zeros(pm, dtype=bool)
    point_mobile = np.zeros(pm, dtype=bool)

    def put(topo: ObjectTopology, p0: int, e0: int, c0: int, cells: np.ndarray, obj: int) -> int:
        n, e, c = topo.n_points, topo.n_edges, int(cells.sum())
        point_mask[p0 : p0 + n] = True
        point_mobile[p0 : p0 + n] = ~immobile_points(topo)
        edge_points[e0 : e0 + e] = topo.edge_points + p0
        edge_rest[e0 : e0 + e] = topo.edge_rest
        edge_k[e0 : e0 + e] = topo.edge_stiffness
        edge_mask[e0 : e0 + e] = True
        cell_points[c0 : c0 + c] = topo.cell_points[cells] + p0
        cell_side_surface[c0 : c0 + c] = topo.cell_side_surface[cells]
        cell_surface[c0 : c0 + c] = topo.cell_surface[cells]
        cell_object[c0 : c0 + c] = obj
        return c

    put(robot, 0, 0, 0, np.ones(robot.n_cells, bool), 0)
    edge_act[: robot.n_edges] = robot.edge_actuators
    e0, c0 = er, cr
    for m, cells in zip(moving, dyn_cells):
        c = put(m.topo, m.start, e0, c0, cells, m.index)
        e0, c0 = e0 + m.topo.n_edges, c0 + c

    point_edges = np.zeros((pm, POINT_DEGREE), dtype=np.int32)
    point_sign = np.zeros((pm, POINT_DEGREE))
    fill = np.zeros(pm, dtype=np.int64)
    for end, sign in ((0, -1.0), (1, 1.0)):  # all `a` ends in edge order, then all `b` ends (as Eigen)
        for e in np.nonzero(edge_mask)[0]:
            p = edge_points[e, end]
            point_edges[p, fill[p]] = e
            point_sign[p, fill[p]] = sign
            fill[p] += 1

    # the rigid clamp runs over every rigid cell of every object in global order (docs/evogym.md#length-clamps):
    # the robot's, then the movable objects' (rigid packages, beams, blocks); objects share no points, so
    # their items fill the same waves
    items = [robot.rigid_items] + [m.topo.rigid_items + m.start for m in moving]
    items = np.concatenate(items).reshape(-1, 2)
    waves = rigid_waves(items)
    n_waves = int(waves.max()) + 1 if len(waves) else 0
    # at most 4 items per cell, so an object has at most that many waves, and the objects run side by side
    slots = max([capacity.waves] + [4 * t.n_cells for t in dyn_topos])
    if n_waves > slots:  # a guard: cannot happen
        raise ValueError(f"body needs {n_waves} rigid-clamp waves, over the capacity of {slots}")
    wave_partner = np.tile(np.arange(pm, dtype=np.int32), (slots, 1))
    wave_has = np.zeros((slots, pm), dtype=bool)
    for (a, b), wv in zip(items, waves):
        wave_partner[wv, a], wave_partner[wv, b] = b, a
        wave_has[wv, a] = wave_has[wv, b] = True

    cell_shared = np.any(cell_points[:, :, None, None] == cell_points[None, None, :, :], axis=-1)
    cell_shared &= cell_surface[:, None, None] & cell_surface[None, None, :]  # padding cells share nothing

    rc = robot.cell_rc
    surf = robot.cell_surface
    unstable = np.zeros((cr, cr), dtype=bool)
    cheb = np.abs(rc[:, None, :] - rc[None, :, :]).max(axis=2)
    unstable[: robot.n_cells, : robot.n_cells] = (cheb >= 2) & surf[:, None] & surf[None, :]

    x, y = spec.robot_start if start is None else (int(start[0]), int(start[1]))
    robot_init = np.zeros((pr, 2))
    robot_init[: robot.n_points] = robot.positions(x, y)
    robot_init[robot.n_points :] = robot_init[0]  # padded points sit on a real one and never move

    # the robot's box tree, from its start positions (ties between equal areas depend on their bits)
    nr = robot_nodes(capacity)
    r_lo, r_hi = _cell_boxes(robot.cell_points, robot_init[: robot.n_points])
    r_tree = build_tree(robot.cell_rc, robot.cell_side_surface, r_lo, r_hi)
    r_depth, r_anc, r_bits = _tree_paths(r_tree, robot.n_cells, 0, nr)
    cell_depth = np.full(cr, -1, np.int32)
    cell_anc = np.zeros((cr, nr), np.int32)
    cell_bits = np.zeros((cr, nr), np.int32)
    cell_depth[: robot.n_cells], cell_anc[: robot.n_cells], cell_bits[: robot.n_cells] = r_depth, r_anc, r_bits
    node_children = np.zeros((nr, 2), np.int32)
    node_children[: len(r_tree.children)] = _tree_children(r_tree, np.arange(robot.n_cells), cm)
    cell_rank = np.zeros(cm, np.int32)
    c0 = cr
    for m, cells in zip(moving, dyn_cells):
        cell_rank[c0 : c0 + int(cells.sum())] = object_rank(spec, m.obj)
        c0 += int(cells.sum())

    act_mask = np.zeros(cr, dtype=bool)
    act_mask[: len(robot.actuator_cells)] = True
    padded_grid = np.zeros((capacity.height, capacity.width), dtype=np.int32)
    padded_grid[: grid.shape[0], : grid.shape[1]] = grid
    return dict(
        robot_init=robot_init,
        point_mask=point_mask,
        point_mobile=point_mobile,
        n_robot_points=np.int32(robot.n_points),
        cell_object=cell_object,
        edge_points=edge_points,
        edge_rest=edge_rest,
        edge_stiffness=edge_k,
        edge_mask=edge_mask,
        edge_actuators=edge_act,
        point_edges=point_edges,
        point_edge_sign=point_sign,
        cell_points=cell_points,
        cell_side_surface=cell_side_surface,
        cell_surface=cell_surface,
        cell_shared=cell_shared,
        wave_partner=wave_partner,
        wave_has=wave_has,
        n_waves=np.int32(n_waves),
        unstable_pairs=unstable,
        n_surface=np.int32(surf.sum()),
        actuator_mask=act_mask,
        n_actuators=np.int32(len(robot.actuator_cells)),
        grid=padded_grid,
        cell_rank=cell_rank,
        cell_depth=cell_depth,
        cell_anc=cell_anc,
        cell_bits=cell_bits,
        node_children=node_children,
        tree_levels=np.int32(max(int(r_depth.max()), 0)),
    )
