"""EvoGym's per-object bounding-box trees, built on the host exactly as its C++ builds them.

EvoGym resolves contact by walking, for every pair of objects, the two objects' box trees
(`PhysicsEngine::resolve_object_collisions`), and adds each leaf pair's forces as it meets it. Where a
point gets forces from several cell pairs in one substep, that walk order decides the last bits of its
sum, and contact amplifies those bits over hundreds of steps. This module rebuilds each object's tree
(`SimObject::compute_surface` and `compute_bb_tree`) so that the simulator can sort its cell pairs into
the walk's order (`physics.walk_keys`).

The tree is greedy: it merges, again and again, the adjacent pair of unfinished nodes whose union box
has the least area. Equal areas are frequent (cells are alike), and the C++ decides them by the
iteration order of `std::unordered_set<int>` (the surface cells and each node's neighbour set), so
`StdUnorderedSet` reproduces libstdc++'s hashtable: its buckets, its rehash policy and where an insert
lands in its single forward list. Checked against g++ 12's libstdc++ on random insert/erase sequences
(DEVELOPERS.md, "Parity")."""

from __future__ import annotations

import bisect
import dataclasses

import numpy as np

# libstdc++'s __prime_list (hashtable-aux.cc), as far as any object here needs (a set of < 10^6 ints)
_PRIMES = (
    2,
    3,
    5,
    7,
    11,
    13,
    17,
    19,
    23,
    29,
    31,
    37,
    41,
    43,
    47,
    53,
    59,
    61,
    67,
    71,
    73,
    79,
    83,
    89,
    97,
    103,
    109,
    113,
    127,
    137,
    139,
    149,
    157,
    167,
    179,
    193,
    199,
    211,
    227,
    241,
    257,
    277,
    293,
    313,
    337,
    359,
    383,
    409,
    439,
    467,
    503,
    541,
    577,
    619,
    661,
    709,
    761,
    823,
    887,
    953,
    1031,
    1109,
    1193,
    1289,
    1381,
    1493,
    1613,
    1741,
    1879,
    2029,
    2179,
    2357,
    2549,
    2753,
    2971,
    3209,
    3469,
    3739,
    4027,
    4349,
    4703,
    5087,
    5503,
    5953,
    6427,
    6949,
    7517,
    8123,
    8783,
    9497,
    10273,
    11113,
    12011,
    12983,
    14033,
    15173,
    16411,
    17749,
    19183,
    20753,
    22447,
    24281,
    26267,
    28411,
    30727,
    33223,
    35933,
    38873,
    42043,
    45481,
    49201,
    53201,
    57557,
    62233,
    67307,
    72817,
    78779,
    85229,
    92203,
    99733,
    107897,
    116731,
    126271,
    136607,
    147793,
    159871,
    172933,
    187091,
    202409,
    218971,
    236897,
    256279,
    277261,
    299951,
    324503,
    351061,
    379787,
    410857,
    444487,
    480881,
    520241,
    562841,
    608903,
    658753,
    712697,
    771049,
    834181,
    902483,
    976369,
)
_FAST_BKT = (2, 2, 2, 3, 5, 5, 7, 7, 11, 11, 11, 11, 13, 13)


class StdUnorderedSet:
    """The iteration order of libstdc++'s `std::unordered_set<int>` under insert and erase.

    The table is one forward list; the elements of a bucket are contiguous in it. An insert into a
    non-empty bucket goes in front of that bucket's first element, into an empty bucket at the front of
    the list. A rehash re-inserts the elements in list order into the new buckets (the same rule).
    std::hash<int> is the identity and the bucket is hash % bucket_count. Erase unlinks (no rehash)."""

    def __init__(self):
        self.order: list[int] = []
        self.bucket_count = 1
        self.next_resize = 0

    def __contains__(self, key: int) -> bool:
        return key in self.order

    def __iter__(self):
        return iter(list(self.order))

    def __len__(self) -> int:
        return len(self.order)

    def _next_bkt(self, n: int) -> int:
        if n < len(_FAST_BKT):
            if n == 0:
                return 1
            self.next_resize = _FAST_BKT[n]
            return _FAST_BKT[n]
        i = bisect.bisect_left(_PRIMES, n, lo=6)
        if i >= len(_PRIMES) - 1:
            raise ValueError("set too large for the emulated prime list")
        self.next_resize = _PRIMES[i]
        return _PRIMES[i]

    def _place(self, key: int) -> None:
        b = key % self.bucket_count
        for i, k in enumerate(self.order):
            if k % self.bucket_count == b:
                self.order.insert(i, key)
                return
        self.order.insert(0, key)

    def insert(self, key: int) -> None:
        key = int(key)
        if key in self.order:
            return
        n_elt = len(self.order)
        if n_elt + 1 > self.next_resize:  # _Prime_rehash_policy::_M_need_rehash, max load factor 1
            min_bkts = max(n_elt + 1, 0 if self.next_resize else 11)
            if min_bkts >= self.bucket_count:
                self.bucket_count = self._next_bkt(max(min_bkts + 1, self.bucket_count * 2))
                old, self.order = self.order, []
                for k in old:
                    self._place(k)
            else:
                self.next_resize = self.bucket_count
        self._place(key)

    def erase(self, key: int) -> None:
        key = int(key)
        if key in self.order:
            self.order.remove(key)


# Boxel neighbour slots of EvoGym (main.h): the four sides, then the four diagonals
_TOP, _BOT, _LEFT, _RIGHT, _TOP_LEFT, _TOP_RIGHT, _BOT_LEFT, _BOT_RIGHT = range(8)


@dataclasses.dataclass(frozen=True)
class BoxTree:
    """One object's tree: nodes in EvoGym's index order (the leaves first, one per surface cell in the
    order of its surface set), each internal node with its two children (a first)."""

    leaf_cell: np.ndarray  # (n_leaves,) int the object's cell (row-major index) of each leaf
    children: np.ndarray  # (n_nodes - n_leaves, 2) int node ids (a, b) of each internal node
    root: int

    @property
    def n_leaves(self) -> int:
        return len(self.leaf_cell)

    @property
    def n_nodes(self) -> int:
        return self.n_leaves + len(self.children)

    def paths(self, n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each of the object's n_cells cells: the depth of its leaf (-1 for a cell without one), the
        internal nodes from the root down (internal-node indices: 0 is node n_leaves) and the child bit
        taken below each (1 for b)."""
        depth = np.full(n_cells, -1, np.int64)
        anc: dict[int, list[int]] = {}
        bits: dict[int, list[int]] = {}
        stack = [(self.root, [], [])]
        while stack:
            node, a, b = stack.pop()
            if node < self.n_leaves:
                c = int(self.leaf_cell[node])
                depth[c], anc[c], bits[c] = len(a), a, b
                continue
            k = node - self.n_leaves
            for bit in (0, 1):
                stack.append((int(self.children[k, bit]), a + [k], b + [bit]))
        d = max([len(v) for v in anc.values()] + [0])
        anc_arr = np.zeros((n_cells, d), np.int64)
        bit_arr = np.zeros((n_cells, d), np.int64)
        for c, a in anc.items():
            anc_arr[c, : len(a)] = a
            bit_arr[c, : len(a)] = bits[c]
        return depth, anc_arr, bit_arr

    def boxes(self, leaf_lo: np.ndarray, leaf_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every internal node's box from its leaves' boxes (n_leaves, 2), as `recompute_bbs` refits
        them: children before parents, min and max per coordinate (exact in any order)."""
        lo, hi = list(np.asarray(leaf_lo, np.float64)), list(np.asarray(leaf_hi, np.float64))
        for a, b in self.children:
            lo.append(np.minimum(lo[a], lo[b]))
            hi.append(np.maximum(hi[a], hi[b]))
        return np.array(lo[self.n_leaves :]).reshape(-1, 2), np.array(hi[self.n_leaves :]).reshape(-1, 2)


def _union_area(lo1, hi1, lo2, hi2) -> float:
    lo = np.minimum(lo1, lo2)
    hi = np.maximum(hi1, hi2)
    return float((hi[0] - lo[0]) * (hi[1] - lo[1]))


def build_tree(cell_rc: np.ndarray, side_surface: np.ndarray, cell_lo: np.ndarray, cell_hi: np.ndarray) -> BoxTree:
    """`SimObject::compute_surface` then `compute_bb_tree` for one object.

    cell_rc (C, 2) the object's cells (row, col), row-major as EvoGym stores its boxels; side_surface
    (C, 4) top, right, bottom, left without a connected neighbour; cell_lo/hi (C, 2) each cell's box at
    creation (the exact floats: equal union areas are decided by the sets' order)."""
    rc = np.asarray(cell_rc, np.int64)
    n = len(rc)
    index = {(int(r), int(c)): i for i, (r, c) in enumerate(rc)}
    nb = np.zeros((n, 8), bool)
    nb[:, _TOP], nb[:, _RIGHT] = ~side_surface[:, 0], ~side_surface[:, 1]
    nb[:, _BOT], nb[:, _LEFT] = ~side_surface[:, 2], ~side_surface[:, 3]

    def cell_at(r, c):
        return index.get((r, c))

    for i, (r, c) in enumerate(rc):  # ObjectCreator's diagonal neighbours
        for slot, (dr, dc), v, h in (
            (_TOP_LEFT, (-1, -1), _TOP, _LEFT),
            (_TOP_RIGHT, (-1, 1), _TOP, _RIGHT),
            (_BOT_LEFT, (1, -1), _BOT, _LEFT),
            (_BOT_RIGHT, (1, 1), _BOT, _RIGHT),
        ):
            via_v = nb[i, v] and nb[cell_at(r + dr, c), h]
            via_h = nb[i, h] and nb[cell_at(r, c + dc), v]
            nb[i, slot] = via_v or via_h

    surface_set = StdUnorderedSet()
    for i in range(n):
        if not nb[i, :4].all():
            surface_set.insert(i)
    surface = list(surface_set)
    if not surface:
        raise ValueError("object has no surface")
    new_index = {(int(rc[b, 0]), int(rc[b, 1])): i for i, b in enumerate(surface)}
    lo = [np.asarray(cell_lo[b], np.float64) for b in surface]
    hi = [np.asarray(cell_hi[b], np.float64) for b in surface]
    neighbors = [StdUnorderedSet() for _ in surface]
    for i, b in enumerate(surface):
        r, c = int(rc[b, 0]), int(rc[b, 1])
        for slot, (dr, dc) in ((_TOP, (-1, 0)), (_BOT, (1, 0)), (_LEFT, (0, -1)), (_RIGHT, (0, 1))):
            if nb[b, slot] and (r + dr, c + dc) in new_index:
                neighbors[i].insert(new_index[(r + dr, c + dc)])
        if len(neighbors[i]):
            continue
        for slot, (dr, dc) in (
            (_TOP_LEFT, (-1, -1)),
            (_TOP_RIGHT, (-1, 1)),
            (_BOT_LEFT, (1, -1)),
            (_BOT_RIGHT, (1, 1)),
        ):
            if nb[b, slot] and (r + dr, c + dc) in new_index:
                neighbors[i].insert(new_index[(r + dr, c + dc)])

    finished = [False] * len(surface)
    children: list[tuple[int, int]] = []
    while True:
        a_idx = b_idx = -1
        best = np.finfo(np.float64).max
        for i in range(len(finished)):
            if finished[i]:
                continue
            for j in neighbors[i]:
                if finished[j]:
                    continue
                area = _union_area(lo[i], hi[i], lo[j], hi[j])
                if area < best:
                    best, a_idx, b_idx = area, i, j
        if a_idx == -1:  # no connected pair left: the C++ merges disconnected components
            for i in range(len(finished)):
                if finished[i]:
                    continue
                for j in range(len(finished)):
                    if finished[j] or i == j:
                        continue
                    area = _union_area(lo[i], hi[i], lo[j], hi[j])
                    if area < best:
                        best, a_idx, b_idx = area, i, j
        if a_idx == -1:
            break
        new = len(finished)
        children.append((a_idx, b_idx))
        lo.append(np.minimum(lo[a_idx], lo[b_idx]))
        hi.append(np.maximum(hi[a_idx], hi[b_idx]))
        s = StdUnorderedSet()
        for k in neighbors[a_idx]:
            s.insert(k)
        for k in neighbors[b_idx]:
            s.insert(k)
        finished[a_idx] = finished[b_idx] = True
        s.erase(a_idx)
        s.erase(b_idx)
        for k in s:
            neighbors[k].erase(a_idx)
            neighbors[k].erase(b_idx)
            neighbors[k].insert(new)
        neighbors.append(s)
        finished.append(False)
    return BoxTree(
        leaf_cell=np.array(surface, np.int64),
        children=np.array(children, np.int64).reshape(-1, 2),
        root=len(finished) - 1,
    )
