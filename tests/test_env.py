"""The functional env API: vmap over bodies, no recompiles, masks, auto-reset, bad actions."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.bodies import sample_robot
from misco_jax.sim.scene import Capacity

TASK = "Carrier-v0"  # has a box, so moving objects beyond the robot are exercised too


@pytest.fixture(scope="module")
def env():
    return misco_jax.make(TASK)


@pytest.fixture(scope="module")
def bodies():
    rng = np.random.default_rng(7)
    return [sample_robot(rng) for _ in range(25)]


def _rollout_fn(env, steps, seed=0):
    """An open-loop rollout with fixed pseudo-random actions: params -> (final positions, return)."""

    def run(params):
        key = jax.random.PRNGKey(seed)
        obs, state = env.reset(key, params)

        def one(carry, k):
            state, total = carry
            a = jax.random.uniform(k, (env.action_size,), minval=0.6, maxval=1.6, dtype=env.dtype)
            _, state, r, _, _ = env.step_no_reset(state, a, params)
            return (state, total + r), None

        (state, total), _ = jax.lax.scan(one, (state, 0.0), jax.random.split(key, steps))
        return state.sim.pos, total

    return run


_JITTED = {}


def _rollout(env, params, steps, seed=0, batched=False):
    """Jitted open-loop rollout with fixed pseudo-random actions; returns final positions and rewards.
    One jitted function per (env, steps, seed, batched), so a new body reuses the compiled program."""
    key = (id(env), steps, seed, batched)
    if key not in _JITTED:
        run = _rollout_fn(env, steps, seed)
        _JITTED[key] = (env, jax.jit(jax.vmap(run, in_axes=(env.batch_axes(),)) if batched else run))
    return _JITTED[key][1](params)


def test_vmap_equals_one_at_a_time(env, bodies):
    pos_b, ret_b = _rollout(env, env.make_batch_params(bodies), 50, batched=True)
    for i, body in enumerate(bodies):
        pos, ret = _rollout(env, env.make_params(body), 50)
        np.testing.assert_allclose(pos_b[i], pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ret_b[i], ret, rtol=0, atol=1e-9)


def test_contact_chunks_change_speed_not_results(bodies):
    """In exact physics, the narrow phase runs in chunks of `Capacity.pairs / 2` leaf visits (in EvoGym's walk order)
    and `contacts` hits until every visit and hit is done, each selection pass sorting `visits` of
    them: passes of 6 visits in chunks of 2 and 1 hit (several passes and chunks in nearly every
    substep, each hit its own) and the default (one pass of one 16-visit chunk) give the same bits,
    also under a nested vmap (the population x envs layout of PPO), where the loop runs until the
    busiest env of both axes is done."""
    env = misco_jax.make(TASK, physics="exact")
    params = env.make_batch_params(bodies[:8])
    want = _rollout(env, params, 10, batched=True)
    other = misco_jax.make(TASK, capacity=Capacity(pairs=4, contacts=1, visits=6), physics="exact")
    for got, ref in zip(_rollout(other, other.make_batch_params(bodies[:8]), 10, batched=True), want):
        np.testing.assert_array_equal(got, ref)
    axes = env.batch_axes()
    grouped = jax.tree.map(
        lambda ax, sub: sub if ax is None else jax.tree.map(lambda x: x.reshape((2, 4) + x.shape[1:]), sub),
        axes,
        params,
        is_leaf=lambda x: x is None,
    )
    nested = jax.jit(jax.vmap(jax.vmap(_rollout_fn(env, 10), in_axes=(axes,)), in_axes=(axes,)))
    for got, ref in zip(nested(grouped), want):
        np.testing.assert_array_equal(np.asarray(got).reshape(ref.shape), ref)


def test_new_body_does_not_recompile(env, bodies):
    # named as the method it wraps, so its program is the tests' above (one compile for the file)
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step_no_reset(state, action, params):
        return env.step_no_reset(state, action, params)

    chex.clear_trace_counter()
    for body in bodies[:4]:
        params = env.make_params(body)
        _, state = env.reset(jax.random.PRNGKey(0), params)
        step_no_reset(state, jnp.ones(env.action_size, env.dtype), params)


def test_new_batch_of_bodies_does_not_recompile(env, bodies):
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, env.batch_axes()))
    reset = jax.vmap(env.reset, in_axes=(0, env.batch_axes()))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(keys, params):
        _, state = reset(keys, params)
        return vstep(keys, state, jnp.ones((keys.shape[0], env.action_size)), params)[2]

    chex.clear_trace_counter()
    keys = jax.random.split(jax.random.PRNGKey(1), 5)
    for group in (bodies[:5], bodies[5:10], bodies[10:15]):
        run(keys, env.make_batch_params(group))


def test_observation_and_action_masks(env, bodies):
    params = env.make_params(bodies[0])
    obs, _ = env.reset(jax.random.PRNGKey(0), params)
    mask = np.asarray(env.obs_mask(params))
    n = int(params.body.n_robot_points)
    assert obs.shape == (env.obs_size,) and mask.sum() == 6 + 2 * n
    assert np.all(np.asarray(obs)[~mask] == 0.0)  # padded slots are inert
    assert int(np.asarray(env.action_mask(params)).sum()) == int(np.isin(bodies[0], (3, 4)).sum())


def test_padded_action_slots_have_no_effect(env, bodies):
    params = env.make_params(bodies[1])
    _, state = env.reset(jax.random.PRNGKey(0), params)
    mask = env.action_mask(params)
    a = jnp.where(mask, 1.3, 1.0).astype(env.dtype)  # not weakly typed: the same program as the tests below
    b = jnp.where(mask, 1.3, 0.2).astype(env.dtype)
    step = jax.jit(env.step_no_reset)
    np.testing.assert_array_equal(step(state, a, params)[1].sim.pos, step(state, b, params)[1].sim.pos)


def test_nonfinite_actions_never_make_nan_state(env, bodies):
    params = env.make_params(bodies[2])
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step_no_reset)
    for bad in (jnp.nan, jnp.inf, -jnp.inf):
        action = jnp.full(env.action_size, bad, env.dtype)
        obs, new, reward, terminated, info = step(state, action, params)
        assert bool(info["nonfinite_action"])
        assert np.all(np.isfinite(np.asarray(new.sim.pos))) and np.all(np.isfinite(np.asarray(obs)))
        assert np.isfinite(float(reward))
    nan_step = step(state, jnp.full(env.action_size, jnp.nan, env.dtype), params)[1].sim.pos
    neutral = step(state, jnp.ones(env.action_size, env.dtype), params)[1].sim.pos
    np.testing.assert_array_equal(nan_step, neutral)  # NaN is documented to act as 1.0


def test_wrong_action_length_is_refused(env, bodies):
    params = env.make_params(bodies[0])
    n = int(params.body.n_actuators)
    with pytest.raises(ValueError, match=f"length {n}"):
        env.pad_action(np.ones(n + 1), params)
    with pytest.raises(ValueError, match="shape"):
        misco_jax.replay(TASK, bodies[0], np.ones((3, n + 2)))
    # step and step_no_reset name action_size, eagerly and under jit/vmap (the shape is static)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=f"action_size.*{env.action_size}"):
        env.step(jax.random.PRNGKey(1), state, np.ones(n), params)
    with pytest.raises(ValueError, match="action_size"):
        jax.jit(env.step_no_reset)(state, np.ones((2, env.action_size)), params)


def test_auto_reset_keeps_terminated_and_truncated_apart():
    env = misco_jax.make("Jumper-v0")  # no terminal condition: only the 500-step limit ends it
    params = env.make_params([[3, 3], [3, 3]])
    obs0, state = env.reset(jax.random.PRNGKey(0), params)
    state = state.replace(step=jnp.int32(env.max_steps - 1))
    obs, new, reward, terminated, truncated, info = jax.jit(env.step)(
        jax.random.PRNGKey(1), state, jnp.ones(env.action_size), params
    )
    assert bool(truncated) and not bool(terminated)
    assert int(new.step) == 0
    np.testing.assert_array_equal(obs, obs0)  # a fresh episode's first observation
    assert not np.array_equal(np.asarray(info["final_observation"]), np.asarray(obs0))


def test_unknown_task_and_bad_precision_are_refused():
    with pytest.raises(ValueError, match="valid tasks"):
        misco_jax.make("Walker-v9")
    with pytest.raises(ValueError, match="precision"):
        misco_jax.make("Walker-v0", precision="float16")


def test_float32_mode_runs_and_stays_close_briefly():
    body = [[3, 3, 3], [3, 3, 3]]
    acts = np.full((20, 6), 1.3)
    a = misco_jax.replay("Walker-v0", body, acts)
    b = misco_jax.replay("Walker-v0", body, acts, precision="float32")
    assert b["robot_pos"].dtype == np.float32
    assert np.isfinite(b["robot_pos"]).all()
    assert np.abs(a["robot_pos"] - b["robot_pos"]).max() < 0.1  # float32 drifts (README: measured parity)


def test_typed_keys_act_like_legacy_keys(env, bodies):
    """reset and step take a typed key (jax.random.key) and give the legacy key's results; the state holds
    plain uint32 key data either way (so a jnp.where over states, or a checkpoint, sees one kind)."""
    params = env.make_params(bodies[0])
    a_obs, a_state = env.reset(jax.random.key(7), params)
    b_obs, b_state = env.reset(jax.random.PRNGKey(7), params)
    np.testing.assert_array_equal(a_obs, b_obs)
    for x, y in zip(jax.tree.leaves(a_state), jax.tree.leaves(b_state)):
        assert not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
        np.testing.assert_array_equal(x, y)
    step = jax.jit(env.step)
    action = np.full(env.action_size, 1.3)
    out_a = step(jax.random.key(8), a_state, action, params)
    out_b = step(jax.random.PRNGKey(8), b_state, action, params)
    for x, y in zip(jax.tree.leaves(out_a), jax.tree.leaves(out_b)):
        np.testing.assert_array_equal(x, y)
