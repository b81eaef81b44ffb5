"""Controllers trained in the fast physics, judged in the exact one (issue "A fast simulator", check 5d).

    python benchmarks/fast_training.py [--tasks Walker-v0 Carrier-v0] [--bodies 25] [--paired 8] [--updates 200]

Per task, `bodies` sampled bodies (EvoGym's sample_robot rules, seeded per task) are trained with population
PPO in fast (MISCO's settings, every member seeded 0), and the first `paired` bodies once more with seed 1
in fast and with seeds 0 and 1 in exact. Every trained controller then runs one deterministic episode
(reset key 2, as a run's re-score does) three ways: fast (F), exact (E), and exact with each action
jittered by a uniform draw in +-1e-12 (N, the chaos null).

Reported per task, over the fast-trained controllers: the 5c rule (lower end of the 99 % bootstrap interval
of median|R_F - R_E| / max(median|R_N - R_E|, 1e-6 mean|R_E|) at most 1.5), Spearman's rho(F, E) against
min(0.9, rho(N, E) - 0.05), and, over the paired bodies and seeds, the difference trained-in-fast minus
trained-in-exact of the exact episode's return, with a 95 % bootstrap interval. Rows go to
benchmarks/results/fast_training.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import misco_jax  # noqa: E402
from benchmarks.common import commit, machine_name, write_result  # noqa: E402
from benchmarks.fast_episodes import JITTER, task_stats  # noqa: E402
from misco_jax.bodies import sample_robot  # noqa: E402
from misco_jax.rl.config import PPOConfig  # noqa: E402
from misco_jax.rl.controller import LoadedController, actor_action, export_controller  # noqa: E402
from misco_jax.rl.ppo import train  # noqa: E402


def spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def episode_returns(task, physics, bodies, actors, jitter):
    """The deterministic episode's return of each (body, padded actor), actions plus jitter[i, t]."""
    env = misco_jax.make(task, physics=physics)
    params = env.make_batch_params(bodies)

    def one(params, actor, jit):
        obs, state = env.reset(jax.random.PRNGKey(2), params)

        def step(carry, j):
            obs, st, ret, done = carry
            a = jnp.clip(actor_action(actor, obs) + j, 0.6, 1.6)
            obs2, st2, r, term, _ = env.step_no_reset(st, a, params)
            live = ~done
            keep = lambda old, new: jax.tree.map(lambda x, y: jnp.where(live, y, x), old, new)  # noqa: E731
            return (keep(obs, obs2), keep(st, st2), ret + jnp.where(live, r, 0.0), done | term), None

        return jax.lax.scan(step, (obs, state, jnp.float64(0.0), jnp.array(False)), jit)[0][2]

    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *actors)
    with jax.enable_x64(True):
        run = jax.jit(jax.vmap(one, in_axes=(env.batch_axes(), 0, 0)))
        return np.asarray(run(params, stacked, jnp.asarray(jitter)), np.float64)


def trained_actors(task, physics, bodies, seeds, updates):
    """Population PPO in `physics`: (fitness, padded actors) per member (member i: bodies[i], seeds[i])."""
    env = misco_jax.make(task, physics=physics)
    config = PPOConfig(num_updates=updates, physics=physics)
    params = env.make_batch_params(bodies)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    t0 = time.perf_counter()
    controllers, fitness, _ = train(keys, env, params, config)
    seconds = time.perf_counter() - t0
    actors = []
    for i, b in enumerate(bodies):
        member = params.replace(body=jax.tree.map(lambda x: np.asarray(x)[i], params.body))
        ctrl = LoadedController(
            export_controller(
                env,
                member,
                jax.tree.map(lambda x: np.asarray(x)[i], controllers),
                b,
                obs_clip=config.hyper.obs_clip,
                obs_eps=config.hyper.norm_eps,
            )
        )
        actors.append(ctrl.padded_actor(env.obs_mask(member), env.action_size))
    return np.asarray(fitness, np.float64), actors, seconds


def main(argv=None) -> dict:
    misco_jax.configure(x64=True)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="*", default=["Walker-v0", "Carrier-v0"])
    ap.add_argument("--bodies", type=int, default=25)
    ap.add_argument("--paired", type=int, default=8)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args(argv)
    if not 1 <= args.paired <= args.bodies:
        ap.error("--paired must be between 1 and --bodies")
    out = []
    for ti, task in enumerate(args.tasks):
        t0 = time.perf_counter()
        rng = np.random.default_rng([args.seed, ti])
        bodies = [sample_robot(rng) for _ in range(args.bodies)]
        paired = bodies[: args.paired]
        f_bodies, f_seeds = bodies + paired, [0] * args.bodies + [1] * args.paired
        e_bodies, e_seeds = paired + paired, [0] * args.paired + [1] * args.paired
        fit_f, act_f, sec_f = trained_actors(task, "fast", f_bodies, f_seeds, args.updates)
        fit_e, act_e, sec_e = trained_actors(task, "exact", e_bodies, e_seeds, args.updates)
        steps = misco_jax.make(task).max_steps
        n_f = len(f_bodies)
        jit = rng.uniform(-JITTER, JITTER, size=(n_f, steps, misco_jax.make(task).action_size))
        zero = np.zeros_like(jit)
        r_ff = episode_returns(task, "fast", f_bodies, act_f, zero)
        r_fe_n = episode_returns(
            task,
            "exact",
            f_bodies * 2 + e_bodies,
            act_f * 2 + act_e,
            np.concatenate([zero, jit, zero[: len(e_bodies)]]),
        )
        r_fe, r_fn, r_ee = r_fe_n[:n_f], r_fe_n[n_f : 2 * n_f], r_fe_n[2 * n_f :]
        stats = task_stats(r_fe, r_ff, r_fn, np.random.default_rng([args.seed, ti, 3]))
        rho_f, rho_n = spearman(r_ff, r_fe), spearman(r_fn, r_fe)
        # paired: member j of e_* is (paired[j % P], seed j // P); in f_* the same pair sits at
        # j (seed 0) or bodies + j - P (seed 1)
        p = args.paired
        idx_f = np.array(list(range(p)) + [args.bodies + j for j in range(p)])
        diff = r_fe[idx_f] - r_ee
        boot = np.random.default_rng([args.seed, ti, 4]).integers(0, diff.size, size=(4000, diff.size))
        lo, hi = np.quantile(diff[boot].mean(axis=1), (0.025, 0.975))
        row = {
            "task": task,
            "bodies": args.bodies,
            "paired": p,
            "updates": args.updates,
            "seed": args.seed,
            "controllers_fast": n_f,
            "ratio": stats["ratio"],
            "ratio_ci99": stats["ratio_ci99"],
            "ratio_ok": stats["ratio_ok"],
            "median_abs_FE": stats["median_abs_FE"],
            "median_abs_NE": stats["median_abs_NE"],
            "spearman_FE": rho_f,
            "spearman_NE": rho_n,
            "spearman_ok": bool(rho_f >= min(0.9, rho_n - 0.05)),
            "mean_exact_return_fast_trained": float(np.mean(r_fe[idx_f])),
            "mean_exact_return_exact_trained": float(np.mean(r_ee)),
            "paired_diff_mean": float(diff.mean()),
            "paired_diff_ci95": [float(lo), float(hi)],
            "train_fitness_fast_paired": fit_f[idx_f].tolist(),
            "train_fitness_exact_paired": fit_e.tolist(),
            "train_seconds_fast": round(sec_f, 1),
            "train_seconds_exact": round(sec_e, 1),
            "seconds": round(time.perf_counter() - t0, 1),
            "machine": machine_name(),
            "commit": commit(),
            "command": "python benchmarks/fast_training.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        }
        print(
            f"{task}: 5c rule {'ok' if row['ratio_ok'] else 'FAIL'} ratio {row['ratio']:.3g} "
            f"ci [{row['ratio_ci99'][0]:.3g}, {row['ratio_ci99'][1]:.3g}]  spearman F {rho_f:.3f} N {rho_n:.3f} "
            f"{'ok' if row['spearman_ok'] else 'FAIL'}  fast-trained minus exact-trained (exact return) "
            f"{row['paired_diff_mean']:+.3f} ci95 [{lo:+.3f}, {hi:+.3f}]  {row['seconds']:.0f}s",
            flush=True,
        )
        if not args.no_record:
            write_result("fast_training", row, ("task", "bodies", "paired", "updates", "seed"))
        out.append(row)
    return {"rows": out}


if __name__ == "__main__":
    main()
