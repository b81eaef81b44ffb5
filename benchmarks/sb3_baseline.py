"""Development-only baseline: the real EvoGym with stable-baselines3's PPO, at MISCO's PPO settings.

Needs `evogym` (built from source, see DEVELOPERS.md) and `stable-baselines3` (with torch); neither is
a project dependency. One body trains in one process: 4 DummyVecEnv envs x 128 steps per update,
4 epochs x 4 minibatches of 128, VecNormalize (clip 10), clip 0.1 (value clipped too), lr 2.5e-4
decaying over the nominal 19,531 updates, entropy 0.01, value coefficient 0.5, separate 2x64 tanh
actor and critic with orthogonal init."""

from __future__ import annotations

import time

NOMINAL_UPDATES = 19531


def _make_env(task, body):
    """EvoGym 2.0 env with EvoGym v1's action mapping: the policy's a becomes clip(a + 1, 0.6, 1.6).

    The declared space is wide (+-1e3) so that SB3 does not clip a to [0.6, 1.6] first, as v1's PPO did not."""
    import gymnasium as gym
    import numpy as np
    import evogym.envs  # noqa: F401  (registers the tasks)

    class ShiftedAction(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            shape = env.action_space.shape
            self.action_space = gym.spaces.Box(-1e3, 1e3, shape, np.float64)  # SB3 needs finite bounds

        def action(self, action):
            return np.clip(np.asarray(action, np.float64) + 1.0, 0.6, 1.6)

    return ShiftedAction(gym.make(task, body=np.asarray(body)))


def train_sb3(
    task: str, body, updates: int, seed: int = 1, threads: int | None = None, eval_interval: int | None = None
) -> dict:
    """Train for `updates` PPO updates and return {'seconds', 'env_steps', 'env_steps_per_s'}; with
    eval_interval, also 'eval_returns': deterministic one-episode returns (frozen VecNormalize statistics)
    after every eval_interval updates (evaluation time is not counted in 'seconds')."""
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if threads:
        torch.set_num_threads(threads)
    body = np.asarray(body)
    venv = DummyVecEnv([lambda: Monitor(_make_env(task, body)) for _ in range(4)])
    venv = VecNormalize(venv, gamma=0.99, clip_obs=10.0, clip_reward=10.0)
    lr0 = 2.5e-4
    total_fraction = updates / NOMINAL_UPDATES

    def schedule(progress_remaining):  # SB3 passes 1 -> 0 over this run; rescale to the nominal horizon
        return lr0 * (1.0 - (1.0 - progress_remaining) * total_fraction)

    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=128,
        batch_size=128,
        n_epochs=4,
        learning_rate=schedule,
        clip_range=0.1,
        clip_range_vf=0.1,
        ent_coef=0.01,
        vf_coef=0.5,
        gae_lambda=0.95,
        gamma=0.99,
        max_grad_norm=0.5,
        seed=seed,
        device="cpu",
        verbose=0,
        policy_kwargs=dict(
            net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, ortho_init=True, log_std_init=0.0
        ),
    )
    steps = updates * 512
    chunk = updates if not eval_interval else eval_interval
    seconds, done, evals = 0.0, 0, []
    while done < updates:
        n = min(chunk, updates - done)
        t0 = time.perf_counter()
        model.learn(total_timesteps=n * 512, reset_num_timesteps=done == 0)
        seconds += time.perf_counter() - t0
        done += n
        if eval_interval:
            evals.append((done, _evaluate(task, body, model, venv)))
    venv.close()
    out = {"seconds": seconds, "env_steps": steps, "env_steps_per_s": steps / seconds}
    if eval_interval:
        out["eval_returns"] = evals
    return out


def _evaluate(task, body, model, train_venv) -> float:
    import numpy as np

    env = _make_env(task, body)
    obs, _ = env.reset(seed=2)
    total, done = 0.0, False
    while not done:
        norm = np.clip(
            (obs - train_venv.obs_rms.mean) / np.sqrt(train_venv.obs_rms.var + train_venv.epsilon),
            -train_venv.clip_obs,
            train_venv.clip_obs,
        )
        action, _ = model.predict(norm.astype(np.float32), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    env.close()
    return total


def main(argv=None) -> dict:
    import argparse
    import json
    import os
    import sys

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from benchmarks.common import machine_name, write_result

    p = argparse.ArgumentParser(description="EvoGym + SB3 PPO for one body (development only)")
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--body", required=True, help="JSON list of rows")
    p.add_argument("--updates", type=int, default=150)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--eval-interval", type=int, default=50)
    args = p.parse_args(argv)
    body = json.loads(args.body)
    out = train_sb3(args.task, body, args.updates, seed=args.seed, eval_interval=args.eval_interval)
    row = {
        "machine": machine_name(),
        "trainer": "evogym+sb3",
        "task": args.task,
        "body": body,
        "seed": args.seed,
        "updates": args.updates,
        "max_eval": max(r for _, r in out["eval_returns"]),
        "eval_returns": out["eval_returns"],
        "env_steps_per_s": out["env_steps_per_s"],
    }
    write_result("ppo_learning", row, ("trainer", "task", "body", "seed", "updates"))
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
