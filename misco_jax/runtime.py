"""Process-wide JAX settings for command lines: nothing here runs at import.

`import misco_jax` changes no JAX setting and no environment variable. The command lines
(`experiments.*`, `benchmarks/*`) call `configure(...)` first thing, before any JAX computation, for
what only a whole process can choose: the persistent compilation cache, the number of XLA host
devices, and XLA-CPU's YNNPACK fusions (off: on the simulator's and PPO's small batched reductions they
were slower than XLA's own kernels, about +15 % sim and +39 % population PPO on the 2-core CPU; see
DEVELOPERS.md, "Simulator speed on XLA-CPU"). Float64 is not one of them: the code that needs it enables
it itself (`misco_jax.sim.numerics.with_x64`); `x64=True` is for the command lines' own host code."""

from __future__ import annotations

import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def _jaxlib_at_least(major: int, minor: int) -> bool:
    from importlib import metadata

    try:
        parts = metadata.version("jaxlib").split(".")[:2]
        return (int(parts[0]), int(parts[1])) >= (major, minor)
    except Exception:  # not installed as a distribution, or an odd version string
        return False


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask on Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _add_xla_flag(name: str, flag: str) -> None:
    """Append `flag` to XLA_FLAGS unless XLA_FLAGS already sets `name` (the user's choice wins)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if name not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()


def configure(
    *,
    compilation_cache: str | None = None,
    min_compile_secs: float = 0.0,
    host_devices: int | None = None,
    ynn_fusions: bool = False,
    x64: bool | None = None,
) -> None:
    """Set this process's JAX options; call it before JAX computes anything (XLA reads its flags once).

    compilation_cache: a folder for JAX's persistent compilation cache, which stores the programs that
    took at least `min_compile_secs` to compile. The default 0 stores every one, the small ones too: a
    MISCO run's process builds a few hundred programs of a few tens of ms each (host-side array
    construction, padding, model pieces), about 7 s of a warm `--preset tiny` run (36 -> 29 s on the
    2-core EPYC), at about 10 KB each on disk. host_devices: split the CPU into that many XLA host
    devices (how one process uses several cores). ynn_fusions: keep XLA-CPU's YNNPACK fusions (off by
    default; the flag is only set on jaxlib >= 0.10, since older XLA builds abort on unknown flags).
    x64: set `jax_enable_x64` for the whole process (None leaves it). The library does not need it; the
    command lines turn it on so that their own host code (numpy float64 arrays passed to jitted
    programs, checkpoints restored from float64 templates) keeps float64 without a scope at each call."""
    if host_devices is not None:
        if int(host_devices) < 1:
            raise ValueError(f"host_devices must be >= 1, got {host_devices}")
        _add_xla_flag(
            "xla_force_host_platform_device_count", f"--xla_force_host_platform_device_count={int(host_devices)}"
        )
    if not ynn_fusions and _jaxlib_at_least(0, 10):
        _add_xla_flag("xla_cpu_experimental_ynn_fusion_type", YNN_FLAG)
    if x64 is not None:
        import jax

        jax.config.update("jax_enable_x64", bool(x64))
    if compilation_cache is not None:
        import jax

        jax.config.update("jax_compilation_cache_dir", compilation_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))


def configure_command_line() -> None:
    """What the command lines (`python -m experiments.run`, `.sweep`, `.train`) set first thing: the
    persistent compilation cache (MISCO_JAX_CACHE, default ~/.cache/misco_jax/jax), one XLA host device
    per CPU core this process may use (PPO populations are split over them, so one process uses every
    core; XLA_FLAGS set by the user wins), float64 for their own host code, and YNNPACK fusions off."""
    cache = os.environ.get("MISCO_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "misco_jax", "jax"))
    configure(compilation_cache=cache, host_devices=available_cores(), x64=True)
