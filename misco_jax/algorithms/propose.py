"""Proposing a generation: draws from a model until enough valid, unique bodies, with a bounded fallback."""

from __future__ import annotations

import numpy as np

from misco_jax.bodies import SHAPE, body_hash, draw_unique, is_valid, sample_robot


def propose(
    draw, count: int, rng: np.random.Generator, *, max_draws: int = 400, seen=None, shape=SHAPE
) -> tuple[np.ndarray, dict]:
    """Up to `count` valid bodies, unique among themselves (and not in `seen`, if given).

    draw(i) returns the i-th batch of candidate bodies (B, H, W) from the model. Batches are drawn
    while fewer than `count` are accepted and fewer than `max_draws` candidates have been drawn (MISCO:
    400, i.e. 16 batches of 25). Any shortfall is filled with EvoGym's random sampler (also valid and
    unique), so a collapsed model can never hang the loop. Returns (bodies (count, H, W), stats)."""
    accepted, hashes = [], set() if seen is None else set(seen)
    drawn, i = 0, 0
    while len(accepted) < count and drawn < max_draws:
        batch = np.asarray(draw(i))
        i += 1
        for body in batch:
            drawn += 1
            h = body_hash(body)
            if h not in hashes and is_valid(body):
                hashes.add(h)
                accepted.append(np.asarray(body, np.int64))
                if len(accepted) == count:
                    break
            if drawn >= max_draws:
                break
    from_model = len(accepted)
    # EvoGym's random sampler fills the shortfall (valid and unique too)
    accepted.extend(draw_unique(lambda: sample_robot(rng, shape), count - from_model, hashes, shape=shape))
    stats = {
        "drawn": drawn,
        "from_model": from_model,
        "from_random": count - from_model,
        "accepted_fraction": from_model / max(drawn, 1),
    }
    return np.stack(accepted), stats
