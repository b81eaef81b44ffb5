"""Voxel bodies: materials, validity, hashing, EvoGym's random sampler, mutation and one-hot encoding.

The one home of these rules, at the bottom of the import graph (numpy and jax only): the simulator validates
user bodies with them and every design algorithm proposes, checks, hashes and encodes bodies through them."""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

# materials (EvoGym's codes); FIXED occurs only in world files
EMPTY, RIGID, SOFT, H_ACT, V_ACT, FIXED = 0, 1, 2, 3, 4, 5
ACTUATORS = (H_ACT, V_ACT)
NUM_MATERIALS = 5  # the materials a robot voxel can take, 0..4
SHAPE = (5, 5)  # the design space of MISCO and its baselines


# ------------------------------------------------------------------------------------------- validity
def is_connected(grid) -> bool:
    """EvoGym's is_connected: the non-empty cells form one 4-connected component (empty is not)."""
    grid = np.asarray(grid)
    cells = {(r, c) for r, c in zip(*np.nonzero(grid))}
    if not cells:
        return False
    stack = [min(cells)]
    seen = {stack[0]}
    while stack:
        r, c = stack.pop()
        for nb in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if nb in cells and nb not in seen:
                seen.add(nb)
                stack.append(nb)
    return len(seen) == len(cells)


def has_actuator(grid) -> bool:
    return bool(np.isin(np.asarray(grid), ACTUATORS).any())


def is_valid(body) -> bool:
    """EvoGym's rule for a robot, the host check: 4-connected non-empty voxels (at least one) and at least
    one actuator. `valid_mask` gives the same answers for a batch."""
    grid = np.asarray(body)
    return bool(np.any(grid != EMPTY)) and is_connected(grid) and has_actuator(grid)


def valid_mask(bodies):
    """`is_valid` of a batch (n, H, W), vectorised: numpy in, numpy out; a jax array (or a tracer) in, a jax
    array out (traceable, for masks inside compiled programs). A flood fill from the first filled voxel."""
    xp = jnp if isinstance(bodies, jax.Array) else np
    bodies = xp.asarray(bodies)
    n, h, w = bodies.shape
    if n == 0:
        return xp.zeros(0, bool)
    filled = bodies != EMPTY
    flat = filled.reshape(n, h * w)
    nonempty = flat.any(axis=1)
    seed = (xp.arange(h * w)[None, :] == xp.argmax(flat, axis=1)[:, None]) & nonempty[:, None]
    reach = seed.reshape(n, h, w)
    for _ in range(h * w):  # a path has fewer than H * W steps
        p = xp.pad(reach, ((0, 0), (1, 1), (1, 1)))
        grown = (reach | p[:, :-2, 1:-1] | p[:, 2:, 1:-1] | p[:, 1:-1, :-2] | p[:, 1:-1, 2:]) & filled
        if xp is np and np.array_equal(grown, reach):
            break
        reach = grown
    actuator = ((bodies == H_ACT) | (bodies == V_ACT)).reshape(n, -1).any(axis=1)
    return nonempty & actuator & (reach == filled).reshape(n, -1).all(axis=1)


# ------------------------------------------------------------------------------------------- hashing
def codes(bodies) -> np.ndarray:
    """Base-5 codes (n,) int64 of bodies (n, H, W) with H * W <= 27: equal codes <=> equal bodies."""
    bodies = np.asarray(bodies, np.int64)
    flat = bodies.reshape(bodies.shape[0], int(np.prod(bodies.shape[1:])))
    if flat.shape[1] > 27:  # 5^27 < 2^63
        raise ValueError(f"bodies of {flat.shape[1]} voxels do not fit a base-5 int64 code")
    return flat @ (NUM_MATERIALS ** np.arange(flat.shape[1] - 1, -1, -1, dtype=np.int64))


def body_hash(body) -> int:
    """The code of one body (`codes`): what the runs use to know a body was seen before."""
    return int(codes(np.asarray(body)[None])[0])


# ------------------------------------------------------------------------------------------- sampling
SAMPLER_WEIGHTS = (0.6, 0.2, 0.2, 0.2, 0.2)  # EvoGym's default (empty, rigid, soft, H-act, V-act)
MUTATION_PRIOR = np.array([0.6, 0.2, 0.2, 0.2, 0.2]) / 1.4  # EvoGym's mutate draws a new material from this


def sample_robot(
    rng: np.random.Generator, shape: Sequence[int] = SHAPE, weights=SAMPLER_WEIGHTS, max_tries: int = 100_000
) -> np.ndarray:
    """EvoGym's sample_robot rules: i.i.d. cells from `weights`, whole-grid rejection until the body is
    connected and has an actuator (docs/evogym.md#body-sampler). Uses a numpy Generator instead of Python's
    `random`."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (5,) or np.any(w < 0) or w[3] + w[4] <= 0 or w[1:].sum() <= 0:
        raise ValueError("weights must be 5 non-negative numbers with a non-zero actuator and non-empty weight")
    cum = np.cumsum(w / w.sum())
    for _ in range(max_tries):
        rho = rng.uniform(size=tuple(shape))
        grid = np.searchsorted(cum, rho, side="left").astype(np.int64)  # first index with rho <= cumsum
        grid = np.minimum(grid, 4)
        if is_connected(grid) and has_actuator(grid):
            return grid
    raise RuntimeError(f"sample_robot found no valid body in {max_tries} draws")


def draw_unique(
    draw, count: int, seen: set, *, max_tries: int = 100_000, exhausted: str = "raise", shape: Sequence[int] = SHAPE
) -> np.ndarray:
    """Up to `count` bodies from draw() (a valid body, or None for a failed draw) whose hashes are not in
    `seen`, in draw order; `seen` gains them. After `max_tries` draws it raises (exhausted="raise") or
    returns what it found ("stop"), so a crowded design space can never hang a run. Returns (n, H, W)."""
    out = []
    for _ in range(max_tries):
        if len(out) >= count:
            break
        body = draw()
        if body is None:
            continue
        body = np.asarray(body, np.int64)
        h = body_hash(body)
        if h not in seen:
            seen.add(h)
            out.append(body)
    if len(out) < count and exhausted == "raise":
        raise RuntimeError(
            f"found only {len(out)} of {count} new valid bodies in {max_tries} draws; the design space is exhausted"
        )
    return np.stack(out) if out else np.zeros((0,) + tuple(shape), np.int64)


def mutate(parent, rng: np.random.Generator, rate: float = 0.1, attempts: int = 50):
    """EvoGym's mutate: a valid child, or None after `attempts` rounds (mutations accumulate across rounds)."""
    child = np.array(parent, np.int64)
    for _ in range(attempts):
        hit = rng.uniform(size=child.shape) < rate
        child = np.where(hit, rng.choice(NUM_MATERIALS, size=child.shape, p=MUTATION_PRIOR), child)
        if is_connected(child) and has_actuator(child):
            return child
    return None


# ------------------------------------------------------------------------------------------- encoding
def one_hot(bodies, dtype=jnp.float32):
    """(..., H, W) int materials -> (..., H * W * 5): voxel v = W * row + col, then material 0..4 (the
    layout of the authors' MEC-VAE input and of GPyOpt's unzipped categorical space)."""
    bodies = jnp.asarray(bodies, jnp.int32)
    x = jax.nn.one_hot(bodies, NUM_MATERIALS, dtype=dtype)
    return x.reshape(bodies.shape[:-2] + (bodies.shape[-2] * bodies.shape[-1] * NUM_MATERIALS,))


def from_one_hot(onehot, shape: Sequence[int] = SHAPE):
    """The inverse of one_hot: (..., H * W * 5) -> (..., H, W) int32, the argmax per voxel."""
    onehot = jnp.asarray(onehot)
    blocks = onehot.reshape(onehot.shape[:-1] + tuple(shape) + (NUM_MATERIALS,))
    return jnp.argmax(blocks, axis=-1).astype(jnp.int32)
