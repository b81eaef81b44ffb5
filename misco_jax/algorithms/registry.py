"""Every `--algo` name and the module that implements it, imported only when the algorithm is used."""

from __future__ import annotations

import dataclasses
import importlib

from misco_jax.algorithms.misco import ALGOS as MISCO_ALGOS

# name -> module defining `Config` (a LoopConfig dataclass) and `Algorithm` (a base.Algorithm subclass)
BASELINES = {
    "ga": "misco_jax.algorithms.ga",
    "bo": "misco_jax.algorithms.bo",
    "cppn-neat": "misco_jax.algorithms.cppn_neat",
    "robogan": "misco_jax.algorithms.robogan",
    "morphvae": "misco_jax.algorithms.morphvae",
}
ALGORITHMS = tuple(sorted(MISCO_ALGOS)) + tuple(BASELINES)


def _module(name: str):
    if name in MISCO_ALGOS:
        return importlib.import_module("misco_jax.algorithms.misco")
    if name not in BASELINES:
        raise ValueError(f"unknown algo {name!r}; choose from {', '.join(ALGORITHMS)}")
    return importlib.import_module(BASELINES[name])


def config_class(name: str):
    mod = _module(name)
    return mod.MiscoConfig if name in MISCO_ALGOS else mod.Config


def make_config(name: str, **fields):
    """The algorithm's config from common and specific fields; fields it does not have are dropped, so one
    preset serves every algorithm (e.g. MISCO's VAE schedule is ignored by GA)."""
    cls = config_class(name)
    known = {f.name for f in dataclasses.fields(cls)}
    return cls(algo=name, **{k: v for k, v in fields.items() if k in known})


def make_algorithm(config):
    mod = _module(config.algo)
    return mod.MiscoAlgorithm(config) if config.algo in MISCO_ALGOS else mod.Algorithm(config)
