"""Shared stand-ins for the tests (one home): the fake PPO evaluator and the tiniest PPO settings."""

import numpy as np

from misco_jax.algorithms.base import Evaluation
from misco_jax.rl.config import PPOConfig

# one update of 2 envs x 8 steps, no evaluation point: the smallest PPO the algorithms accept
TINY_PPO = PPOConfig(num_envs=2, num_steps=8, num_minibatches=2, update_epochs=1, num_updates=1, eval_interval=100)


def evaluator(score):
    """An `evaluate` for run_generation that scores each body with `score(body)` instead of PPO (the
    loop's own logic is what these tests check)."""

    def evaluate(task, bodies, ppo, ppo_seed, mesh=None, progress=None):
        fitness = np.array([float(score(np.asarray(b))) for b in bodies])
        return Evaluation(fitness, np.zeros(len(bodies), bool), lambda i: None)

    return evaluate


# fitness = the body's actuator count
fake_evaluate = evaluator(lambda b: np.isin(b, (3, 4)).sum())


def refused(main, args, capsys):
    """(exit code, stderr) of a command line's `main(args)` run in this process, for its refusals: a
    parser error exits with 2, a run error returns 2. main() configures nothing in the caller's process."""
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err
