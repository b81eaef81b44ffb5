"""Task-layer logic that needs no simulator: BidirectionalWalker-v0's goals
(docs/evogym.md#bidirectionalwalker-v0-goals)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from misco_jax.envs import tasks
from misco_jax.envs.tasks import GOAL_BUFFER, draw_goals
from misco_jax.sim.numerics import x64_scope


def _snap(x):
    com = jnp.array([x, 0.1])
    return tasks.Snapshot(com, com * 0, None, None, None, None, None, com / 0.1)


def _list(gs):
    """The whole drawn list, continuing the generator block by block as the walker would."""
    out = []
    while True:
        i = int(gs.k - gs.base)
        out.append(int(gs.buffer[i]))
        if bool(gs.closed) and int(gs.k) + 1 >= int(gs.length):
            return out
        gs = tasks._advance(gs)


def test_drawn_goals_follow_evogyms_generator_and_the_key():
    with x64_scope():
        for seed in range(20):
            goals = _list(draw_goals(jax.random.PRNGKey(seed)))
            assert all(20 <= g <= 49 for g in goals)
            walked = np.cumsum(np.abs(np.diff([35] + goals)))
            assert walked[-1] >= 100 and (len(goals) == 1 or walked[-2] < 100), goals
        a = _list(draw_goals(jax.random.PRNGKey(3)))
        assert a == _list(draw_goals(jax.random.PRNGKey(3)))
        assert a != _list(draw_goals(jax.random.PRNGKey(4)))


def test_a_list_longer_than_the_buffer_is_continued_not_cut():
    with x64_scope():
        gs = draw_goals(jax.random.PRNGKey(0))
        # a generator that has walked almost nothing by the buffer's last goal: the list goes on
        gs = gs.replace(k=jnp.int32(GOAL_BUFFER - 1), closed=jnp.array(False), dist=jnp.int32(0))
        nxt = tasks._advance(gs)
        assert int(nxt.base) == GOAL_BUFFER and int(nxt.k) == GOAL_BUFFER
        assert not np.array_equal(np.asarray(nxt.buffer), np.asarray(gs.buffer))
        assert 20 <= int(tasks._current_goal(nxt)) <= 49
        if bool(nxt.closed):
            assert int(nxt.length) > GOAL_BUFFER


def test_reward_consumes_every_goal_reached_and_ends_the_list():
    with x64_scope():
        gs = draw_goals(None, goals=[35, 35, 40])
        # COM from 3.45 to 3.52: goals 0 and 1 (x = 3.5) are reached in one step, goal 2 then scores
        r, done, gs2 = tasks._biwalk(_snap(3.45), _snap(3.52), gs)
        assert int(gs2.k) == 2 and not bool(done)
        g = 40 * 0.1
        assert float(r) == pytest.approx(abs(g - 3.45) - abs(g - 3.52), abs=1e-15)
        r, done, gs3 = tasks._biwalk(_snap(3.52), _snap(3.9), gs2)
        assert bool(done) and int(gs3.k) == 3
        assert float(r) == pytest.approx(abs(g - 3.52) - abs(g - 3.9) + 1.0, abs=1e-15)


def test_given_goals_are_checked():
    with pytest.raises(ValueError, match="goal"):
        draw_goals(None, goals=list(range(20, 20 + GOAL_BUFFER + 1)))
    with pytest.raises(ValueError, match="goal"):
        draw_goals(None, goals=[])
