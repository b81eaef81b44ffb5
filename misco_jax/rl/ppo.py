"""Population PPO: one independent EvoGym-v1-style PPO learner per body, all vmapped in one program.

Each member of the population (a body, a PRNG key and its own hyperparameters) has its own policy
and critic, Adam state, observation and return normalisers, and `num_envs` environments. Training is
split on the host into blocks of updates that end at evaluation points; each block is one compiled
call (a `lax.scan` over updates, each a scan over env steps and then over minibatches), so a progress
bar can run between them and the deterministic evaluations sit outside the vmapped update loop.

Semantics follow ikostrikov's a2c-ppo-acktr as EvoGym v1 / MISCO run it (see PPOConfig and
PPOHyperparams for the numbers): VecNormalize-style observation and reward normalisation updated at
every env step, GAE over time-limit ends treated as terminal, advantages normalised over the whole
rollout with torch's unbiased std, clipped surrogate and clipped value loss, global-norm gradient
clipping, and a linearly decaying learning rate set before each update.

Returns are GAE's lambda-returns (`lambda_returns`), and advantages are returns - values as in
ikostrikov's code. brax is not used: importing its training code prints import failures of optional
MuJoCo back ends, its `compute_gae` advantage output is a one-step TD of the lambda-returns (not GAE
for lambda < 1), its distributions have no masks for padded action dimensions, and its normaliser
differs from VecNormalize (see normalize.py)."""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from misco_jax import tracing
from misco_jax.envs.compat import unwrap
from misco_jax.keys import raw_key
from misco_jax.envs.env import ACTION_HIGH, ACTION_LOW, Env, EnvParams, EnvState
from misco_jax.rl import networks as nets
from misco_jax.rl.config import PPOConfig, PPOHyperparams, lr_at
from misco_jax.rl.normalize import RunningMeanStd, init_rms, normalize, scale_reward, update_rms
from misco_jax.sharding import AXIS, shard_batch, split_over_devices, to_host
from misco_jax.sim.numerics import with_x64

NO_EVAL, PERIODIC_EVAL, FORCED_EVAL = 0, 1, 2
METRICS = (
    "train_return",
    "train_episodes",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "learning_rate",
)


@struct.dataclass
class Controller:
    """What acting needs: policy/critic parameters and the frozen observation statistics."""

    params: dict
    obs_rms: RunningMeanStd


@struct.dataclass
class LearnerState:
    """One member's complete training state (the population stacks these along axis 0)."""

    params: dict
    opt_state: optax.OptState
    obs_rms: RunningMeanStd
    ret_rms: RunningMeanStd
    returns: jnp.ndarray  # (E,) discounted returns feeding the reward normaliser
    env_state: EnvState  # batched over the E training envs
    obs: jnp.ndarray  # (E, obs_size) float32, normalised
    episode_return: jnp.ndarray  # (E,) raw return of the running episodes
    episodes_done: jnp.ndarray  # () training episodes finished so far
    update: jnp.ndarray  # () updates done
    key: jnp.ndarray
    best_return: jnp.ndarray  # () best deterministic evaluation so far (-inf before the first)
    best: Controller  # the controller that scored best_return
    contact_overflow: jnp.ndarray  # () sticky: a contact buffer overflowed in some training episode


@struct.dataclass
class TrainResult:
    """What `train` and `make_train` return (a pytree, so it leaves `jit` and `vmap`; it also unpacks
    as `controllers, fitness, metrics = ...`)."""

    controllers: Controller  # leading population axis
    fitness: jnp.ndarray  # (B,) under config.protocol
    metrics: dict  # per-update curves and the evaluation results; see train()

    def __iter__(self):
        return iter((self.controllers, self.fitness, self.metrics))


def _optimizer(hyper: PPOHyperparams, lr) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(hyper.max_grad_norm),
        optax.scale_by_adam(eps=hyper.adam_eps),
        optax.scale_by_learning_rate(lr),
    )


@with_x64
def _normalised_obs(rms: RunningMeanStd, obs, mask, hyper: PPOHyperparams) -> jnp.ndarray:
    """The float32 network input: normalise in float64, zero the padded slots, cast once here."""
    return jnp.where(mask, normalize(rms, obs, hyper.obs_clip, hyper.norm_eps), 0.0).astype(jnp.float32)


def _env_action(mean_or_sample, action_mask, dtype) -> jnp.ndarray:
    """EvoGym's mapping clip(a + 1, 0.6, 1.6); padded slots are held at the rest length 1."""
    a = jnp.clip(mean_or_sample.astype(dtype) + 1.0, ACTION_LOW, ACTION_HIGH)
    return jnp.where(action_mask, a, 1.0)


@with_x64
def init_learner(key, env: Env, env_params: EnvParams, hyper: PPOHyperparams, config: PPOConfig) -> LearnerState:
    """A fresh learner for one body: initialised networks, Adam state, normalisers and reset envs."""
    k_init, k_reset, k_run = jax.random.split(key, 3)
    obs_mask, act_mask = env.obs_mask(env_params), env.action_mask(env_params)
    params = nets.init_policy(k_init, obs_mask, act_mask, config.hidden_sizes)
    opt_state = _optimizer(hyper, 0.0).init(params)  # the state does not depend on the values
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, config.num_envs), env_params)
    obs = jnp.where(obs_mask, obs, 0.0)
    obs_rms = update_rms(init_rms(obs.shape[-1:]), obs)  # VecNormalize.reset updates the statistics too
    zeros = jnp.zeros(config.num_envs, env.dtype)
    return LearnerState(
        params=params,
        opt_state=opt_state,
        obs_rms=obs_rms,
        ret_rms=init_rms(()),
        returns=zeros,
        env_state=env_state,
        obs=_normalised_obs(obs_rms, obs, obs_mask, hyper),
        episode_return=zeros,
        episodes_done=jnp.int32(0),
        update=jnp.int32(0),
        key=k_run,
        best_return=jnp.asarray(-jnp.inf, env.dtype),
        best=Controller(params, obs_rms),
        contact_overflow=jnp.array(False),
    )


def _rollout(ls: LearnerState, env: Env, env_params: EnvParams, hyper: PPOHyperparams, config: PPOConfig):
    obs_mask, act_mask = env.obs_mask(env_params), env.action_mask(env_params)
    batched_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def one(carry, _):
        ls, ret_sum, ret_count = carry
        key, k_act, k_env = jax.random.split(ls.key, 3)
        params, obs_in = ls.params, ls.obs
        mean = nets.action_mean(params, obs_in)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(k_act, mean.shape, jnp.float32)
        logp = nets.log_prob(mean, params["log_std"], action, act_mask)
        value = nets.value(params, obs_in)
        obs, env_state, reward, terminated, truncated, info = batched_step(
            jax.random.split(k_env, config.num_envs), ls.env_state, _env_action(action, act_mask, env.dtype), env_params
        )
        done = terminated | truncated
        obs = jnp.where(obs_mask, obs, 0.0)
        obs_rms = update_rms(ls.obs_rms, obs)
        next_obs = _normalised_obs(obs_rms, obs, obs_mask, hyper)
        returns = ls.returns * hyper.gamma + reward
        ret_rms = update_rms(ls.ret_rms, returns)
        train_reward = scale_reward(ret_rms, reward, hyper.reward_clip, hyper.norm_eps)
        final_value = nets.value(params, _normalised_obs(obs_rms, info["final_observation"], obs_mask, hyper))
        train_reward = train_reward + hyper.bootstrap_truncation * hyper.gamma * truncated * final_value
        episode_return = ls.episode_return + reward
        ret_sum = ret_sum + jnp.sum(jnp.where(done, episode_return, 0.0))
        ret_count = ret_count + jnp.sum(done, dtype=jnp.int32)
        ls = ls.replace(
            obs_rms=obs_rms,
            ret_rms=ret_rms,
            returns=jnp.where(done, 0.0, returns),
            env_state=env_state,
            obs=next_obs,
            episode_return=jnp.where(done, 0.0, episode_return),
            episodes_done=ls.episodes_done + jnp.sum(done, dtype=jnp.int32),
            key=key,
            contact_overflow=ls.contact_overflow | jnp.any(info["contact_overflow"]),
        )
        transition = dict(
            obs=obs_in, action=action, logp=logp, value=value, reward=train_reward.astype(jnp.float32), done=done
        )
        return (ls, ret_sum, ret_count), transition

    zero = jnp.zeros((), env.dtype)
    (ls, ret_sum, ret_count), traj = jax.lax.scan(one, (ls, zero, jnp.int32(0)), None, length=config.num_steps)
    return ls, traj, ret_sum, ret_count


def lambda_returns(rewards, values, done, last_value, gamma, lam) -> jnp.ndarray:
    """GAE's lambda-returns over a (T, ...) rollout: values + sum_k (gamma lam)^k delta_{t+k}, with no
    bootstrap across a step where `done` (1.0) ended the episode; `last_value` bootstraps step T."""
    not_done = 1.0 - done
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    deltas = rewards + gamma * not_done * next_values - values

    def back(acc, x):
        delta, nd = x
        acc = delta + gamma * nd * lam * acc
        return acc, acc

    _, advantages = jax.lax.scan(back, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return jax.lax.stop_gradient(advantages + values)


def _loss(params, batch, act_mask, hyper: PPOHyperparams):
    mean = nets.action_mean(params, batch["obs"])
    logp = nets.log_prob(mean, params["log_std"], batch["action"], act_mask)
    log_ratio = logp - batch["logp"]
    ratio = jnp.exp(log_ratio)
    adv = batch["advantage"]
    clip = hyper.clip_eps
    policy_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv))
    value = nets.value(params, batch["obs"])
    value_clipped = batch["value"] + jnp.clip(value - batch["value"], -clip, clip)
    value_loss = 0.5 * jnp.mean(
        jnp.maximum(jnp.square(value - batch["return"]), jnp.square(value_clipped - batch["return"]))
    )
    ent = nets.entropy(params["log_std"], act_mask)
    loss = value_loss * hyper.value_coef + policy_loss - ent * hyper.entropy_coef
    stats = dict(
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=ent,
        approx_kl=jnp.mean((ratio - 1.0) - log_ratio),
        clip_fraction=jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32)),
    )
    return loss, stats


@with_x64
def update_learner(ls: LearnerState, env: Env, env_params: EnvParams, hyper: PPOHyperparams, config: PPOConfig):
    """One PPO update: a rollout of num_envs x num_steps, GAE, then epochs of minibatch Adam steps."""
    act_mask = env.action_mask(env_params)
    lr = lr_at(hyper, ls.update).astype(jnp.float32)
    ls, traj, ret_sum, ret_count = _rollout(ls, env, env_params, hyper, config)
    hp32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hyper)  # the network side stays float32
    last_value = nets.value(ls.params, ls.obs)
    gamma, lam = hp32.gamma, hp32.gae_lambda
    done = traj["done"].astype(jnp.float32)
    returns = lambda_returns(traj["reward"], traj["value"], done, last_value, gamma, lam)
    advantage = returns - traj["value"]
    advantage = (advantage - jnp.mean(advantage)) / (jnp.std(advantage, ddof=1) + 1e-5)
    flat = jax.tree.map(
        lambda x: x.reshape((config.batch_size,) + x.shape[2:]),
        dict(
            obs=traj["obs"],
            action=traj["action"],
            logp=traj["logp"],
            value=traj["value"],
            advantage=advantage,
            **{"return": returns},
        ),
    )
    optimizer = _optimizer(hp32, lr)
    grad_fn = jax.grad(_loss, has_aux=True)

    def minibatch_step(carry, idx):
        params, opt_state = carry
        batch = jax.tree.map(lambda x: x[idx], flat)
        grads, stats = grad_fn(params, batch, act_mask, hp32)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), stats

    def epoch(carry, key):
        order = jax.random.permutation(key, config.batch_size).reshape(config.num_minibatches, config.minibatch_size)
        return jax.lax.scan(minibatch_step, carry, order)

    key, k_epochs = jax.random.split(ls.key)
    (params, opt_state), stats = jax.lax.scan(
        epoch, (ls.params, ls.opt_state), jax.random.split(k_epochs, config.update_epochs)
    )
    metrics = {k: jnp.mean(v) for k, v in stats.items()}
    metrics.update(
        train_return=jnp.where(ret_count > 0, ret_sum / jnp.maximum(ret_count, 1), jnp.nan),
        train_episodes=ret_count,
        learning_rate=lr,
    )
    ls = ls.replace(params=params, opt_state=opt_state, update=ls.update + 1, key=key)
    return ls, {k: metrics[k].astype(jnp.float32) for k in METRICS}


@with_x64
def evaluate(
    controller: Controller, env: Env, env_params: EnvParams, key, hyper: PPOHyperparams, skip=False
) -> jnp.ndarray:
    """Return of one deterministic episode (the Gaussian mean, frozen observation statistics, raw reward).

    With `skip` true the episode is not run (the return is 0): under vmap, a member whose evaluation
    would be discarded then adds no iterations to the batched while loop."""
    obs_mask, act_mask = env.obs_mask(env_params), env.action_mask(env_params)
    obs, state = env.reset(key, env_params)

    def running(c):
        t, _, _, _, done = c
        return (~done) & (t < env.max_steps)

    def one(c):
        t, state, obs, total, _ = c
        mean = nets.action_mean(controller.params, _normalised_obs(controller.obs_rms, obs, obs_mask, hyper))
        obs, state, reward, terminated, _ = env.step_no_reset(state, _env_action(mean, act_mask, env.dtype), env_params)
        return t + 1, state, obs, total + reward, terminated

    init = (jnp.int32(0), state, obs, jnp.zeros((), env.dtype), jnp.asarray(skip, bool))
    return jax.lax.while_loop(running, one, init)[3]


def _evaluate_and_track(ls: LearnerState, env: Env, env_params: EnvParams, hyper, eval_key, mode):
    current = Controller(ls.params, ls.obs_rms)
    valid = (ls.episodes_done >= 2) | (mode == FORCED_EVAL)
    # MISCO skips an evaluation until two training episodes have ended (usually the one at update 0)
    score = evaluate(current, env, env_params, eval_key, hyper, skip=~valid)
    better = valid & (score > ls.best_return)
    best = jax.tree.map(lambda new, old: jnp.where(better, new, old), current, ls.best)
    ls = ls.replace(best=best, best_return=jnp.where(better, score, ls.best_return))
    return ls, jnp.where(valid, score, jnp.nan)


@with_x64
def run_block(
    ls: LearnerState,
    env: Env,
    env_params: EnvParams,
    hyper: PPOHyperparams,
    eval_key,
    n_active,
    eval_mode,
    config: PPOConfig,
):
    """config.block_length scan steps, of which the first n_active update; then an evaluation if asked.

    n_active and eval_mode must not be batched (vmap them with in_axes=None): the conds then stay
    real branches, so padding steps and skipped evaluations cost nothing."""
    nan_metrics = {k: jnp.full((), jnp.nan, jnp.float32) for k in METRICS}

    def step(ls, i):
        return jax.lax.cond(
            i < n_active, lambda s: update_learner(s, env, env_params, hyper, config), lambda s: (s, nan_metrics), ls
        )

    ls, metrics = jax.lax.scan(step, ls, jnp.arange(config.block_length))
    ls, score = jax.lax.cond(
        eval_mode > NO_EVAL,
        lambda s: _evaluate_and_track(s, env, env_params, hyper, eval_key, eval_mode),
        lambda s: (s, jnp.full((), jnp.nan, env.dtype)),
        ls,
    )
    return ls, metrics, score


@with_x64
def finish(ls: LearnerState, env: Env, env_params: EnvParams, hyper: PPOHyperparams, eval_key, config: PPOConfig):
    """(saved controller, fitness, final_return) under config.protocol.

    final_return is the saved controller's deterministic episode from eval_key. Under max_eval that
    episode is the evaluation that made it the best, so its recorded return is reused rather than
    simulated again (-inf if no evaluation was ever valid)."""
    if config.protocol == "max_eval":
        return ls.best, ls.best_return, ls.best_return
    saved = Controller(ls.params, ls.obs_rms)
    keys = jax.random.split(jax.random.fold_in(eval_key, 1), config.final_episodes)
    fitness = jnp.mean(jax.vmap(lambda k: evaluate(saved, env, env_params, k, hyper))(keys))
    return saved, fitness, evaluate(saved, env, env_params, eval_key, hyper)


def _schedule(config: PPOConfig):
    """Per block of config.blocks(): updates that run (n_active) and the evaluation mode."""
    blocks = config.blocks()
    n_active = np.array([n for _, n, _ in blocks], np.int32)
    modes = np.array(
        [
            FORCED_EVAL if i == len(blocks) - 1 else (PERIODIC_EVAL if at_eval else NO_EVAL)
            for i, (_, _, at_eval) in enumerate(blocks)
        ],
        np.int32,
    )
    return n_active, modes


def _eval_keys(keys):
    return jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)  # fixed per member: EvoGym's eval env seed


def _population_programs(env: Env, config: PPOConfig, mesh=None):
    """init, block and finish over a whole population (vmapped over members); with a mesh, each runs as
    one slice of the population per device of its 'bodies' axis (sharding.split_over_devices)."""
    axes = Env.batch_axes()

    def init(keys, env_params, hyper):
        return jax.vmap(lambda k, p, h: init_learner(k, env, p, h, config), in_axes=(0, axes, 0))(
            keys, env_params, hyper
        )

    def block(ls, env_params, hyper, eval_keys, n_active, eval_mode):
        return jax.vmap(
            lambda s, p, h, k: run_block(s, env, p, h, k, n_active, eval_mode, config), in_axes=(0, axes, 0, 0)
        )(ls, env_params, hyper, eval_keys)

    def fin(ls, env_params, hyper, eval_keys):
        return jax.vmap(lambda s, p, h, k: finish(s, env, p, h, k, config), in_axes=(0, axes, 0, 0))(
            ls, env_params, hyper, eval_keys
        )

    if mesh is None:
        return init, block, fin
    return (
        split_over_devices(init, (0, axes, 0), mesh),
        split_over_devices(block, (0, axes, 0, 0, None, None), mesh),
        split_over_devices(fin, (0, axes, 0, 0), mesh),
    )


def _padded(args, axes, mesh):
    """Pad every member axis (0 in `axes`) with copies of member 0 to a multiple of the mesh's size, so
    the population splits evenly; the copies train like any member and their results are dropped."""
    if mesh is None:
        return args
    size = int(mesh.devices.size)

    def pad(axis, subtree):
        def one(x):
            extra = -x.shape[0] % size
            if axis is None or not extra:
                return x
            if isinstance(x, jax.core.Tracer) or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                return jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)])
            # concrete host data (the usual case, before shard_batch): numpy, so that padding a
            # population runs no program of its own per leaf shape (79 of them in a MISCO process)
            x = np.asarray(x)
            return np.concatenate([x, np.repeat(x[:1], extra, axis=0)])

        return jax.tree.map(one, subtree)

    return jax.tree.map(pad, axes, args, is_leaf=lambda x: x is None)


def make_train(env: Env, config: PPOConfig, *, progress=None, mesh=None):
    """`train(key, env_params, hyper)`: a whole population's PPO training as one pure function.

    Every update, evaluation point and the fitness protocol run inside it (a `lax.scan` over
    config.blocks(), each block the same `run_block` the host loop of `PopulationTrainer` compiles), so
    a caller can `jax.jit` it, `jax.vmap` it over seeds or hyperparameters, or map it over devices.
    Bodies, keys and hyperparameters are data: none of them recompiles.

    key: one PRNG key (split per member) or (B, 2) per-member keys. env_params: a population from
    env.make_batch_params. hyper: PPOHyperparams with scalar or (B,) fields (default: config.hyper);
    validate concrete values with `hyper.validate()` first (traced values cannot be checked).
    progress: optional callable(updates), the updates just done, called through `jax.debug.callback`
    after each block (also under jit; under vmap, once per vmapped instance), as `train` calls it. mesh: a 'bodies' mesh
    (sharding.body_mesh) to train one slice of the population per device (`shard_map`); a population
    that does not split evenly is padded with copies of member 0 whose results are dropped, and
    progress is reported by the first device.

    Returns a TrainResult, as `train` does, of arrays with a leading member axis B: controllers (a
    Controller pytree), fitness (B,), and metrics: the curves of train() (each (B, num_updates)),
    eval_return (B, n_evals), final_return, episodes, contact_overflow, and learner (the final
    LearnerState); metrics["eval_updates"] (n_evals,) is the same for every member. Without a mesh the
    result equals `train()`'s (the host loop over the same blocks) bit for bit; a member's result depends on its
    batch (size, split) only through float32 rounding (see DEVELOPERS.md)."""
    env = unwrap(env)  # an env through FiveTupleEnv or a gymnax wrapper trains as the env itself
    blocks = config.blocks()
    static = dataclasses.replace(config, hyper=PPOHyperparams())
    n_active, modes = _schedule(config)
    # (block, slot) of each real update in the padded (blocks, block_length) curves; evaluated blocks
    keep = np.concatenate([i * static.block_length + np.arange(n) for i, (_, n, _) in enumerate(blocks)])
    evaluated = np.flatnonzero(modes != NO_EVAL)
    eval_updates = np.array([blocks[i][0] + blocks[i][1] - 1 for i in evaluated], np.int32)
    init, block, fin = _population_programs(env, static)
    axes = Env.batch_axes()

    def report(n, device):
        if device == 0:
            progress(n)

    def population_fn(keys, env_params, hyper):
        population = int(keys.shape[0])
        eval_keys = _eval_keys(keys)
        ls = init(keys, env_params, hyper)

        def one_block(ls, xs):
            i, n, mode = xs
            ls, metrics, score = block(ls, env_params, hyper, eval_keys, n, mode)
            if progress is not None:
                device = jax.lax.axis_index(AXIS) if mesh is not None else 0
                jax.debug.callback(report, n, device)
            return ls, (metrics, score)

        ls, (curves, scores) = jax.lax.scan(one_block, ls, (jnp.arange(len(blocks)), n_active, modes))
        controllers, fitness, final_return = fin(ls, env_params, hyper, eval_keys)
        # curves: {name: (blocks, B, block_length)} -> (B, num_updates) of the real updates
        metrics = {k: jnp.moveaxis(v, 0, 1).reshape(population, -1)[:, keep] for k, v in curves.items()}
        metrics.update(
            final_return=final_return,
            eval_return=jnp.moveaxis(scores[evaluated], 0, 1),
            episodes=ls.episodes_done,
            contact_overflow=ls.contact_overflow,
            learner=ls,
        )
        return TrainResult(controllers=controllers, fitness=fitness, metrics=metrics)

    if mesh is not None:
        population_fn = split_over_devices(population_fn, (0, axes, 0), mesh)

    @with_x64
    def train_fn(key, env_params: EnvParams, hyper: PPOHyperparams | None = None):
        population = int(env_params.body.point_mask.shape[0])
        keys = _member_keys(key, population)
        hyper = config.hyper if hyper is None else hyper
        hyper = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (population,)), hyper)
        out = population_fn(*_padded((keys, env_params, hyper), (0, axes, 0), mesh))
        out = jax.tree.map(lambda x: x[:population], out)
        return out.replace(metrics=dict(out.metrics, eval_updates=jnp.asarray(eval_updates)))

    return train_fn


class PopulationTrainer:
    """The compiled programs for one (env, config): init, a block of updates, and finish, each over the
    whole population; `run` is the host loop over config.blocks() (a progress bar between blocks) that
    `make_train` runs as one `lax.scan`. Bodies, keys and hyperparameters are arguments, so none of
    them recompiles. With a mesh (axis 'bodies'), every program trains one slice of the population per
    device (`shard_map`; padded to split evenly, see _padded), and results come back to every process."""

    def __init__(self, env: Env, config: PPOConfig, mesh=None, max_traces: int | None = None):
        self.env, self.config, self.mesh = env, config, mesh
        init, block, fin = _population_programs(env, config, mesh)
        # with max_traces, tracing a program once more raises (tests: new bodies and hyperparameters are data)
        self.init = tracing.jit(init, max_traces)
        self.block = tracing.jit(block, max_traces, donate_argnums=0)
        self.finish = tracing.jit(fin, max_traces)

    @staticmethod
    def _signature(keys, env_params, hyper):
        return jax.tree.map(lambda x: (jnp.shape(x), jnp.result_type(x)), (keys, env_params, hyper))

    def _place(self, keys, env_params, hyper):
        """Pad the population to split evenly over the mesh (see _padded) and place its slices."""
        if self.mesh is None:
            return keys, env_params, hyper
        axes = (0, Env.batch_axes(), 0)
        return shard_batch(_padded((keys, env_params, hyper), axes, self.mesh), axes, self.mesh)

    @with_x64
    def compile(self, keys, env_params, hyper) -> float:
        """Compile the three programs ahead of time for these shapes (run() then uses them); returns seconds."""
        t0 = time.perf_counter()
        signature = self._signature(keys, env_params, hyper)
        keys, env_params, hyper = self._place(keys, env_params, hyper)
        ls_shape = jax.eval_shape(self.init, keys, env_params, hyper)
        i32 = jnp.int32(0)
        self._compiled = (
            signature,
            self.init.lower(keys, env_params, hyper).compile(),
            self.block.lower(ls_shape, env_params, hyper, keys, i32, i32).compile(),
            self.finish.lower(ls_shape, env_params, hyper, keys).compile(),
        )
        return time.perf_counter() - t0

    def _programs(self, keys, env_params, hyper):
        compiled = getattr(self, "_compiled", None)
        if compiled is not None and compiled[0] == self._signature(keys, env_params, hyper):
            return compiled[1:]
        return self.init, self.block, self.finish

    @with_x64
    def run(self, keys, env_params: EnvParams, hyper: PPOHyperparams, progress=None) -> TrainResult:
        config = self.config
        population = int(keys.shape[0])
        init, block, finish = self._programs(keys, env_params, hyper)
        keys, env_params, hyper = self._place(keys, env_params, hyper)

        def host(x):  # the population's members, padding dropped, on every process
            return to_host(x)[:population]

        eval_keys = _eval_keys(keys)
        ls = init(keys, env_params, hyper)
        curves, eval_updates, eval_scores = [], [], []
        for (first, n, _), mode in zip(config.blocks(), _schedule(config)[1]):
            ls, block_metrics, score = block(ls, env_params, hyper, eval_keys, jnp.int32(n), jnp.int32(mode))
            curves.append(jax.tree.map(lambda m: host(m)[:, :n], block_metrics))
            if mode != NO_EVAL:
                eval_updates.append(first + n - 1)
                eval_scores.append(host(score))
            if progress is not None:
                progress(n)
        controllers, fitness, final_return = jax.tree.map(host, finish(ls, env_params, hyper, eval_keys))
        metrics = {k: np.concatenate([c[k] for c in curves], axis=1) for k in METRICS}
        metrics.update(
            final_return=final_return,
            eval_updates=np.asarray(eval_updates),
            eval_return=np.stack(eval_scores, axis=1),
            episodes=host(ls.episodes_done),
            contact_overflow=host(ls.contact_overflow),
            env_steps=config.env_steps * population,
        )
        return TrainResult(controllers=controllers, fitness=fitness, metrics=metrics)


@functools.lru_cache(maxsize=16)
def trainer_for(env: Env, config: PPOConfig, mesh=None) -> PopulationTrainer:
    """Cached trainer per (env, config without hyperparameters, mesh): repeated calls reuse compiled programs."""
    return PopulationTrainer(env, config, mesh)


def _population_params(env: Env, bodies) -> EnvParams:
    if isinstance(bodies, EnvParams):
        return bodies
    bodies = list(bodies)
    if not bodies:
        raise ValueError("train needs at least one body")
    return env.make_batch_params(bodies)


def _member_keys(key, population: int):
    key = jnp.asarray(raw_key(key))
    if key.shape == (2,):
        return jax.random.split(key, population)
    if key.shape == (population, 2):
        return key
    raise ValueError(
        f"key must be one PRNG key or one per body (typed: shape ({population},), legacy: ({population}, 2)); "
        f"got raw shape {key.shape}"
    )


@with_x64
def train(
    key,
    env: Env,
    bodies,
    config: PPOConfig = PPOConfig(),
    *,
    hyper: PPOHyperparams | None = None,
    progress=None,
    mesh=None,
):
    """Train one PPO controller per body, all at once. Returns a TrainResult (controllers, fitness,
    metrics), which also unpacks as `controllers, fitness, metrics = train(...)`.

    bodies: a list of material grids, or EnvParams from env.make_batch_params. key: one PRNG key (split
    per body) or a (B, 2) array of per-body keys; a member's result depends only on its own key, body
    and hyperparameters. hyper: PPOHyperparams whose fields are scalars or (B,) arrays (default
    config.hyper). progress: optional callable(updates), the updates just done, after each compiled
    block (for progress bars; make_train calls it the same way).

    controllers: a Controller pytree with a leading body axis (the best evaluated one under max_eval,
    the last one under final). fitness: (B,) numpy. metrics: per-update curves of shape (B, updates)
    (train_return (NaN where no episode ended), train_episodes, policy_loss, value_loss, entropy,
    approx_kl, clip_fraction, learning_rate), eval_updates (n,), eval_return (B, n) (NaN where fewer
    than two training episodes had ended), final_return (B,) (one deterministic episode of the saved
    controller), episodes (B,), contact_overflow (B,) and env_steps."""
    env = unwrap(env)
    trainer, args = prepare(key, env, bodies, config, hyper, mesh=mesh)
    return trainer.run(*args, progress=progress)


@with_x64
def prepare(key, env: Env, bodies, config: PPOConfig = PPOConfig(), hyper: PPOHyperparams | None = None, *, mesh=None):
    """Validate train()'s inputs: (trainer, (keys, env_params, hyper)) ready for trainer.run / .compile."""
    env_params = _population_params(env, bodies)
    population = int(env_params.body.point_mask.shape[0])
    keys = _member_keys(key, population)
    hyper = (config.hyper if hyper is None else hyper).validate().as_arrays(population)
    static = dataclasses.replace(config, hyper=PPOHyperparams())
    return trainer_for(env, static, mesh), (keys, env_params, hyper)
