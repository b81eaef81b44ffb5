"""misco-jax: EvoGym-faithful soft-robot simulation, population PPO and MISCO co-design in JAX.

Importing the package, or any of its modules, changes no JAX setting and no environment variable and
starts no backend. The code that needs float64 (the simulator in float64, the normalisers, the pool,
the GP) enables it for itself (`misco_jax.sim.numerics.with_x64`); networks and optimisers stay
float32. Command lines set process-wide options with `misco_jax.runtime.configure(...)`."""

from misco_jax.envs.env import Env, EnvParams, EnvState, make
from misco_jax.envs.replay import replay
from misco_jax.envs.tasks import TASKS
from misco_jax.rl.controller import load_controller
from misco_jax.runtime import configure
from misco_jax.sim.scene import Capacity

__all__ = ["Env", "EnvParams", "EnvState", "make", "replay", "TASKS", "Capacity", "load_controller", "configure"]
__version__ = "0.1.0"
