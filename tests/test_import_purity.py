"""Importing misco_jax changes nothing in the user's process, and float64 code still gets float64."""

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _modules():
    """Every module of misco_jax (namespace packages included) and of experiments, by file."""
    names = []
    for top in ("misco_jax", "experiments"):
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def _fresh(code: str) -> subprocess.CompletedProcess:
    """`code` in a fresh interpreter with JAX's defaults: no XLA_FLAGS, no JAX_* variables."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS" and not k.startswith("JAX_")}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_importing_any_module_changes_no_setting_and_starts_no_backend():
    modules = _modules()
    assert "misco_jax.algorithms.misco" in modules and "misco_jax.rl.networks" in modules
    code = f"""
import importlib, json, os
before = dict(os.environ)
for name in {modules!r}:
    importlib.import_module(name)
import jax
from jax._src import xla_bridge  # private, so only the test reads it
changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k))
print(json.dumps(dict(x64=bool(jax.config.jax_enable_x64), changed=changed, backends=sorted(xla_bridge._backends))))
"""
    out = _fresh(code)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, f"importing printed: {out.stdout[:2000]}"  # e.g. "Failed to import warp"
    assert "warning" not in out.stderr.lower() and "failed to import" not in out.stderr.lower(), out.stderr[-2000:]
    got = json.loads(lines[0])
    assert got == {"x64": False, "changed": [], "backends": []}


def test_float64_code_keeps_float64_with_x64_off():
    """The simulator's state, the normalisers, the pool and the GP stay float64 in a process where x64
    is off, also through the caller's own jit and vmap; float32 networks stay float32."""
    code = """
import jax, jax.numpy as jnp, numpy as np, json
import misco_jax
from misco_jax.rl.normalize import init_rms, update_rms
from misco_jax.algorithms.pool import empty_pool, add_to_pool
from misco_jax.models import gp
from misco_jax.rl import networks
assert not jax.config.jax_enable_x64
env = misco_jax.make("Walker-v0")
body = np.full((5, 5), 3)
params = env.make_params(body)
obs, state = env.reset(jax.random.PRNGKey(0), params)
step = jax.jit(env.step)
obs, state, reward, *_ = step(jax.random.PRNGKey(1), state, np.ones(env.action_size), params)
batch = env.make_batch_params([body, body])
keys = jax.random.split(jax.random.PRNGKey(0), 2)
vobs, vstate = jax.jit(jax.vmap(env.reset, in_axes=(0, env.batch_axes())))(keys, batch)
rms = update_rms(init_rms((3,)), np.ones((4, 3)))
pool = add_to_pool(empty_pool(1, 4), 0, np.full((1, 5, 5), 3), np.array([0.1]), 0)
theta = gp.make_theta(1.0, 2.0, 0.1)
rep = misco_jax.replay("Walker-v0", body, np.ones((3, int(params.body.n_actuators))))
pol = networks.init_policy(jax.random.PRNGKey(0), env.obs_mask(params), env.action_mask(params))
print(json.dumps(dict(x64=bool(jax.config.jax_enable_x64), pos=str(state.sim.pos.dtype), obs=str(obs.dtype),
      reward=str(reward.dtype), vpos=str(vstate.sim.pos.dtype), rms=str(rms.mean.dtype), pool=str(pool.fitness.dtype),
      theta=str(theta.dtype), replay=str(rep["robot_pos"].dtype), policy=str(pol["mean"]["w"].dtype))))
"""
    out = _fresh(code)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got == {
        "x64": False,
        "pos": "float64",
        "obs": "float64",
        "reward": "float64",
        "vpos": "float64",
        "rms": "float64",
        "pool": "float64",
        "theta": "float64",
        "replay": "float64",
        "policy": "float32",
    }


def test_configure_sets_only_what_it_is_asked_for():
    code = """
import os, json, jax
import misco_jax
misco_jax.configure(host_devices=3)
first = os.environ["XLA_FLAGS"]
misco_jax.configure(host_devices=5)  # the first choice (or the user's XLA_FLAGS) wins
print(json.dumps(dict(first=first, second=os.environ["XLA_FLAGS"], x64=bool(jax.config.jax_enable_x64),
                      devices=jax.device_count())))
"""
    out = _fresh(code)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert "--xla_force_host_platform_device_count=3" in got["first"] and got["second"] == got["first"]
    assert got["x64"] is False and got["devices"] == 3


def _import_graph() -> dict:
    """{module: the misco_jax modules it imports}, from every import statement (function-level too)."""
    import ast

    root = pathlib.Path(__file__).resolve().parent.parent
    mods = {}
    for path in (root / "misco_jax").rglob("*.py"):
        name = ".".join(path.relative_to(root).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = path
    graph = {}
    for name, path in mods.items():
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = {d for d in out if d in mods and d != name}
    return graph


def test_no_import_circle():
    """Imports flow one way: no module reaches itself through the modules it imports, at module level
    or inside functions (a lazy import hides a circle, it does not remove it)."""
    graph = _import_graph()
    assert "misco_jax.sim.physics" in graph["misco_jax.envs.env"]  # the graph is read at all
    state, circles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                circles.append(" -> ".join(stack[stack.index(d) :] + [d]))
            elif d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not circles, circles


def test_command_lines_configure_the_process_only_as_commands():
    """`experiments.X.main()` called from Python leaves the caller's process as it was: the process
    options (compilation cache, host devices, global x64) are set under `if __name__ == "__main__"`
    only, and main() runs its host code under a scoped x64 (with_x64)."""
    import ast

    root = pathlib.Path(__file__).resolve().parent.parent / "experiments"
    checked = 0
    for path in sorted(root.glob("*.py")):
        tree = ast.parse(path.read_text())
        # joining a jax.distributed job (sweep's --coordinator) is a process-level act the caller asks for
        for fn in (n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name != "start_distributed"):
            calls = {ast.unparse(c.func) for c in ast.walk(fn) if isinstance(c, ast.Call)}
            bad = {c for c in calls if c.split(".")[-1] in ("configure", "configure_command_line")}
            bad |= {c for c in calls if c.endswith("config.update") or c == "jax.distributed.shutdown"}
            assert not bad, f"{path.name}: {fn.name}() calls {bad}; set process options under __main__ only"
            if fn.name == "main":
                checked += 1
    assert checked >= 4  # run, sweep, train, report
    # and in a fresh process: main() of the report (an empty folder: it returns 2) changes no setting
    code = (
        "import json, os, tempfile, jax\n"
        "from experiments import report\n"
        "before = (jax.config.jax_enable_x64, os.environ.get('XLA_FLAGS'), jax.config.jax_compilation_cache_dir)\n"
        "d = tempfile.mkdtemp()\n"
        "assert report.main([d, '--out', os.path.join(d, 'r')]) == 2\n"
        "after = (jax.config.jax_enable_x64, os.environ.get('XLA_FLAGS'), jax.config.jax_compilation_cache_dir)\n"
        "assert before == after, (before, after)\n"
        "print('OK')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=root.parent, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), proc.stdout + proc.stderr
