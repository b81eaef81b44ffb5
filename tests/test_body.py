"""Body and world compilation: EvoGym's point/edge counts, placement and validation
(docs/evogym.md, from "Objects and connections" to "Object order", and "Reference counts and golden
numbers")."""

import numpy as np
import pytest

import misco_jax
from misco_jax.bodies import is_connected, sample_robot
from misco_jax.sim.body import compile_object, max_points, rigid_waves
from misco_jax.sim.world import load_object

FULL = np.full((5, 5), 3)


def test_full_block_counts():
    t = compile_object(FULL)
    assert (t.n_points, t.n_edges) == (36, 110)
    assert t.cell_surface.sum() == 16
    assert t.cell_side_surface.sum() == 20


def test_package_and_peg_counts():
    pkg, peg = compile_object(load_object("package").grid), compile_object(load_object("peg").grid)
    assert (pkg.n_points, pkg.n_edges, pkg.cell_surface.sum(), pkg.cell_side_surface.sum()) == (12, 29, 6, 10)
    assert (peg.n_points, peg.n_edges) == (12, 26)


def test_diagonal_only_contact_duplicates_points():
    t = compile_object(np.array([[3, 3, 3], [3, 0, 3], [3, 3, 0]]))
    assert t.n_points == 16  # 15 lattice corners, one of them split in two
    corner = np.array([2, 2])  # (col, row) of the lattice point shared only diagonally
    coincident = np.nonzero((t.point_offsets == corner).all(axis=1))[0]
    assert len(coincident) == 2


# docs/evogym.md#reference-counts-and-golden-numbers: terrain points / edges / surface cells, and totals
# with a full 5x5 robot
TERRAIN = {
    "Walker-v0": (202, 501, 100, 238, 611),
    "Climber-v0": (380, 950, 190, 416, 1060),
    "DownStepper-v0": (170, 421, 84, 206, 531),
    "Carrier-v0": (202, 501, 100, 250, 640),
    "Pusher-v0": (202, 501, 100, 250, 640),
    "Catcher-v0": (226, 553, 110, 274, 692),
    "PlatformJumper-v0": (174, 407, 80, 210, 517),
    "Flipper-v0": (142, 351, 70, 178, 461),
    "Jumper-v0": (150, 371, 74, 186, 481),
}


@pytest.mark.parametrize("task", sorted(TERRAIN))
def test_terrain_counts(task):
    env = misco_jax.make(task)
    statics = [compile_object(o.grid, o.connections) for o in env.world.static_objects]
    dynamics = [compile_object(o.grid, o.connections) for o in env.world.dynamic_objects]
    pts, edges, surf, total_p, total_e = TERRAIN[task]
    assert sum(t.n_points for t in statics) == pts
    assert sum(t.n_edges for t in statics) == edges
    assert sum(int(t.cell_surface.sum()) for t in statics) == surf
    assert env.terrain.cell_points.shape[0] == surf
    assert 36 + pts + sum(t.n_points for t in dynamics) == total_p
    assert 110 + edges + sum(t.n_edges for t in dynamics) == total_e


def test_initial_positions_use_evogym_arithmetic():
    t = compile_object(FULL)
    pos = t.positions(1, 1)
    assert pos[:, 1].min() == 0.09999999999999998  # a hair below the ground top, as in EvoGym
    assert compile_object(FULL).positions(1, 6)[:, 1].min() == 0.6000000000000001


def test_rigid_waves_of_full_rigid_block():
    t = compile_object(np.full((5, 5), 1))
    waves = rigid_waves(t.rigid_items)
    assert len(t.rigid_items) == 100 and waves.max() + 1 == 36
    for w in range(36):  # items of one wave touch disjoint points
        pts = t.rigid_items[waves == w].ravel()
        assert len(pts) == len(set(pts.tolist()))


def test_sample_robot_is_valid_and_reproducible():
    a = [sample_robot(np.random.default_rng(3)) for _ in range(2)]
    assert np.array_equal(a[0], a[1])
    rng = np.random.default_rng(0)
    for _ in range(50):
        b = sample_robot(rng)
        assert is_connected(b) and np.isin(b, (3, 4)).any()
        assert compile_object(b).n_points <= max_points(5, 5)


@pytest.mark.parametrize(
    "body, message",
    [
        (np.ones(5), "2-D"),
        (np.ones((6, 5)), "larger than the capacity"),
        (np.full((2, 2), 3.5), "whole numbers"),
        (np.array([[3, 7]]), "0..4"),
        (np.array([[3, -1]]), "0..4"),
        (np.array([[3, 0, 3]]), "not connected"),
        (np.array([[1, 2]]), "no actuator"),
        (np.zeros((2, 2)), "not connected"),
        ([[3, 3], [3]], "2-D array"),
    ],
)
def test_bad_bodies_are_refused(body, message):
    env = misco_jax.make("Walker-v0")
    with pytest.raises(ValueError, match=message):
        env.make_params(body)


def test_accepts_any_integer_dtype_and_whole_floats():
    env = misco_jax.make("Walker-v0")
    for body in (np.array([[3, 4]], dtype=np.uint8), np.array([[3.0, 4.0]]), np.array([[3, 4]], dtype=np.int16)):
        assert int(env.make_params(body).body.n_robot_points) == 6


def test_larger_capacity_is_a_parameter():
    env = misco_jax.make("Walker-v0", capacity=misco_jax.Capacity(height=7, width=7))
    params = env.make_params(np.full((7, 7), 3))
    assert int(params.body.n_robot_points) == 64
    assert env.obs_size == 2 + 2 * max_points(7, 7)


def test_surface_sides_run_clockwise_as_evogym_stores_them():
    """EvoGym's swap_edge orients every surface side clockwise; the spring sums' order follows it."""
    from misco_jax.sim.body import BL, BOTTOM, BR, LEFT, RIGHT, TL, TOP, TR, compile_object

    topo = compile_object(np.array([[3, 3]]))
    left, right = topo.cell_points
    ends = lambda cell, side: tuple(topo.edge_points[topo.cell_sides[cell, side]])  # noqa: E731
    assert ends(0, TOP) == (left[TL], left[TR])
    assert ends(0, BOTTOM) == (left[BR], left[BL])  # surface: swapped from the creation direction
    assert ends(0, LEFT) == (left[BL], left[TL])  # surface: swapped
    assert ends(0, RIGHT) == (left[TR], left[BR])  # shared with the right cell's left side: interior
    assert ends(1, BOTTOM) == (right[BR], right[BL])
    assert ends(1, LEFT) == ends(0, RIGHT)  # the shared side keeps its creation direction
