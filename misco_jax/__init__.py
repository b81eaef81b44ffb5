"""misco-jax: EvoGym-faithful soft-robot simulation, population PPO and MISCO co-design in JAX.

Importing the package (1) enables JAX's float64 support (`jax_enable_x64`), which the simulator needs
for EvoGym parity (networks and optimiser state stay float32 explicitly), and (2) unless XLA_FLAGS
already names it, adds `--xla_cpu_experimental_ynn_fusion_type=` (no YNNPACK fusions): on the small
batched reductions of the simulator and PPO, XLA's YNNPACK kernels were slower than its own (measured
in development on the 2-core CPU: about +15 % sim, +39 % population PPO; see DEVELOPERS.md,
"Simulator speed on XLA-CPU"). Set MISCO_JAX_KEEP_XLA_FLAGS=1 to leave XLA_FLAGS alone entirely.

It no longer caps XLA's CPU instruction set: the simulator's arithmetic gives EvoGym's bits with or
without fused multiply-adds (`misco_jax.sim.numerics`)."""
import os
import sys


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # private API moved: assume not started
        return False


def _jaxlib_at_least(major: int, minor: int) -> bool:
    from importlib import metadata
    try:
        parts = metadata.version("jaxlib").split(".")[:2]
        return (int(parts[0]), int(parts[1])) >= (major, minor)
    except Exception:  # not installed as a distribution, or an odd version string
        return False


def _add_xla_flag(flag: str) -> None:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


if (os.environ.get("MISCO_JAX_KEEP_XLA_FLAGS", "0") != "1"
        and "xla_cpu_experimental_ynn_fusion_type" not in os.environ.get("XLA_FLAGS", "")
        and not _backend_started() and _jaxlib_at_least(0, 10)):  # older XLA builds abort on unknown flags
    _add_xla_flag("--xla_cpu_experimental_ynn_fusion_type=")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from misco_jax.envs.env import Env, EnvParams, EnvState, make  # noqa: E402
from misco_jax.envs.replay import replay  # noqa: E402
from misco_jax.envs.tasks import TASKS  # noqa: E402
from misco_jax.rl.controller import load_controller  # noqa: E402
from misco_jax.sim.scene import Capacity  # noqa: E402

__all__ = ["Env", "EnvParams", "EnvState", "make", "replay", "TASKS", "Capacity", "load_controller"]
__version__ = "0.1.0"
