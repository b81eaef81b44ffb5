"""Trained controllers as portable files: a documented npz layout and a numpy-only callable.

Layout (format "misco-jax-controller-v1"), all float32 unless noted, unpadded and in EvoGym's order:
  format (str), task (str), body (H, W) int64
  obs_mean, obs_var (d,) float64   VecNormalize statistics; obs_clip, obs_eps () float64
  actor_w{i} (in, out), actor_b{i} (out,)   for i < n_layers: tanh hidden layers
  mean_w (h, n_act), mean_b (n_act,), log_std (n_act,)   Gaussian head; the controller acts with its mean
  critic_w{i}, critic_b{i}, value_w (h, 1), value_b (1,)   the critic, for completeness
  n_layers () int64
with d = EvoGym's observation size and n_act its action size (the body's actuator count).
Acting: x = clip((obs - obs_mean) / sqrt(obs_var + obs_eps), -obs_clip, obs_clip) as float32, the tanh
layers, a = x @ mean_w + mean_b, and the EvoGym action clip(a + 1, 0.6, 1.6)."""

from __future__ import annotations

import io
import os

import numpy as np

from misco_jax.envs.env import ACTION_HIGH, ACTION_LOW
from misco_jax.io import atomic_write_bytes
from misco_jax.rl.networks import mlp_forward
from misco_jax.sim.numerics import with_x64

FORMAT = "misco-jax-controller-v1"


def export_controller(env, env_params, controller, body, *, obs_clip=10.0, obs_eps=1e-8) -> dict:
    """The npz arrays for one member: padded rows and columns dropped, EvoGym's order kept.

    env_params and controller are one member's (no population axis)."""
    obs_index = np.flatnonzero(np.asarray(env.obs_mask(env_params)))
    n_act = int(env_params.body.n_actuators)
    p = controller.params
    out = {
        "format": np.asarray(FORMAT),
        "task": np.asarray(env.task_name),
        "body": np.asarray(body, dtype=np.int64),
        "obs_mean": np.asarray(controller.obs_rms.mean, np.float64)[obs_index],
        "obs_var": np.asarray(controller.obs_rms.var, np.float64)[obs_index],
        "obs_clip": np.float64(obs_clip),
        "obs_eps": np.float64(obs_eps),
        "n_layers": np.int64(len(p["actor"])),
    }
    for trunk in ("actor", "critic"):
        for i, layer in enumerate(p[trunk]):
            w = np.asarray(layer["w"], np.float32)
            out[f"{trunk}_w{i}"] = w[obs_index] if i == 0 else w
            out[f"{trunk}_b{i}"] = np.asarray(layer["b"], np.float32)
    out["mean_w"] = np.asarray(p["mean"]["w"], np.float32)[:, :n_act]
    out["mean_b"] = np.asarray(p["mean"]["b"], np.float32)[:n_act]
    out["log_std"] = np.asarray(p["log_std"], np.float32)[:n_act]
    out["value_w"] = np.asarray(p["value"]["w"], np.float32)
    out["value_b"] = np.asarray(p["value"]["b"], np.float32)
    return out


def save_controller(path, arrays: dict) -> None:
    """Write the npz atomically (a temporary file in the same folder, then a rename)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


class LoadedController:
    """A plain callable: EvoGym observation (d,) -> EvoGym action (n_act,) in [0.6, 1.6]. numpy only."""

    def __init__(self, arrays: dict, path: str = "<memory>"):
        self.path = path
        self.task = str(arrays["task"])
        self.body = np.asarray(arrays["body"])
        self.obs_mean = np.asarray(arrays["obs_mean"], np.float64)
        self.obs_var = np.asarray(arrays["obs_var"], np.float64)
        self.obs_clip, self.obs_eps = float(arrays["obs_clip"]), float(arrays["obs_eps"])
        n = int(arrays["n_layers"])
        self.layers = [(np.asarray(arrays[f"actor_w{i}"]), np.asarray(arrays[f"actor_b{i}"])) for i in range(n)]
        self.critic = [(np.asarray(arrays[f"critic_w{i}"]), np.asarray(arrays[f"critic_b{i}"])) for i in range(n)]
        self.mean_w, self.mean_b = np.asarray(arrays["mean_w"]), np.asarray(arrays["mean_b"])
        self.value_w, self.value_b = np.asarray(arrays["value_w"]), np.asarray(arrays["value_b"])
        self.log_std = np.asarray(arrays["log_std"])
        self.obs_size, self.action_size = self.obs_mean.shape[0], self.mean_b.shape[0]
        if self.layers[0][0].shape[0] != self.obs_size:
            raise ValueError(f"{path}: actor_w0 has {self.layers[0][0].shape[0]} rows, obs_mean {self.obs_size}")

    def _normalised(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.obs_size,):
            raise ValueError(
                f"observation must have shape ({self.obs_size},) for this {self.task} controller, got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains NaN or inf")
        x = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.obs_eps), -self.obs_clip, self.obs_clip)
        return x.astype(np.float32)

    def policy_mean(self, obs) -> np.ndarray:
        """The raw Gaussian mean (before EvoGym's +1 and clip)."""
        return mlp_forward(self.layers, self.mean_w, self.mean_b, self._normalised(obs), np)

    def value(self, obs) -> float:
        return float(mlp_forward(self.critic, self.value_w, self.value_b, self._normalised(obs), np)[0])

    def __call__(self, obs) -> np.ndarray:
        return np.clip(self.policy_mean(obs).astype(np.float64) + 1.0, ACTION_LOW, ACTION_HIGH)

    def padded_actor(self, obs_mask, action_size: int) -> dict:
        """The actor as arrays padded to an env's fixed observation and action sizes, for `actor_action`.

        obs_mask (the env's padded observation mask for this body) places the EvoGym-ordered entries;
        padded observation slots get zero weights and padded actions the rest length 1.0."""
        obs_index = np.flatnonzero(np.asarray(obs_mask))
        if obs_index.shape[0] != self.obs_size:
            raise ValueError(
                f"the observation mask selects {obs_index.shape[0]} entries, this controller expects {self.obs_size}"
            )
        size = np.asarray(obs_mask).shape[0]
        mean, var = np.zeros(size), np.ones(size)
        mean[obs_index], var[obs_index] = self.obs_mean, self.obs_var
        w0 = np.zeros((size, self.layers[0][0].shape[1]), np.float32)
        w0[obs_index] = self.layers[0][0]
        mean_w = np.zeros((self.mean_w.shape[0], action_size), np.float32)
        mean_w[:, : self.action_size] = self.mean_w
        mean_b = np.zeros(action_size, np.float32)
        mean_b[: self.action_size] = self.mean_b
        return {
            "obs_mean": mean,
            "obs_scale": np.sqrt(var + self.obs_eps),
            "obs_clip": np.float64(self.obs_clip),
            "layers": [(w0, self.layers[0][1])] + list(self.layers[1:]),
            "mean_w": mean_w,
            "mean_b": mean_b,
            "action_live": np.arange(action_size) < self.action_size,
        }


@with_x64
def actor_action(actor: dict, obs):
    """The deterministic EvoGym action of a `LoadedController.padded_actor` for a padded observation, in
    jax.numpy (jittable, vmappable). Same arithmetic as the numpy callable, up to XLA's float32 rounding."""
    import jax.numpy as jnp

    x = jnp.clip((obs - actor["obs_mean"]) / actor["obs_scale"], -actor["obs_clip"], actor["obs_clip"])
    mean = mlp_forward(actor["layers"], actor["mean_w"], actor["mean_b"], x.astype(jnp.float32))
    a = jnp.clip(mean.astype(obs.dtype) + 1.0, ACTION_LOW, ACTION_HIGH)
    return jnp.where(actor["action_live"], a, 1.0)


def load_controller(path) -> LoadedController:
    """Load a controller saved by `save_controller` (e.g. by `python -m experiments.train`)."""
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable controller file ({e})") from e
    if str(arrays.get("format", "")) != FORMAT:
        raise ValueError(f"{path}: not a misco-jax controller (format {arrays.get('format')!r}, expected {FORMAT!r})")
    missing = [k for k in ("obs_mean", "obs_var", "n_layers", "mean_w", "mean_b", "log_std") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: controller file lacks {missing}")
    return LoadedController(arrays, path)


@with_x64
def closed_loop_returns(env, env_params, controllers, reset_keys, max_steps: int | None = None) -> np.ndarray:
    """One deterministic episode per member, driven on the host by the exported numpy controllers.

    env_params is a population (env.make_batch_params), controllers a list of LoadedController (one per
    member), reset_keys (B, 2). This is the return the saved file itself earns in misco-jax, which is
    what the same file should earn in EvoGym; the in-graph evaluation during training runs the same
    network through XLA, whose float32 rounding differs slightly, and long contact-rich episodes can
    amplify that."""
    import jax

    axes = env.batch_axes()
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, axes)))
    step = jax.jit(jax.vmap(env.step_no_reset, in_axes=(0, 0, axes)))
    masks = np.asarray(jax.vmap(env.obs_mask, in_axes=(axes,))(env_params))
    n_act = np.asarray(env_params.body.n_actuators)
    obs, state = reset(reset_keys, env_params)
    population = len(controllers)
    total, done = np.zeros(population), np.zeros(population, bool)
    for _ in range(env.max_steps if max_steps is None else max_steps):
        obs_np = np.asarray(obs)
        actions = np.ones((population, env.action_size))
        for i, ctrl in enumerate(controllers):
            actions[i, : n_act[i]] = ctrl(obs_np[i][masks[i]])
        obs, state, reward, terminated, _ = step(state, actions, env_params)
        total += np.where(done, 0.0, np.asarray(reward))
        done |= np.asarray(terminated)
        if done.all():
            break
    return total
