"""Host-side compilation of voxel grids into EvoGym's point/edge/cell topology (numpy, done once per body)."""

from __future__ import annotations

import dataclasses
from typing import Iterable, Sequence

import numpy as np

from misco_jax.bodies import EMPTY, FIXED, H_ACT, RIGID, SOFT, V_ACT, has_actuator, is_connected

VOXEL = 0.1

# spring constants of EvoGym's ObjectCreator (docs/evogym.md#stiffness)
K_RIGID = 3e8 / 3.5
K_ACT = 3e8 / 5
K_SOFT = 3e8 / 6
SIDE_LENGTH = 0.1
DIAG_LENGTH = float(np.sqrt(0.1 * 0.1 + 0.1 * 0.1))

# corner slots of a cell, in the order used by every cell table: TL, TR, BR, BL (clockwise)
TL, TR, BR, BL = 0, 1, 2, 3
# side slots: top, right, bottom, left; side j runs from corner j to corner (j + 1) % 4 (clockwise)
TOP, RIGHT, BOTTOM, LEFT = 0, 1, 2, 3
_CORNER_OFFSETS = {TL: (0, 0), TR: (1, 0), BR: (1, 1), BL: (0, 1)}  # (dc, dr)


@dataclasses.dataclass(frozen=True)
class ObjectTopology:
    """One EvoGym object (robot, box or terrain piece) as plain numpy arrays, in EvoGym's order."""

    grid: np.ndarray  # (H, W) int materials, row 0 on top
    point_offsets: np.ndarray  # (n, 2) int (c + dc, r + dr) of each point, creation order
    cell_rc: np.ndarray  # (C, 2) int (row, col) of each non-empty cell, row-major
    cell_material: np.ndarray  # (C,) int
    cell_points: np.ndarray  # (C, 4) int point ids TL, TR, BR, BL
    cell_sides: np.ndarray  # (C, 4) int edge ids top, right, bottom, left
    cell_side_surface: np.ndarray  # (C, 4) bool: side has no connected neighbour
    edge_points: np.ndarray  # (E, 2) int endpoints (a, b) as EvoGym stores them (surface sides clockwise)
    edge_rest: np.ndarray  # (E,) float L0
    edge_stiffness: np.ndarray  # (E,) float
    actuator_cells: np.ndarray  # (n_act,) int cell ids of actuators, action order
    edge_actuators: np.ndarray  # (E, 2) int actuator (action) ids driving the edge, -1 if none
    rigid_items: np.ndarray  # (n_items, 2) int point pairs of the rigid clamp, EvoGym order

    @property
    def n_points(self) -> int:
        return len(self.point_offsets)

    @property
    def n_cells(self) -> int:
        return len(self.cell_rc)

    @property
    def n_edges(self) -> int:
        return len(self.edge_points)

    @property
    def cell_surface(self) -> np.ndarray:
        return self.cell_side_surface.any(axis=1)

    def positions(self, x: int, y: int) -> np.ndarray:
        """Initial point positions (n, 2) for placement (x, y) in voxels, with EvoGym's exact arithmetic."""
        height = self.grid.shape[0]
        cx = self.point_offsets[:, 0].astype(np.float64)
        ry = self.point_offsets[:, 1].astype(np.float64)
        # the order of operations is EvoGym's: it decides exact touching contacts at t = 0
        # (docs/evogym.md#points-and-placement)
        px = (VOXEL * x) + cx * VOXEL
        py = ((VOXEL * y) + height * VOXEL) - ry * VOXEL
        return np.stack([px, py], axis=1)


def full_connectivity(grid: np.ndarray) -> set[tuple[int, int]]:
    """Every pair of 4-adjacent non-empty cells, as flat-index pairs (EvoGym's get_full_connectivity)."""
    h, w = grid.shape
    conn = set()
    for r in range(h):
        for c in range(w):
            if grid[r, c] == EMPTY:
                continue
            if c + 1 < w and grid[r, c + 1] != EMPTY:
                conn.add((r * w + c, r * w + c + 1))
            if r + 1 < h and grid[r + 1, c] != EMPTY:
                conn.add((r * w + c, (r + 1) * w + c))
    return conn


def _find(parent: list[int], i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def compile_object(grid: np.ndarray, connections: Iterable[tuple[int, int]] | None = None) -> ObjectTopology:
    """Build EvoGym's topology for one object grid (docs/evogym.md, "Objects and connections" to
    "Surfaces", "Actuation" and "Length clamps")."""
    grid = np.asarray(grid, dtype=np.int64)
    h, w = grid.shape
    conn = full_connectivity(grid) if connections is None else {tuple(sorted(p)) for p in connections}

    def connected(a: tuple[int, int], b: tuple[int, int]) -> bool:
        (r1, c1), (r2, c2) = a, b
        if not (0 <= r2 < h and 0 <= c2 < w) or grid[r2, c2] == EMPTY:
            return False
        return tuple(sorted((r1 * w + c1, r2 * w + c2))) in conn

    cells = [(r, c) for r in range(h) for c in range(w) if grid[r, c] != EMPTY]
    cell_id = {rc: i for i, rc in enumerate(cells)}
    # corners linked through connected sides are one point; the union-find gives the classes and the
    # first corner of each class in scan order (cells row-major, corners TL, TR, BL, BR) creates it
    parent = list(range(4 * len(cells)))

    def union(i: int, j: int) -> None:
        ri, rj = _find(parent, i), _find(parent, j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)

    for i, (r, c) in enumerate(cells):
        if connected((r, c), (r, c + 1)):
            j = cell_id[(r, c + 1)]
            union(4 * i + TR, 4 * j + TL)
            union(4 * i + BR, 4 * j + BL)
        if connected((r, c), (r + 1, c)):
            j = cell_id[(r + 1, c)]
            union(4 * i + BL, 4 * j + TL)
            union(4 * i + BR, 4 * j + TR)

    point_of_class: dict[int, int] = {}
    offsets = []
    cell_points = np.zeros((len(cells), 4), dtype=np.int64)
    for i, (r, c) in enumerate(cells):
        for k in (TL, TR, BL, BR):  # EvoGym's creation order of corners
            root = _find(parent, 4 * i + k)
            if root not in point_of_class:
                point_of_class[root] = len(offsets)
                dc, dr = _CORNER_OFFSETS[k]
                offsets.append((c + dc, r + dr))
            cell_points[i, k] = point_of_class[root]

    # side edges in scan order top, bottom, left, right; shared sides are reused (docs/evogym.md#edges)
    edges: list[tuple[int, int]] = []
    rest: list[float] = []
    cell_sides = np.full((len(cells), 4), -1, dtype=np.int64)
    for i, (r, c) in enumerate(cells):
        p = cell_points[i]
        if connected((r, c), (r - 1, c)):
            cell_sides[i, TOP] = cell_sides[cell_id[(r - 1, c)], BOTTOM]
        else:
            cell_sides[i, TOP] = len(edges)
            edges.append((p[TL], p[TR]))
        cell_sides[i, BOTTOM] = len(edges)
        edges.append((p[BL], p[BR]))
        if connected((r, c), (r, c - 1)):
            cell_sides[i, LEFT] = cell_sides[cell_id[(r, c - 1)], RIGHT]
        else:
            cell_sides[i, LEFT] = len(edges)
            edges.append((p[TL], p[BL]))
        cell_sides[i, RIGHT] = len(edges)
        edges.append((p[TR], p[BR]))
    n_sides = len(edges)
    rest = [SIDE_LENGTH] * n_sides
    for i in range(len(cells)):
        p = cell_points[i]
        edges.append((p[TR], p[BL]))
        edges.append((p[TL], p[BR]))
        rest += [DIAG_LENGTH, DIAG_LENGTH]

    # stiffness: sides start rigid and are overwritten in row-major order by soft/actuator cells
    # (docs/evogym.md#stiffness)
    stiffness = np.full(len(edges), K_RIGID)
    diag_k = {RIGID: K_RIGID / 2, SOFT: K_SOFT / 4, H_ACT: K_ACT / 2, V_ACT: K_ACT / 2, FIXED: K_RIGID / 2}
    for i, (r, c) in enumerate(cells):
        m = grid[r, c]
        if m == SOFT:
            stiffness[cell_sides[i]] = K_SOFT
        elif m in (H_ACT, V_ACT):
            stiffness[cell_sides[i]] = K_ACT
        stiffness[n_sides + 2 * i : n_sides + 2 * i + 2] = diag_k[int(m)]

    side_surface = np.zeros((len(cells), 4), dtype=bool)
    for i, (r, c) in enumerate(cells):
        for side, (dr, dc) in ((TOP, (-1, 0)), (RIGHT, (0, 1)), (BOTTOM, (1, 0)), (LEFT, (0, -1))):
            side_surface[i, side] = not connected((r, c), (r + dr, c + dc))

    materials = np.array([grid[r, c] for r, c in cells], dtype=np.int64)
    actuator_cells = np.array([i for i, m in enumerate(materials) if m in (H_ACT, V_ACT)], dtype=np.int64)
    edge_acts: list[list[int]] = [[] for _ in edges]
    for a, i in enumerate(actuator_cells):
        sides = (TOP, BOTTOM) if materials[i] == H_ACT else (LEFT, RIGHT)
        for s in sides:
            edge_acts[cell_sides[i, s]].append(a)
    edge_actuators = np.full((len(edges), 2), -1, dtype=np.int64)
    for e, acts in enumerate(edge_acts):
        edge_actuators[e, : len(acts)] = acts

    rigid_items = []
    for i in range(len(cells)):
        if materials[i] == RIGID:
            for s in (TOP, RIGHT, BOTTOM, LEFT):
                rigid_items.append(edges[cell_sides[i, s]])

    # EvoGym's ObjectCreator then orients every surface side clockwise (Environment::swap_edge swaps
    # a and b): an unconnected bottom side runs BR -> BL, an unconnected left side BL -> TL. The spring
    # and global-clamp sums add every edge's a end, then its b end, so this decides the order in which
    # each point's sum is added (the last bits; free fall is then bit-identical to EvoGym). The rigid
    # clamp's items above keep the creation direction, as EvoGym's do.
    for i in range(len(cells)):
        for side in (BOTTOM, LEFT):
            if side_surface[i, side]:
                e = cell_sides[i, side]
                edges[e] = (edges[e][1], edges[e][0])

    return ObjectTopology(
        grid=grid,
        point_offsets=np.array(offsets, dtype=np.int64).reshape(-1, 2),
        cell_rc=np.array(cells, dtype=np.int64).reshape(-1, 2),
        cell_material=materials,
        cell_points=cell_points,
        cell_sides=cell_sides,
        cell_side_surface=side_surface,
        edge_points=np.array(edges, dtype=np.int64).reshape(-1, 2),
        edge_rest=np.array(rest, dtype=np.float64),
        edge_stiffness=stiffness,
        actuator_cells=actuator_cells,
        edge_actuators=edge_actuators,
        rigid_items=np.array(rigid_items, dtype=np.int64).reshape(-1, 2),
    )


def rigid_waves(items: np.ndarray) -> np.ndarray:
    """Wave number of each sequential rigid-clamp item; items of one wave touch disjoint points.

    Running the waves in order, each vectorised, is bit-identical to EvoGym's sequential loop
    (docs/evogym.md#length-clamps)."""
    last: dict[int, int] = {}
    waves = np.zeros(len(items), dtype=np.int64)
    for j, (a, b) in enumerate(items):
        waves[j] = max(last.get(int(a), -1), last.get(int(b), -1)) + 1
        last[int(a)] = last[int(b)] = int(waves[j])
    return waves


# ---------------------------------------------------------------------------------------------
# validation of user bodies (the boundary where bad input must be refused with a clear message)


def as_body_grid(body, capacity: Sequence[int] = (5, 5), require_actuator: bool = True) -> np.ndarray:
    """Validate a robot body and return it as an int64 (H, W) array; raise ValueError naming the problem."""
    try:
        arr = np.asarray(body)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"body must be a 2-D array of materials, could not convert it: {e}") from None
    if arr.dtype == object:
        raise ValueError("body must be a 2-D array of materials; got ragged or non-numeric rows")
    if arr.ndim != 2:
        raise ValueError(f"body must be 2-D (rows x columns), got {arr.ndim}-D with shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"body must have at least one row and one column, got shape {arr.shape}")
    cap_h, cap_w = int(capacity[0]), int(capacity[1])
    if arr.shape[0] > cap_h or arr.shape[1] > cap_w:
        raise ValueError(
            f"body of shape {arr.shape} is larger than the capacity {cap_h}x{cap_w}; "
            f"build the environment with a larger capacity"
        )
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"body materials must be integers (or floats holding whole numbers), got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("body contains NaN or infinite entries; materials must be whole numbers 0..4")
        if not np.all(arr == np.round(arr)):
            bad = arr[arr != np.round(arr)][0]
            raise ValueError(f"body materials must be whole numbers, found {bad!r}")
    grid = arr.astype(np.int64)
    bad = grid[(grid < EMPTY) | (grid > V_ACT)]
    if bad.size:
        raise ValueError(
            f"body materials must be in 0..4 (0 empty, 1 rigid, 2 soft, 3 horizontal actuator, "
            f"4 vertical actuator); found {int(bad[0])}"
        )
    if not is_connected(grid):
        raise ValueError("body is not connected: its non-empty voxels must form one 4-connected component")
    if require_actuator and not has_actuator(grid):
        raise ValueError("body has no actuator: at least one voxel must be 3 (horizontal) or 4 (vertical)")
    return grid


def max_points(height: int, width: int) -> int:
    """Upper bound on the point count of any connected body in an H x W box (2 per cell + 2, a tree)."""
    return 2 * height * width + 2


def max_edges(height: int, width: int) -> int:
    """Upper bound on the edge count: 6 per cell minus at least (cells - 1) shared sides."""
    return 5 * height * width + 1
