"""Runs: presets, configs and run directories (checkpoints, evaluations, pool, artefacts), shared by
the command lines (`experiments.run`, `experiments.sweep`) and by research code that drives a run itself.

A run directory holds config.json (the settings, checked on --resume), evaluations.jsonl (one line per
trained body), pool.npz, checkpoints/ (orbax, data only), best/ (the best body per task: a picture, its
controller and a GIF) and plots/."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys

import jax
import numpy as np

import misco_jax
from misco_jax.algorithms import registry
from misco_jax.algorithms.misco import ALGOS as MISCO_ALGOS
from misco_jax.algorithms.eda import GROUPS
from misco_jax.envs.tasks import ALIASES, TASKS
from misco_jax.io import atomic_write_bytes, atomic_write_json
from misco_jax.rl.config import PPOConfig
from misco_jax.sim import PHYSICS
from misco_jax.rl.controller import LoadedController, actor_action, load_controller, save_controller

PRESETS = {
    "paper": dict(pop_size=25, generations=40, ppo=PPOConfig()),
    "smoke": dict(pop_size=6, generations=4, ppo=PPOConfig(num_updates=10)),
    "tiny": dict(
        pop_size=3,
        generations=2,
        vae_updates_low=2,
        vae_updates_high=4,
        max_draws=30,
        ppo=PPOConfig(num_envs=2, num_steps=16, num_minibatches=2, update_epochs=1, num_updates=2, eval_interval=1000),
    ),
}
# the CPU study's budget (experiments/study.py): 100 evaluations per task of 20 PPO updates, every algorithm
PRESETS["study-cpu"] = dict(pop_size=10, generations=10, ppo=PPOConfig(num_updates=20))
PRESET_TASKS = {"paper": "g1", "smoke": "Walker-v0", "tiny": "g1", "study-cpu": "g1"}
FORMAT = 1  # run-directory layout version, checked on --resume
FAILURE_POLICY = (
    "a training that fails (a non-finite loss, controller parameter or return) is logged as fitness "
    "null with failed: true, kept in the pool as NaN, ranked below every real evaluation by every "
    "algorithm (never selected, an elite, a survivor or a GP point while a real one exists) and "
    "left out of every metric"
)


# Settings that change what an algorithm does (the paper's readings of MISCO): the default (the authors'
# code) first, then the alternatives, and what they mean. A run with another value is another method,
# which the report keeps apart; algorithms without the setting ignore it.
ALGORITHM_FLAG_CHOICES = {
    "selection": (
        ("code", "paper"),
        "MISCO: A-B balancing as coded (default) or the paper's fixed alpha = 0.7 with softmax(f)",
    ),
    "nca_update": (("residual", "concat"), "MISCO's NCA update: the code's residual (default) or the paper's eq. 5"),
    "attention_mask": (
        ("code", "local"),
        "MISCO-attention: the code's inverted mask (default) or the paper's neighbourhood",
    ),
}
ALGORITHM_FLAGS = {k: choices[0] for k, (choices, _) in ALGORITHM_FLAG_CHOICES.items()}


def add_algorithm_flags(parser) -> None:
    """--selection, --nca-update, --attention-mask on a command line's argparse parser."""
    for name, (choices, text) in ALGORITHM_FLAG_CHOICES.items():
        parser.add_argument("--" + name.replace("_", "-"), choices=choices, default=choices[0], help=text)


def algorithm_flags(args) -> dict:
    """The algorithm flags of parsed arguments, as build_config's keywords."""
    return {name: getattr(args, name) for name in ALGORITHM_FLAG_CHOICES}


def changed_flags(config: dict) -> dict:
    """The algorithm flags a config (as a dict) sets away from their defaults, by CLI name (e.g. nca-update)."""
    return {
        k.replace("_", "-"): config[k] for k, default in ALGORITHM_FLAGS.items() if k in config and config[k] != default
    }


def method_label(algo: str, config: dict) -> str:
    """The method a run belongs to: its algorithm, plus every algorithm flag it set away from the default,
    e.g. "misco-a [selection=paper]"."""
    changed = changed_flags(config)
    return f"{algo} [{', '.join(f'{k}={v}' for k, v in changed.items())}]" if changed else algo


def parse_tasks(text: str) -> tuple[str, ...]:
    if text in GROUPS:
        return GROUPS[text]
    tasks = tuple(ALIASES.get(t.strip(), t.strip()) for t in text.split(",") if t.strip())
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        raise ValueError(
            f"unknown task(s) {bad or text!r}; use a group ({', '.join(GROUPS)}) or tasks from: "
            + ", ".join(sorted(TASKS))
        )
    return tasks


def preset_fields(algo: str, preset: str, generations=None) -> dict:
    """The preset's settings for one algorithm: the common ones, then the algorithm's own overrides."""
    fields = dict(PRESETS[preset])
    if algo not in MISCO_ALGOS:
        import importlib

        fields.update(
            getattr(importlib.import_module(registry.BASELINES[algo]), "PRESET_OVERRIDES", {}).get(preset, {})
        )
    if generations is not None:
        fields["generations"] = generations
    return fields


def build_config(algo: str, tasks: str, preset: str, generations=None, physics: str = "fast", **flags):
    """The algorithm's config; flags it has no field for (MISCO's --selection for GA, say) are ignored.
    `physics` is the simulator its PPO trains in (PPOConfig.physics)."""
    fields = preset_fields(algo, preset, generations)
    fields["ppo"] = dataclasses.replace(fields["ppo"], physics=physics)
    return registry.make_config(algo, tasks=parse_tasks(tasks), **fields, **flags)


def add_physics_flag(parser) -> None:
    parser.add_argument(
        "--physics",
        choices=PHYSICS,
        default=None,
        help="the simulator PPO trains in: fast (default for a new run) or exact (EvoGym's float64 "
        "bits, slower); --resume keeps the run's own (exact for runs from before this flag)",
    )


def recorded_physics(out: str, requested):
    """The physics of a run: `requested` where given, else the one its config.json records (a run from
    before the field existed trained in exact), else fast for a new run."""
    if requested is not None:
        return requested
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        return "fast"
    with open(path) as fh:
        return _saved_physics(json.load(fh))


def _saved_physics(saved: dict) -> str:
    return saved.get("config", {}).get("ppo", {}).get("physics", "exact")


def config_record(config, preset: str, seed: int) -> dict:
    rec = json.loads(
        json.dumps(dataclasses.asdict(config), default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    )
    return {"format": FORMAT, "preset": preset, "seed": seed, "config": rec}


def default_out(algo: str, tasks: str, config, seed: int) -> str:
    name = tasks if tasks in GROUPS else "-".join(t.split("-")[0].lower() for t in config.tasks)
    return os.path.join("runs", f"{algo}-{name}-seed{seed}")


# ------------------------------------------------------------------------------------------- run directory
def real_fitness(rows) -> list[float]:
    """The fitness of the rows that are real evaluations (a failed training logs fitness null)."""
    return [float(r["fitness"]) for r in rows if r.get("fitness") is not None and np.isfinite(r["fitness"])]


class RunDir:
    def __init__(self, path: str):
        self.path = path
        self.ckpt = os.path.join(path, "checkpoints")

    def file(self, *parts) -> str:
        return os.path.join(self.path, *parts)

    def manager(self):
        """The checkpoint manager. In a multi-process job each process acts alone (orbax's
        `active_processes` is just this one), so process 0 saves without cross-process barriers and every
        process reads the shared folder by itself: no barrier can wait on a process that never saves."""
        import orbax.checkpoint as ocp

        options = ocp.CheckpointManagerOptions(max_to_keep=2)
        if jax.process_count() > 1:
            me = jax.process_index()
            options = ocp.CheckpointManagerOptions(
                max_to_keep=2,
                multiprocessing_options=ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me}),
            )
        return ocp.CheckpointManager(os.path.abspath(self.ckpt), options=options)

    def save_state(self, state) -> None:
        import orbax.checkpoint as ocp

        if jax.process_count() > 1:
            if jax.process_index() != 0:  # every process holds the same state; process 0 writes it
                return
            state = jax.device_get(state)  # host arrays: orbax refuses single-device arrays across processes
        mgr = self.manager()
        mgr.save(int(state.generation), args=ocp.args.StandardSave(state), force=True)
        mgr.wait_until_finished()
        mgr.close()

    def load_state(self, template):
        import orbax.checkpoint as ocp

        mgr = self.manager()
        step_ = mgr.latest_step()
        if step_ is None:
            raise RuntimeError(f"{self.ckpt}: no checkpoint to resume from")
        if jax.process_count() > 1:
            template = jax.device_get(template)  # restored as host arrays, as process 0 saved them
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            state = mgr.restore(step_, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises many types for truncated or foreign files
            raise RuntimeError(
                f"{self.ckpt}/{step_}: checkpoint is corrupt or from an incompatible run "
                f"({type(e).__name__}: {str(e)[:300]}); nothing was changed"
            ) from None
        finally:
            mgr.close()
        if int(state.generation) != step_:
            raise RuntimeError(f"{self.ckpt}/{step_}: checkpoint holds generation {int(state.generation)}")
        return state

    def read_evaluations(self, before_generation: int) -> list[dict]:
        rows = []
        path = self.file("evaluations.jsonl")
        if os.path.exists(path):
            with open(path) as fh:
                for line in fh:
                    try:
                        row = json.loads(line)
                    except ValueError:
                        continue  # a line cut by a kill; its generation is redone
                    if row.get("generation", 1 << 30) < before_generation:
                        rows.append(row)
        return rows

    def write_evaluations(self, rows: list[dict]) -> None:
        atomic_write_bytes(self.file("evaluations.jsonl"), "".join(json.dumps(r) + "\n" for r in rows).encode())


def write_pool(run: RunDir, state, tasks) -> None:
    import io

    pool = state.pool
    buf = io.BytesIO()
    np.savez(
        buf,
        tasks=np.asarray(tasks),
        bodies=np.asarray(pool.bodies),
        fitness=np.asarray(pool.fitness),
        generation=np.asarray(pool.generation),
        count=np.asarray(pool.count),
    )
    atomic_write_bytes(run.file("pool.npz"), buf.getvalue())


# ------------------------------------------------------------------------------------------- artefacts
@functools.cache
def _episode_program(task: str, physics: str = "fast"):
    """One compiled deterministic episode of a padded actor in `task`: every step's positions and flags.

    Shared by every body and controller of the task (they are data), so one compile per task and physics."""
    env = misco_jax.make(task, physics=physics)

    def episode(key, params, actor):
        obs, state = env.reset(key, params)

        def step(carry, _):
            obs, state = carry
            obs, state, reward, terminated, _ = env.step_no_reset(state, actor_action(actor, obs), params)
            return (obs, state), (state.sim.pos, reward, terminated)

        _, (pos, reward, terminated) = jax.lax.scan(step, (obs, state), None, length=env.max_steps)
        return state.sim.pos, pos, reward, terminated

    return env, jax.jit(episode)


def rollout_frames(task: str, controller: LoadedController, every: int = 4, physics: str = "fast"):
    """A deterministic episode of the controller in misco-jax: positions every `every` steps, up to the
    termination (one compiled scan; the in-graph float32 actor may round differently from the numpy one,
    which matters to a picture no more than to EvoGym's own renderer), and the episode's return."""
    env, episode = _episode_program(task, physics)
    params = env.make_params(controller.body)
    actor = controller.padded_actor(env.obs_mask(params), env.action_size)
    start, pos, reward, terminated = jax.device_get(episode(jax.random.PRNGKey(2), params, actor))
    ended = np.flatnonzero(terminated)
    length = int(ended[0]) + 1 if ended.size else env.max_steps
    keep = [t for t in range(length) if t % every == every - 1 or t == length - 1]
    frames = np.concatenate([np.asarray(start)[None], np.asarray(pos)[keep]])
    cells = np.asarray(params.body.cell_points)  # robot cells first, movable objects after the capacity
    robot_cells = cells[: int(np.count_nonzero(controller.body))]
    t_polys = np.asarray(env.terrain.points[0])[np.asarray(env.terrain.cell_points)]
    return frames, robot_cells, cells[env.capacity.cells :], t_polys, float(np.sum(reward[:length]))


def write_artefacts(run: RunDir, config, rows: list[dict]) -> list[dict]:
    from misco_jax import metrics, viz

    summary = []
    curves_best, curves_cfta, kdes = {}, {}, {}
    for task in config.tasks:
        task_rows = [r for r in rows if r["task"] == task and r.get("fitness") is not None]  # failures excluded
        if not task_rows:
            continue
        fitness = np.asarray([r["fitness"] for r in task_rows])
        best_i = int(np.argmax(fitness))
        best_body = np.asarray(task_rows[best_i]["body"])
        viz.save_body_png(best_body, run.file("best", f"{task}.png"), title=f"{task}: {fitness[best_i]:.3f}")
        ctrl_path = run.file("best", f"{task}.npz")
        physics = config.ppo.physics
        rescore = {}
        if os.path.exists(ctrl_path):
            # the best controller's deterministic episode in the run's physics and again in exact
            ctrl = load_controller(ctrl_path)
            frames, robot_cells, other_cells, t_polys, ret = rollout_frames(task, ctrl, physics=physics)
            viz.save_rollout_gif(
                frames, ctrl.body, robot_cells, other_cells, t_polys, run.file("best", f"{task}.gif"), title=task
            )
            exact_ret = ret if physics == "exact" else rollout_frames(task, ctrl, physics="exact")[-1]
            rescore = {"episode": ret, "episode_exact": exact_ret}
        n = np.arange(1, len(fitness) + 1)
        curves_best[task] = (n, metrics.best_so_far(fitness))
        curves_cfta[task] = (n, metrics.cfta(fitness))
        kdes[task] = metrics.fitness_kde(fitness)
        summary.append(
            {
                "task": task,
                "evaluations": len(fitness),
                "best": float(fitness[best_i]),
                "mean": float(np.mean(fitness)),
                "best_body": best_body.tolist(),
                "physics": physics,
                **rescore,
            }
        )
    viz.plot_curves(curves_best, run.file("plots", "best_fitness.png"), "best fitness", title=config.algo)
    viz.plot_curves(curves_cfta, run.file("plots", "cfta.png"), "CFTA (mean fitness so far)", title=config.algo)
    viz.plot_curves(kdes, run.file("plots", "kde.png"), "density", xlabel="fitness", title=config.algo)
    return summary


def print_summary(summary: list[dict], seconds: float) -> None:
    """The run's table: per task its best and mean fitness (in the run's physics) and the best saved
    controller's deterministic episode return in that physics and re-scored in exact."""
    print(
        "\n| task | physics | evaluations | best fitness | mean fitness (CFTA) | best's episode | same in exact "
        "| best body |",
        file=sys.stderr,
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |", file=sys.stderr)
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    for s in summary:
        body = "/".join("".join(str(v) for v in row) for row in s["best_body"])
        print(
            f"| {s['task']} | {s.get('physics', 'exact')} | {s['evaluations']} | {s['best']:.4f} | {s['mean']:.4f} "
            f"| {fmt(s.get('episode'))} | {fmt(s.get('episode_exact'))} | {body} |",
            file=sys.stderr,
        )
    print(f"({seconds:.0f} s)", file=sys.stderr)


# ------------------------------------------------------------------------------------------- one run
class RunError(RuntimeError):
    """A run directory that cannot be started or resumed as asked; the message says why."""


class Run:
    """One run's bookkeeping (checkpoints, evaluations, pool, artefacts), shared by run and sweep.

    write=False (the other processes of a multi-host sweep): only the checkpoint, which orbax saves
    collectively, is touched; process 0 writes everything else."""

    def __init__(self, out: str, config, preset: str, seed: int, resume: bool, write: bool = True):
        self.dir, self.config, self.seed, self.write = RunDir(out), config, seed, write
        self.algo = registry.make_algorithm(config)
        self.record = config_record(config, preset, seed)
        run = self.dir
        if resume:
            if not os.path.exists(run.file("config.json")):
                raise RunError(f"--resume: {out} holds no run (no config.json)")
            with open(run.file("config.json")) as fh:
                saved = json.load(fh)
            if isinstance(saved.get("config", {}).get("ppo"), dict):  # written before PPOConfig.physics: exact
                saved["config"]["ppo"].setdefault("physics", _saved_physics(saved))
            if saved != self.record:
                diff = sorted(
                    k
                    for k in set(saved.get("config", {})) | set(self.record["config"])
                    if saved.get("config", {}).get(k) != self.record["config"].get(k)
                )
                extra = [k for k in ("format", "preset", "seed") if saved.get(k) != self.record.get(k)]
                raise RunError(
                    f"--resume: {out} was started with different settings ({', '.join(extra + diff)}); "
                    "pass the same flags, or choose another --out"
                )
            template = self.algo.init(jax.random.PRNGKey(seed))
            ckpt = os.path.isdir(run.ckpt) and os.listdir(run.ckpt)
            self.state = run.load_state(template) if ckpt else template
        else:
            # only the writer checks: in a multi-process sweep process 0 may already have written it
            if write and os.path.exists(run.file("config.json")):
                raise RunError(f"{out} already holds a run; use --resume to continue it or choose another --out")
            if write:
                os.makedirs(out, exist_ok=True)
                atomic_write_json(run.file("config.json"), self.record)
            self.state = self.algo.init(jax.random.PRNGKey(seed))
        self.rows = run.read_evaluations(int(self.state.generation))
        if write:
            run.write_evaluations(self.rows)

    @property
    def done(self) -> bool:
        return self.algo.done(self.state)

    def evaluations(self) -> int:
        return sum(self.algo.evaluations(self.state).values())

    def record_generation(self, state, report) -> str:
        """Log one generation's results, then checkpoint; returns a one-line progress message."""
        gen, run = report["generation"], self.dir
        for task, rep in report["tasks"].items():
            previous = real_fitness(r for r in self.rows if r["task"] == task)
            per_body = rep.get("seconds", 0.0) / max(len(rep["bodies"]), 1)
            fallback = int(rep.get("from_random", 0))  # filled by EvoGym's random sampler: the proposal fell short
            for body, fit in zip(rep["bodies"], rep["fitness"]):
                failed = not np.isfinite(fit)
                self.rows.append(
                    {
                        "task": task,
                        "generation": gen,
                        "body": np.asarray(body).tolist(),
                        "fitness": None if failed else float(fit),
                        "failed": failed,
                        "seconds": per_body,
                        "fallback": fallback,
                    }
                )
            new = [float(f) for f in rep["fitness"] if np.isfinite(f)]
            if (
                self.write
                and rep.get("best_controller") is not None
                and new
                and (not previous or max(new) > max(previous))
            ):
                save_controller(run.file("best", f"{task}.npz"), rep["best_controller"])
            n_failed = len(rep["fitness"]) - len(new)
            if n_failed:
                print(
                    f"{self.algo.config.algo} {task} generation {gen}: {n_failed} trainings failed (a non-finite "
                    "loss, parameter or return); they rank below every real evaluation",
                    file=sys.stderr,
                )
            if rep.get("contact_overflow"):
                print(
                    f"warning: {self.algo.config.algo} {task} generation {gen}: {rep['contact_overflow']} bodies "
                    "overflowed a contact buffer during training",
                    file=sys.stderr,
                )
        if self.write:
            run.write_evaluations(self.rows)
            write_pool(run, state, self.config.tasks)
        run.save_state(state)
        self.state = state
        best = {
            t: max(real_fitness(r for r in self.rows if r["task"] == t), default=float("nan"))
            for t in self.config.tasks
        }
        model = (
            f"; model {report['model_updates']} updates, loss {report['model_loss']:.1f}"
            if "model_updates" in report
            else ""
        )
        return (
            f"{self.config.algo} generation {gen}: best " + ", ".join(f"{t} {v:.3f}" for t, v in best.items()) + model
        )

    def finish(self) -> list[dict]:
        return write_artefacts(self.dir, self.config, self.rows)


# ------------------------------------------------------------------------------------------- main
