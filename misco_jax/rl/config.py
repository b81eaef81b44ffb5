"""PPO settings: static shapes in `PPOConfig`, numeric hyperparameters as data in `PPOHyperparams`."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.sim import PHYSICS
from misco_jax.sim.numerics import with_x64

PROTOCOLS = ("max_eval", "final")


@struct.dataclass
class PPOHyperparams:
    """Every numeric PPO setting, as arrays: changing one never recompiles, and a sweep can vmap them.

    Defaults are MISCO's / EvoGym v1's PPO (ikostrikov's a2c-ppo-acktr at 41332b7) as coded."""

    learning_rate: float = 2.5e-4
    # The learning rate decays linearly to 0 over this many updates, whatever the run length:
    # EvoGym v1 derives it from a nominal 1e7 env steps / (128 * 4), so over 1,001 updates it stays ~constant.
    lr_decay_updates: float = 19531.0
    adam_eps: float = 1e-5
    clip_eps: float = 0.1
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    gamma: float = 0.99
    gae_lambda: float = 0.95
    max_grad_norm: float = 0.5
    obs_clip: float = 10.0
    reward_clip: float = 10.0
    norm_eps: float = 1e-8
    # 0: time-limit ends count as terminal (as coded). 1: bootstrap from the critic's value of the
    # last observation of a truncated episode.
    bootstrap_truncation: float = 0.0

    def validate(self) -> "PPOHyperparams":
        checks = {
            "learning_rate": lambda v: v > 0,
            "lr_decay_updates": lambda v: v > 0,
            "adam_eps": lambda v: v > 0,
            "clip_eps": lambda v: v > 0,
            "value_coef": lambda v: v >= 0,
            "entropy_coef": lambda v: v >= 0,
            "gamma": lambda v: 0 < v <= 1,
            "gae_lambda": lambda v: 0 <= v <= 1,
            "max_grad_norm": lambda v: v > 0,
            "obs_clip": lambda v: v > 0,
            "reward_clip": lambda v: v > 0,
            "norm_eps": lambda v: v > 0,
            "bootstrap_truncation": lambda v: v in (0.0, 1.0),
        }
        for field, ok in checks.items():
            values = np.asarray(getattr(self, field), dtype=np.float64).ravel()
            if values.size == 0 or not np.all(np.isfinite(values)) or not all(ok(float(v)) for v in values):
                raise ValueError(f"PPO hyperparameter {field}={getattr(self, field)!r} is out of range")
        return self

    @with_x64
    def as_arrays(self, population: int) -> "PPOHyperparams":
        """Each field as a float64 array of shape (population,): scalars are broadcast, (population,) kept."""
        out = {}
        for f in dataclasses.fields(self):
            v = np.asarray(getattr(self, f.name), dtype=np.float64)
            if v.ndim == 0:
                v = np.full(population, float(v))
            if v.shape != (population,):
                raise ValueError(
                    f"PPO hyperparameter {f.name} must be a scalar or have shape ({population},), got {v.shape}"
                )
            out[f.name] = jnp.asarray(v)
        return PPOHyperparams(**out)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Shapes and schedule of one PPO run (static: a change compiles a new program).

    One update collects `num_envs * num_steps` transitions per body, then runs `update_epochs` epochs of
    `num_minibatches` gradient steps. Deterministic evaluations run after update j whenever
    j % eval_interval == 0 and at least two training episodes have ended (as MISCO does), and once more
    after the last update if that is not an evaluation point, so that short runs have a fitness too."""

    num_envs: int = 4
    num_steps: int = 128
    num_minibatches: int = 4
    update_epochs: int = 4
    num_updates: int = 1001
    eval_interval: int = 50
    protocol: str = "max_eval"
    final_episodes: int = 1  # episodes averaged by the `final` protocol
    hidden_sizes: tuple = (64, 64)
    block_updates: int = 10  # most updates per compiled call (the host reports progress between calls)
    hyper: PPOHyperparams = dataclasses.field(default_factory=PPOHyperparams)
    physics: str = "fast"  # the simulator the controllers train in: "fast", or "exact" (EvoGym's bits)

    def __post_init__(self):
        for name in (
            "num_envs",
            "num_steps",
            "num_minibatches",
            "update_epochs",
            "num_updates",
            "eval_interval",
            "final_episodes",
            "block_updates",
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"PPOConfig.{name} must be a positive integer, got {value!r}")
        batch = self.num_envs * self.num_steps
        if batch % self.num_minibatches:
            raise ValueError(
                f"PPOConfig.num_minibatches={self.num_minibatches} does not divide the rollout of "
                f"num_envs * num_steps = {batch} transitions"
            )
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"PPOConfig.protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.physics not in PHYSICS:
            raise ValueError(f"PPOConfig.physics must be one of {PHYSICS}, got {self.physics!r}")
        sizes = tuple(self.hidden_sizes)
        if not sizes or any(not isinstance(h, (int, np.integer)) or h <= 0 for h in sizes):
            raise ValueError(f"PPOConfig.hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in sizes))
        if not isinstance(self.hyper, PPOHyperparams):
            raise ValueError("PPOConfig.hyper must be a PPOHyperparams")
        self.hyper.validate()

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def env_steps(self) -> int:
        """Training env steps per body."""
        return self.num_updates * self.batch_size

    def blocks(self) -> list[tuple[int, int, bool]]:
        """The host schedule: (first update, updates in block, evaluate after it) per compiled call.

        Blocks end at evaluation points, so evaluations run outside the vmapped update loop."""
        out, j = [], 0
        while j < self.num_updates:
            nxt = (j // self.eval_interval + 1) * self.eval_interval if j % self.eval_interval else j
            end = min(nxt, self.num_updates - 1, j + self.block_updates - 1)  # last update of this block
            out.append((j, end - j + 1, end % self.eval_interval == 0))
            j = end + 1
        return out

    @property
    def block_length(self) -> int:
        """Scan length of one compiled block (blocks are padded to it with inactive updates)."""
        return max(n for _, n, _ in self.blocks())


def lr_at(hyper: PPOHyperparams, update) -> jnp.ndarray:
    """EvoGym v1's linear decay: lr0 * (1 - update / lr_decay_updates), set before each update."""
    return hyper.learning_rate * jnp.maximum(1.0 - update / hyper.lr_decay_updates, 0.0)
