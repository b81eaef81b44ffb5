"""The fast physics against the exact one: one substep from the same states, short replays, the
lattice's boundary, and the batching contract (vmap, nested vmap, batch size)."""

import functools
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.bodies import sample_robot
from misco_jax.sim.numerics import with_x64

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.fast_vs_exact import exact_states, substep_pair  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "data", "parity")
CASES = ["Walker-v0__mixed__hold.npz", "Carrier-v0__walker__hold.npz", "Catcher-v0__s0__sine.npz"]


def _case(name):
    ref = np.load(os.path.join(DATA, name), allow_pickle=True)
    return str(ref["task"]), ref["body"], ref["actions"]


@functools.cache
def _programs(task):
    """Jitted: the exact states of an open-loop run, and one substep from each in both physics."""
    exact = misco_jax.make(task, physics="exact")
    states = functools.partial(exact_states, exact)
    pair = jax.vmap(functools.partial(substep_pair, exact), in_axes=(0, 0, None))
    return exact, jax.jit(with_x64(states)), jax.jit(with_x64(pair))


@pytest.mark.parametrize("name", CASES)
def test_one_substep_matches_exact_from_the_same_states(name):
    """From 40 exact states of a recorded case, one fast substep lands within 1e-12 of the exact one
    in position and 1e-8 in velocity (rounding, not physics: a missed or extra contact pair, a wrong
    edge or a spring on the wrong slot moves a point by 1e-6 or more in one substep)."""
    task, body, actions = _case(name)
    env, states, one_substep = _programs(task)
    params = env.make_params(body)
    n = int(params.body.n_actuators)
    T = min(200, len(actions))
    padded = np.ones((T, env.action_size))
    padded[:, :n] = actions[:T]
    with jax.enable_x64(True):
        traj = states(params, jnp.asarray(padded), 0)
        pick = np.linspace(0, T - 2, 40).astype(int)
        sub = jax.tree.map(lambda x: x[pick], traj)
        ex, fa = one_substep(sub, jnp.asarray(padded[pick + 1]), params)
    dx = np.abs(np.asarray(ex.pos) - np.asarray(fa.pos)).max()
    dv = np.abs(np.asarray(ex.vel) - np.asarray(fa.vel)).max()
    assert dx <= 1e-12 and dv <= 1e-8, (dx, dv)


def test_short_replay_matches_exact():
    """50 fast env steps stay within 1e-9 of exact on a case with a package (Carrier-v0)."""
    task, body, actions = _case("Carrier-v0__walker__hold.npz")
    a = misco_jax.replay(task, body, actions[:50], physics="exact")
    b = misco_jax.replay(task, body, actions[:50], physics="fast")
    for k in ("robot_pos", "obs", "package_pos"):
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-9, err_msg=k)
    np.testing.assert_allclose(b["reward"], a["reward"], rtol=0, atol=1e-9)


def test_reset_state_is_exacts():
    """Both physics start every episode from the same state, bit for bit (the reset is shared)."""
    body = sample_robot(np.random.default_rng(3))
    a = misco_jax.make("Carrier-v0", physics="exact")
    b = misco_jax.make("Carrier-v0", physics="fast")
    pa, pb = a.make_params(body), b.make_params(body)
    oa, sa = a.reset(jax.random.PRNGKey(0), pa)
    ob, sb = b.reset(jax.random.PRNGKey(0), pb)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(sa.sim.pos, sb.sim.pos)


def test_batch_size_and_nested_vmap_keep_bits():
    """A body's fast trajectory has the same bits alone, in a batch of 6 and in a nested 2 x 3 vmap
    (the custom_vmap rule merges the axes into one kernel batch)."""
    env = misco_jax.make("Walker-v0")
    bodies = [sample_robot(np.random.default_rng(s)) for s in range(6)]
    params = env.make_batch_params(bodies)

    def run(p):
        _, state = env.reset(jax.random.PRNGKey(0), p)

        def one(st, k):
            a = jax.random.uniform(k, (env.action_size,), minval=0.6, maxval=1.6, dtype=env.dtype)
            return env.step_no_reset(st, a, p)[1], None

        return jax.lax.scan(one, state, jax.random.split(jax.random.PRNGKey(1), 8))[0].sim.pos

    axes = env.batch_axes()
    flat = jax.jit(jax.vmap(run, in_axes=(axes,)))(params)
    grouped = params.replace(body=jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), params.body))
    nested = jax.jit(jax.vmap(jax.vmap(run, in_axes=(axes,)), in_axes=(axes,)))(grouped)
    np.testing.assert_array_equal(np.asarray(nested).reshape(flat.shape), flat)
    alone = jax.jit(run)(env.make_params(bodies[4]))
    np.testing.assert_array_equal(alone, flat[4])


def test_fast_replay_never_raises_on_random_bodies_and_actions():
    """Any valid body, any actions in [0.6, 1.6]: the fast replay runs and stays finite."""
    rng = np.random.default_rng(11)
    for _ in range(3):
        body = sample_robot(rng)
        n = int(np.isin(body, (3, 4)).sum())
        out = misco_jax.replay("Walker-v0", body, rng.uniform(0.6, 1.6, (40, n)), physics="fast")
        assert np.isfinite(out["robot_pos"]).all()


def test_physics_name_is_checked():
    with pytest.raises(ValueError, match="physics"):
        misco_jax.make("Walker-v0", physics="approximate")
