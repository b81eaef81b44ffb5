"""Development-only reference learner: EvoGym v1's PPO (ikostrikov's a2c-ppo-acktr semantics) in torch.

MISCO's fitness comes from that trainer, not from stable-baselines3, and the two differ in ways that
change learning speed (SB3 normalises advantages per minibatch and initialises the action head with
gain 0.01; a2c-ppo-acktr normalises over the whole rollout and uses gain 1). This re-implementation
follows docs/evogym.md#ppo-fitness line by line so that misco-jax's learning curves can be compared with
the trainer the paper used, on the real EvoGym (`--sim evogym`) or on misco-jax's simulator driven
step by step from Python (`--sim misco`), which separates simulator effects from PPO effects.

Needs torch (and `evogym` for `--sim evogym`); neither is a project dependency."""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

GAMMA, LAMBDA, CLIP, LR, EPS_ADAM = 0.99, 0.95, 0.1, 2.5e-4, 1e-5
NUM_ENVS, NUM_STEPS, EPOCHS, MINIBATCHES = 4, 128, 4, 4
NOMINAL_UPDATES = 19531


class RunningMeanStd:
    """baselines' running statistics: mean 0, var 1, count 1e-4, Chan's parallel update (ddof 0)."""

    def __init__(self, shape=()):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x):
        bm, bv, n = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta, total = bm - self.mean, self.count + n
        m2 = self.var * self.count + bv * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total


class EvoGymEnv:
    """One real EvoGym env with v1's action mapping clip(a + 1, 0.6, 1.6) and auto-reset."""

    def __init__(self, task, body):
        import gymnasium as gym
        import evogym.envs  # noqa: F401

        self.env = gym.make(task, body=np.asarray(body))

    def reset(self):
        return np.asarray(self.env.reset(seed=0)[0], np.float64)

    def step(self, action):
        obs, r, term, trunc, _ = self.env.step(np.clip(np.asarray(action, np.float64) + 1.0, 0.6, 1.6))
        return np.asarray(obs, np.float64), float(r), bool(term or trunc)


class MiscoEnv:
    """misco-jax's task stepped one env step at a time from Python (float64, unpadded obs)."""

    def __init__(self, task, body):
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        from misco_jax.envs.env import make

        self.env = make(task)
        self.params = self.env.make_params(np.asarray(body))
        # the padded observation has gaps (x and y blocks are each padded), so select by the mask
        self.obs_mask = np.asarray(self.env.obs_mask(self.params))
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step_no_reset)
        self._jnp, self._key = jnp, jax.random.PRNGKey(0)
        self.t = 0

    def reset(self):
        obs, self.state = self._reset(self._key, self.params)
        self.t = 0
        return np.asarray(obs)[self.obs_mask]

    def step(self, action):
        a = self.env.pad_action(np.clip(np.asarray(action, np.float64) + 1.0, 0.6, 1.6), self.params)
        obs, self.state, r, term, _ = self._step(self.state, self._jnp.asarray(a), self.params)
        self.t += 1
        return np.asarray(obs)[self.obs_mask], float(r), bool(term) or self.t >= self.env.max_steps


def _policy(n_obs, n_act):
    import torch
    from torch import nn

    def layer(a, b, gain):
        lin = nn.Linear(a, b)
        nn.init.orthogonal_(lin.weight, gain=gain)
        nn.init.constant_(lin.bias, 0.0)
        return lin

    g = math.sqrt(2.0)

    class Policy(nn.Module):
        def __init__(self):
            super().__init__()
            self.actor = nn.Sequential(layer(n_obs, 64, g), nn.Tanh(), layer(64, 64, g), nn.Tanh())
            self.critic = nn.Sequential(layer(n_obs, 64, g), nn.Tanh(), layer(64, 64, g), nn.Tanh())
            self.critic_linear = layer(64, 1, g)
            self.fc_mean = layer(64, n_act, 1.0)
            self.logstd = nn.Parameter(torch.zeros(n_act))

        def forward(self, obs):
            return self.fc_mean(self.actor(obs)), self.critic_linear(self.critic(obs))[:, 0]

    return Policy()


def train(task, body, updates, seed, sim="evogym", eval_interval=50):
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    make = EvoGymEnv if sim == "evogym" else MiscoEnv
    envs = [make(task, body) for _ in range(NUM_ENVS)]
    eval_env = make(task, body)
    obs = np.stack([e.reset() for e in envs])
    n_obs, n_act = obs.shape[1], len(np.asarray(body).ravel()[np.isin(np.asarray(body).ravel(), (3, 4))])
    policy = _policy(n_obs, n_act)
    opt = torch.optim.Adam(policy.parameters(), lr=LR, eps=EPS_ADAM)
    ob_rms, ret_rms = RunningMeanStd(n_obs), RunningMeanStd(())
    ret = np.zeros(NUM_ENVS)

    def obfilt(o, update=True):
        if update:
            ob_rms.update(o)
        return np.clip((o - ob_rms.mean) / np.sqrt(ob_rms.var + 1e-8), -10, 10)

    nobs = obfilt(obs)
    ep_ret, episodes, evals, t0 = np.zeros(NUM_ENVS), 0, [], time.perf_counter()
    for j in range(updates):
        for g in opt.param_groups:
            g["lr"] = LR - LR * (j / NOMINAL_UPDATES)
        b_obs, b_act, b_logp, b_val, b_rew, b_mask = [], [], [], [], [], []
        for _ in range(NUM_STEPS):
            x = torch.as_tensor(nobs, dtype=torch.float32)
            with torch.no_grad():
                mean, value = policy(x)
                dist = torch.distributions.Normal(mean, policy.logstd.exp())
                action = dist.sample()
                logp = dist.log_prob(action).sum(-1)
            raw, rews, dones = [], np.zeros(NUM_ENVS), np.zeros(NUM_ENVS, bool)
            for i, e in enumerate(envs):
                o, r, d = e.step(action[i].numpy())
                ep_ret[i] += r
                if d:
                    episodes += 1
                    ep_ret[i] = 0.0
                    o = e.reset()
                raw.append(o)
                rews[i], dones[i] = r, d
            ret = ret * GAMMA + rews
            nobs = obfilt(np.stack(raw))
            ret_rms.update(ret)
            scaled = np.clip(rews / np.sqrt(ret_rms.var + 1e-8), -10, 10)
            ret[dones] = 0.0
            b_obs.append(x), b_act.append(action), b_logp.append(logp), b_val.append(value)
            b_rew.append(torch.as_tensor(scaled, dtype=torch.float32))
            b_mask.append(torch.as_tensor(1.0 - dones, dtype=torch.float32))
        with torch.no_grad():
            next_value = policy(torch.as_tensor(nobs, dtype=torch.float32))[1]
        values = torch.stack(b_val + [next_value])
        returns = torch.zeros(NUM_STEPS, NUM_ENVS)
        gae = torch.zeros(NUM_ENVS)
        for s in reversed(range(NUM_STEPS)):
            delta = b_rew[s] + GAMMA * values[s + 1] * b_mask[s] - values[s]
            gae = delta + GAMMA * LAMBDA * b_mask[s] * gae
            returns[s] = gae + values[s]
        adv = returns - values[:-1]
        adv = (adv - adv.mean()) / (adv.std() + 1e-5)
        flat = [
            t.reshape(NUM_STEPS * NUM_ENVS, *t.shape[2:])
            for t in (torch.stack(b_obs), torch.stack(b_act), torch.stack(b_logp), values[:-1], returns, adv)
        ]
        mb = NUM_STEPS * NUM_ENVS // MINIBATCHES
        for _ in range(EPOCHS):
            perm = torch.randperm(NUM_STEPS * NUM_ENVS)
            for k in range(MINIBATCHES):
                idx = perm[k * mb : (k + 1) * mb]
                o, a, old_logp, old_v, rt, ad = (t[idx] for t in flat)
                mean, v = policy(o)
                dist = torch.distributions.Normal(mean, policy.logstd.exp())
                ratio = torch.exp(dist.log_prob(a).sum(-1) - old_logp)
                action_loss = -torch.min(ratio * ad, ratio.clamp(1 - CLIP, 1 + CLIP) * ad).mean()
                v_clip = old_v + (v - old_v).clamp(-CLIP, CLIP)
                value_loss = 0.5 * torch.max((v - rt) ** 2, (v_clip - rt) ** 2).mean()
                entropy = dist.entropy().sum(-1).mean()
                opt.zero_grad()
                (value_loss * 0.5 + action_loss - entropy * 0.01).backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
                opt.step()
        if episodes > 1 and j % eval_interval == 0:
            evals.append((j, _evaluate(policy, eval_env, ob_rms)))
            print(
                f"update {j}: eval {evals[-1][1]:.3f} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True
            )
    return evals


def _evaluate(policy, env, ob_rms):
    import torch

    o, total, done = env.reset(), 0.0, False
    while not done:
        x = np.clip((o - ob_rms.mean) / np.sqrt(ob_rms.var + 1e-8), -10, 10)
        with torch.no_grad():
            mean, _ = policy(torch.as_tensor(x[None], dtype=torch.float32))
        o, r, done = env.step(mean[0].numpy())
        total += r
    return total


def main(argv=None):
    import argparse

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p = argparse.ArgumentParser(description="EvoGym v1's PPO in torch (development only)")
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--body", default="[[3,3,3,3,3],[3,3,3,3,3],[3,3,0,3,3],[3,3,0,3,3],[3,3,0,3,3]]")
    p.add_argument("--updates", type=int, default=151)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--sim", choices=("evogym", "misco"), default="evogym")
    p.add_argument(
        "--eval-interval",
        type=int,
        default=50,
        help="evaluate every N updates; max_eval is still taken at MISCO's points (j %% 50 == 0)",
    )
    args = p.parse_args(argv)
    from benchmarks.common import machine_name, write_result

    body = json.loads(args.body)
    t0 = time.perf_counter()
    evals = train(args.task, body, args.updates, args.seed, args.sim, args.eval_interval)
    row = {
        "machine": machine_name(),
        "trainer": f"ikostrikov-torch+{args.sim}",
        "task": args.task,
        "body": body,
        "seed": args.seed,
        "updates": args.updates,
        "eval_returns": evals,
        "max_eval": max((r for j, r in evals if j % 50 == 0), default=None),
        "wall_s": time.perf_counter() - t0,
    }
    write_result("ppo_learning", row, ("trainer", "task", "body", "seed", "updates"))
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
