"""Physics rules on hand-made cases: the instability detector, the abort snapshot, contact, clamps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.sim import fast, physics
from misco_jax.sim.body import compile_object, rigid_waves

BODY = np.array([[3, 3, 3], [3, 0, 3], [3, 3, 3]])  # a ring: 8 surface cells


@pytest.fixture(autouse=True)
def _x64():
    """These tests call the simulator's internals, which run in the float64 scope that the env's
    public methods enter for them (misco_jax.sim.numerics.with_x64), whatever the global setting."""
    with jax.enable_x64(True):
        yield


def test_instability_counts_ordered_non_adjacent_pairs():
    env = misco_jax.make("Walker-v0")
    body = env.make_params(BODY).body
    cr = body.unstable_pairs.shape[0]
    # cells in row-major order: 0 (0,0) 1 (0,1) 2 (0,2) 3 (1,0) 4 (1,2) 5 (2,0) 6 (2,1) 7 (2,2)
    far = np.asarray(body.unstable_pairs)
    assert far[0, 2] and far[2, 0] and far[0, 4]  # (0,0)-(0,2) and (0,0)-(1,2): Chebyshev distance 2
    assert not far[0, 1] and not far[0, 3] and not far[1, 4]  # side or corner neighbours
    n_surface = int(body.n_surface)
    assert n_surface == 8
    overlap = np.zeros((cr, cr), bool)
    pairs = [(0, 2), (0, 5), (0, 7), (2, 5)]  # 4 unordered far pairs = 8 ordered: not more than 8
    for i, j in pairs:
        overlap[i, j] = overlap[j, i] = True
    assert not bool(physics.instability(jnp.asarray(overlap), body))
    overlap[2, 7] = overlap[7, 2] = True  # now 10 ordered pairs > 8 surface cells
    assert bool(physics.instability(jnp.asarray(overlap), body))


@pytest.mark.parametrize("kind", ["exact", "fast"])
def test_abort_reports_the_previous_snapshot(monkeypatch, kind):
    env = misco_jax.make("Walker-v0", physics=kind)
    params = env.make_params(BODY)
    obs0, state = env.reset_to_layout(0, params)
    step = env.step_no_reset
    obs1, state1, _, _, _ = jax.jit(step)(state, jnp.full(env.action_size, 1.3), params)

    def fake(overlap, body):  # the detector fires in the first substep of the next env step
        return jnp.ones(jnp.shape(body), bool) if kind == "fast" else jnp.array(True)

    monkeypatch.setattr(fast if kind == "fast" else physics, "instability", fake)
    fast._stepper.cache_clear()  # the fast kernel is built once per env: rebuild it with the fake
    obs2, state2, reward, terminated, info = step(state1, jnp.full(env.action_size, 1.3), params)
    assert bool(info["unstable"]) and bool(terminated)
    np.testing.assert_array_equal(np.asarray(obs2), np.asarray(obs1))
    np.testing.assert_array_equal(np.asarray(state2.sim.pos), np.asarray(state1.sim.pos))
    assert float(reward) == -3.0  # the movement part is exactly 0


def test_actuation_targets_average_shared_actuators():
    env = misco_jax.make("Walker-v0")
    body = env.make_params([[3], [3]]).body  # two stacked horizontal actuators share one side
    action = jnp.zeros(env.action_size).at[0].set(0.8).at[1].set(1.4)
    targets = np.asarray(physics.actuation_targets(action, body))
    topo = compile_object(np.array([[3], [3]]))
    shared = topo.cell_sides[0, 2]  # bottom of the upper cell = top of the lower one
    assert np.isclose(targets[shared], 0.1 * (0.8 + 1.4) / 2)
    assert np.isclose(targets[topo.cell_sides[0, 0]], 0.1 * 0.8)
    diag = topo.n_edges - 1
    assert targets[diag] == topo.edge_rest[diag]  # diagonals are never actuated


def test_resting_body_feels_contact_and_stays_on_the_ground():
    out = misco_jax.replay("Walker-v0", [[2, 2, 2], [3, 3, 3]], np.ones((40, 3)))
    ys = out["robot_pos"][:, 1, :]
    assert ys.min() > 0.09 and ys.min() < 0.1001  # it neither sinks through nor floats off
    assert np.all(np.abs(out["robot_vel"][-1]) < 0.5)


def test_global_clamp_pulls_overstretched_edges_back():
    env = misco_jax.make("Walker-v0")
    params = env.make_params([[4]])
    body = params.body
    pos = env.reset_to_layout(0, params)[1].sim.pos
    stretched = pos.at[1, 0].add(0.05)  # top edge at 150 % of its rest length
    out = physics._global_clamp(stretched, body)
    top = float(jnp.linalg.norm(out[1] - out[0]))
    assert top < float(jnp.linalg.norm(stretched[1] - stretched[0]))
    # its own correction removes 80 % of the excess over 125 %; the stretched diagonal adds a little
    assert 0.125 < top < 0.15 - 0.7 * (0.15 - 0.125)


def test_rigid_clamp_waves_equal_the_sequential_loop():
    rng = np.random.default_rng(0)
    grid = np.array([[1, 1, 3], [1, 1, 1], [3, 1, 1]])
    env = misco_jax.make("Walker-v0")
    params = env.make_params(grid)
    pos = np.asarray(params.body.robot_init) + rng.normal(0, 0.004, params.body.robot_init.shape)
    topo = compile_object(grid)
    seq = pos.copy()
    for a, b in topo.rigid_items:  # EvoGym's sequential pass, written plainly
        d = seq[a] - seq[b]
        length = np.sqrt(d[0] * d[0] + d[1] * d[1])
        strain = length / 0.1
        c = 0.0
        if strain >= 1.03:
            c = (length - 0.1 * 1.03) / (length * 2)
        if strain <= 0.97:
            c = (length - 0.1 * 0.97) / (length * 2)
        seq[a] -= 0.5 * c * d
        seq[b] += 0.5 * c * d
    waves = np.asarray(physics._rigid_clamp(jnp.asarray(pos), params.body))
    np.testing.assert_allclose(waves[: topo.n_points], seq[: topo.n_points], rtol=0, atol=1e-15)
    assert rigid_waves(topo.rigid_items).max() + 1 == int(params.body.n_waves)


def test_compact_returns_the_true_indices_of_a_rank_range_in_order():
    rng = np.random.default_rng(3)
    # the last three use the binary search for words (size x words >= physics.SEARCH_FROM), as
    # contact_demand's single chunk does (11,600 corner tests into as many slots for a 5x5 body)
    cases = [
        (700, 96, 0.12),
        (700, 96, 0.5),
        (768, 48, 0.03),
        (37, 64, 0.6),
        (64, 10, 0.0),
        (33, 40, 1.0),
        (2900, 1450, 0.1),
        (11600, 11600, 0.02),
        (4100, 4100, 1.0),
    ]
    compact = jax.jit(jax.vmap(physics.compact, in_axes=(0, None, 0)), static_argnums=1)
    for n, size, p in cases:
        masks = rng.random((6, n)) < p
        starts = np.array([0, 0, 1, size, 3 * size + 5, n])  # chunks from the first, later, past the end
        idx, count = compact(jnp.asarray(masks), size, jnp.asarray(starts, jnp.int32))
        for m, s0, got, k in zip(masks, starts, np.asarray(idx), np.asarray(count)):
            want = np.flatnonzero(m)[s0 : s0 + size]
            assert k == m.sum()  # the true count, whatever the chunk (the chunk loop reads it)
            np.testing.assert_array_equal(got[: len(want)], want)
            assert np.all(got[len(want) :] == 0)


def test_reach_filter_drops_only_pairs_without_contacts():
    """The corner-in-box filter (physics.reach) must keep every pair that makes a contact: the forces
    with and without it are the same bits, on landings (Jumper) and robot-package contact (Carrier),
    and it must actually drop pairs (adjacent cells of one body)."""
    from misco_jax.bodies import sample_robot

    rng = np.random.default_rng(3)
    dropped = 0
    for task in ("Jumper-v0", "Carrier-v0"):
        env = misco_jax.make(task)
        bodies = [sample_robot(rng) for _ in range(3)]
        params = env.make_batch_params(bodies)
        keys = jax.random.split(jax.random.PRNGKey(1), len(bodies))
        _, state = jax.vmap(env.reset, in_axes=(0, env.batch_axes()))(keys, params)

        def rollout(st, body, key):
            def one(s, k):
                a = jax.random.uniform(k, (env.action_size,), minval=0.6, maxval=1.6)
                _, s, *_ = env.step_no_reset(s, a, params.replace(body=body))
                return s, s.sim

            return jax.lax.scan(one, st, jax.random.split(key, 40))[1]

        sims = jax.jit(jax.vmap(rollout))(state, params.body, keys)

        def both(pos, fd, body):
            cap = env.capacity
            c = physics._contact_inputs(pos, body, params.terrain, 0)
            ds, sid, _ = physics.window_candidates(
                c["lo"], c["hi"], c["surf"], c["occ"], c["t_lo"], c["t_hi"], cap.window
            )
            iu, ju = np.triu_indices(c["overlap"].shape[0], k=1)
            unfiltered = c["overlap"].reshape(-1)[jnp.asarray(iu * c["overlap"].shape[0] + ju)]
            out = [physics._ordered_contact(c, dd, ds, sid, fd, cap) for dd in (c["dd_mask"], unfiltered)]
            return out[0], out[1], jnp.sum(unfiltered) - jnp.sum(c["dd_mask"])

        f = jax.jit(jax.vmap(jax.vmap(both, in_axes=(0, 0, None))))
        kept, every, n_dropped = f(sims.pos, sims.fd_vel, params.body)
        np.testing.assert_array_equal(np.asarray(kept), np.asarray(every))
        assert np.abs(np.asarray(every)).sum() > 0  # contacts happened
        dropped += int(np.asarray(n_dropped).sum())
    assert dropped > 0
