"""EvoGym's box trees (misco_jax.sim.bvh): the libstdc++ set order they depend on, and their shape."""

import json
import os

import numpy as np
import pytest

import misco_jax
from misco_jax.bodies import sample_robot
from misco_jax.sim.body import compile_object
from misco_jax.sim.bvh import StdUnorderedSet, build_tree
from misco_jax.sim.world import load_world

DATA = os.path.join(os.path.dirname(__file__), "data")


def test_set_order_is_libstdcxx():
    # recorded from g++ 12's libstdc++ (tests/data/make_unordered_set_orders.py): the order decides
    # the trees' ties between equal areas, hence the order in which EvoGym adds contact forces
    data = json.load(open(os.path.join(DATA, "unordered_set_orders.json")))
    assert len(data["cases"]) == 80
    for case in data["cases"]:
        s = StdUnorderedSet()
        for op, key in case["ops"]:
            (s.insert if op == "i" else s.erase)(key)
        assert list(s) == case["order"]
        assert s.bucket_count == case["bucket_count"]


def _check_tree(topo, tree):
    surface = np.nonzero(topo.cell_surface)[0]
    assert sorted(tree.leaf_cell.tolist()) == surface.tolist()  # one leaf per surface cell
    assert len(tree.children) == len(surface) - 1 and tree.root == tree.n_nodes - 1
    # every node but the root is some node's child exactly once, and children come before parents
    kids = tree.children.reshape(-1)
    assert sorted(kids.tolist()) == list(range(tree.n_nodes - 1))
    assert np.all(tree.children < (np.arange(len(tree.children)) + tree.n_leaves)[:, None])
    depth, anc, bits = tree.paths(topo.n_cells)
    assert np.all(depth[surface] >= 0) and np.all(depth[~topo.cell_surface] == -1)
    # the path bits of two leaves differ: the walk meets each leaf pair once
    keys = {tuple(bits[c, : depth[c]]) for c in surface}
    assert len(keys) == len(surface)


def test_trees_of_bodies_and_worlds():
    rng = np.random.default_rng(0)
    for _ in range(20):
        topo = compile_object(sample_robot(rng))
        c = topo.positions(3, 1)[topo.cell_points]
        _check_tree(topo, build_tree(topo.cell_rc, topo.cell_side_surface, c.min(1), c.max(1)))
    for task in ("Climber-v0", "Traverser-v0", "CaveCrawler-v0"):
        for o in misco_jax.make(task).world.layouts[0]:
            topo = compile_object(o.grid, o.connections)
            c = topo.positions(o.x, o.y)[topo.cell_points]
            _check_tree(topo, build_tree(topo.cell_rc, topo.cell_side_surface, c.min(1), c.max(1)))


def test_a_world_object_must_be_connected(tmp_path):
    # EvoGym refuses an object whose neighbours do not join its cells into one piece; so does load_world
    def world(indices, neighbors):
        obj = {"indices": indices, "types": [5] * len(indices), "neighbors": neighbors}
        path = tmp_path / "w.json"
        path.write_text(json.dumps({"grid_width": 4, "grid_height": 2, "objects": {"ground": obj}}))
        return str(path)

    _, (obj,) = load_world(world([0, 1, 2], {"0": [1], "1": [0, 2], "2": [1]}))
    assert obj.grid.shape == (1, 3) and len(obj.connections) == 2
    with pytest.raises(ValueError, match="not connected"):  # cell 2 touches cell 1 but is not joined to it
        load_world(world([0, 1, 2], {"0": [1], "1": [0]}))
    with pytest.raises(ValueError, match="not connected"):  # cells 1 and 3 are not even adjacent
        load_world(world([0, 1, 3], {"0": [1], "1": [0]}))
