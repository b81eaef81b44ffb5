"""misco_jax.bodies: the host validity check and the vectorised mask (numpy and jax) agree, one hash scheme."""

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.bodies import SHAPE, body_hash, codes, from_one_hot, is_valid, mutate, one_hot, sample_robot, valid_mask


def test_host_check_and_vectorised_masks_agree_on_10000_bodies():
    rng = np.random.default_rng(0)
    # uniform materials (about a third valid) and sparse bodies (many disconnected), plus edge cases
    bodies = np.concatenate(
        [
            rng.integers(0, 5, size=(5000,) + SHAPE),
            np.where(rng.uniform(size=(5000,) + SHAPE) < 0.6, 0, rng.integers(1, 5, size=(5000,) + SHAPE)),
            np.zeros((1,) + SHAPE, np.int64),
            np.full((1,) + SHAPE, 2),
        ]
    )
    host = np.array([is_valid(b) for b in bodies])
    assert 0.1 < host.mean() < 0.9
    np.testing.assert_array_equal(valid_mask(bodies), host)
    traced = jax.jit(valid_mask)(jnp.asarray(bodies, jnp.int32))
    assert isinstance(traced, jax.Array)
    np.testing.assert_array_equal(np.asarray(traced), host)
    assert valid_mask(np.zeros((0,) + SHAPE, np.int64)).shape == (0,)


def test_one_hash_scheme_and_samplers_give_valid_bodies():
    rng = np.random.default_rng(1)
    bodies = np.stack([sample_robot(rng) for _ in range(200)])
    assert valid_mask(bodies).all()
    c = codes(bodies)
    assert [body_hash(b) for b in bodies] == c.tolist()
    assert len(set(c.tolist())) == len({b.tobytes() for b in bodies})  # equal codes <=> equal bodies
    children = [mutate(b, rng) for b in bodies[:50]]
    assert all(ch is None or is_valid(ch) for ch in children)
    np.testing.assert_array_equal(from_one_hot(one_hot(bodies)), bodies)
    assert one_hot(bodies).shape == (200, 125) and one_hot(bodies, jnp.float64).dtype == jnp.float64
