"""EvoGym world files (shipped in this package) parsed into placed object grids, host side."""

from __future__ import annotations

import dataclasses
import json
import os
from importlib import resources

import numpy as np

from misco_jax.bodies import EMPTY, FIXED, has_actuator
from misco_jax.sim.body import _find

WORLD_FILES = (
    "Walker-v0",
    "Climber-v0",
    "DownStepper-v0",
    "Carrier-v0",
    "Pusher-v0",
    "PlatformJumper-v0",
    "Flipper-v0",
    "Jumper-v0",
    "Balancer-v0",
    "Balancer-v1",
    "UpStepper-v0",
    "ObstacleTraverser-v0",
    "ObstacleTraverser-v1",
    "Hurdler-v0",
    "GapJumper-v0",
    "Thrower-v0",
    "ShapeChange",
    "Climber-v2",
    "BidirectionalWalker-v0",
    "BridgeWalker-v0",
    "CaveCrawler-v0",
    "Traverser-v0",
    "Lifter-v0",
    "Carrier-v1",
    "Pusher-v1",
    "BeamToppler-v0",
    "BeamSlider-v0",
    "Climber-v1",
    "package",
    "peg",
    "rigid_1x1",
    "rigid_2x2",
    "rigid_3x3",
)


@dataclasses.dataclass(frozen=True)
class PlacedObject:
    """An object grid (row 0 on top), its connections (flat index pairs) and its placement in voxels."""

    name: str
    grid: np.ndarray
    connections: frozenset
    x: int
    y: int

    @property
    def is_static(self) -> bool:
        """Terrain is simply an object made only of fixed voxels (docs/evogym.md#world-files)."""
        cells = self.grid[self.grid != EMPTY]
        return bool(cells.size) and bool(np.all(cells == FIXED))


def world_path(name: str) -> str:
    return str(resources.files("misco_jax.sim").joinpath("worlds", f"{name}.json"))


def load_world(name_or_path: str) -> tuple[tuple[int, int], list[PlacedObject]]:
    """Parse a world JSON (EvoGym format, docs/evogym.md#world-files) into its grid size and placed
    objects."""
    path = name_or_path if os.path.isfile(name_or_path) else world_path(name_or_path)
    if not os.path.isfile(path):
        raise ValueError(f"unknown world {name_or_path!r}; shipped worlds: {', '.join(WORLD_FILES)}")
    try:
        with open(path) as fh:
            spec = json.load(fh)
        width, height = int(spec["grid_width"]), int(spec["grid_height"])
        raw_objects = spec["objects"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"world file {path} is not a valid EvoGym world: {e}") from None
    objects = []
    for name, obj in raw_objects.items():
        idx = np.asarray(obj["indices"], dtype=np.int64)
        types = np.asarray(obj["types"], dtype=np.int64)
        if idx.shape != types.shape or idx.size == 0:
            raise ValueError(f"world {path}: object {name!r} needs as many types as indices")
        xs, ys = idx % width, idx // width
        x0, y0 = int(xs.min()), int(ys.min())
        w, h = int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1
        grid = np.zeros((h, w), dtype=np.int64)
        rows = (h - 1) - (ys - y0)  # the file counts y upwards; object grids have row 0 on top
        grid[rows, xs - x0] = types

        def local(i: int) -> int:
            gx, gy = i % width, i // width
            return ((h - 1) - (gy - y0)) * w + (gx - x0)

        conns = set()
        for i, nbs in obj.get("neighbors", {}).items():
            for j in nbs:
                a, b = local(int(i)), local(int(j))
                if a != b:
                    conns.add((min(a, b), max(a, b)))
        if _components(grid, conns) != 1:
            raise ValueError(
                f"world {path}: object {name!r} is not connected through its neighbors "
                f"(EvoGym refuses such an object: 'object must be connected')"
            )
        objects.append(PlacedObject(name, grid, frozenset(conns), x0, y0))
    return (width, height), objects


def _components(grid: np.ndarray, connections) -> int:
    """The number of connected components of an object's cells under its connections, as EvoGym's
    `ObjectCreator::get_connected_components` floods them."""
    flat = grid.reshape(-1) != EMPTY
    parent = list(range(flat.size))

    def cell(i):  # a neighbour index outside the object's box joins nothing
        return 0 <= i < flat.size and flat[i]

    for a, b in connections:
        if cell(a) and cell(b):
            parent[_find(parent, a)] = _find(parent, b)
    return len({_find(parent, int(i)) for i in np.flatnonzero(flat)})


def load_object(name: str) -> PlacedObject:
    """The single object of a one-object world file (package.json, peg.json)."""
    _, objs = load_world(name)
    if len(objs) != 1:
        raise ValueError(f"world {name!r} holds {len(objs)} objects, expected one")
    return objs[0]


def placed(obj: PlacedObject, name: str, x: int, y: int) -> PlacedObject:
    return dataclasses.replace(obj, name=name, x=int(x), y=int(y))


def sort_objects(objects: list[PlacedObject]) -> list[PlacedObject]:
    """EvoGym's load order: objects with an actuator (robots) by name, then the rest by name
    (docs/evogym.md#object-order)."""

    def is_robot(o: PlacedObject) -> bool:
        return has_actuator(o.grid)

    return sorted(objects, key=lambda o: (not is_robot(o), o.name))
