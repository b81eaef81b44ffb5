"""Run the commands that README.md, CONTRIBUTING.md and docs/*.md show, as a reader would.

    python .ci/doc_commands.py            # every block marked `here` (CI runs this: each under a minute)
    python .ci/doc_commands.py --all      # also the blocks marked `slow` (minutes each)
    python .ci/doc_commands.py --list     # what is marked how

Every fenced ```bash or ```python block must follow a marker line:
- `<!-- run: here -->`: runs here in under a minute;
- `<!-- run: slow -->`: runs here, but takes longer (only with --all; otherwise its commands parse);
- `<!-- run: parse -->`: cannot run here (a GPU install, the EvoGym build, a paper-scale run): each
  `python -m experiments.X` command is parsed by that module's own `build_parser()` and each script
  gets `--help`, so a renamed or removed flag still fails.
A block without a marker fails the check. Python blocks of one file run in order in one namespace
(a later block may use an earlier one's names); shell blocks run with bash. Everything runs in a
temporary folder with the repository on PYTHONPATH, so nothing lands in the checkout.
"""

from __future__ import annotations

import argparse
import glob
import importlib
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MARK = re.compile(r"<!--\s*run:\s*(here|slow|parse)\s*-->")
FENCE = re.compile(r"^(\s*)```(bash|python|sh)\s*$")


def doc_files() -> list[str]:
    return [os.path.join(ROOT, "README.md"), os.path.join(ROOT, "CONTRIBUTING.md")] + sorted(
        glob.glob(os.path.join(ROOT, "docs", "*.md"))
    )


def blocks(path: str) -> list[dict]:
    """The fenced shell and python blocks of a Markdown file, each with its marker (None if missing)."""
    lines = open(path).read().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        prev = next((lines[k] for k in range(i - 1, -1, -1) if lines[k].strip()), "")
        mark = MARK.search(prev)
        body = "\n".join(line[len(indent) :] if line.startswith(indent) else line for line in lines[i + 1 : j])
        out.append(
            {
                "file": os.path.relpath(path, ROOT),
                "line": i + 1,
                "lang": lang,
                "code": body,
                "mark": mark.group(1) if mark else None,
            }
        )
        i = j + 1
    return out


def _commands(code: str) -> list[list[str]]:
    """Shell lines as argument lists (continuations joined, comments and `&&` chains split)."""
    text = re.sub(r"\\\n\s*", " ", code)
    out = []
    for line in text.splitlines():
        line = line.split(" #")[0].strip()
        if not line or line.startswith("#"):
            continue
        for part in line.split("&&"):
            out.append(shlex.split(part.strip()))
    return out


def parse_only(block: dict, env: dict, cwd: str) -> None:
    """Check that each python command of a block parses, without running it."""
    for argv in _commands(block["code"]):
        if argv[:2] == ["python", "-m"] and argv[2].startswith("experiments."):
            module = importlib.import_module(argv[2])
            parser = module.build_parser()
            parser.parse_args(argv[3:])  # exits non-zero on an unknown or invalid flag
        elif argv and argv[0] == "python" and len(argv) > 1 and argv[1].endswith(".py"):
            script = os.path.join(ROOT, argv[1])
            if os.path.exists(script):
                subprocess.run(
                    [sys.executable, script, *argv[2:], "--help"], cwd=cwd, env=env, check=True, capture_output=True
                )


def run_block(block: dict, namespace_file: str, env: dict, cwd: str) -> None:
    if block["lang"] == "python":
        with open(namespace_file, "a") as fh:
            fh.write(block["code"] + "\n")
        subprocess.run([sys.executable, namespace_file], cwd=cwd, env=env, check=True)
    else:
        code = block["code"].replace("pip install -e .", f"pip install -e {shlex.quote(ROOT)}")
        code = re.sub(r"\bpython\b", shlex.quote(sys.executable), code)
        subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=cwd, env=env, check=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--all", action="store_true", help="also run the blocks marked slow")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args(argv)
    found = [b for f in doc_files() for b in blocks(f)]
    unmarked = [f"{b['file']}:{b['line']}" for b in found if b["mark"] is None]
    if args.list or unmarked:
        for b in found:
            print(f"{b['mark'] or 'UNMARKED':6s} {b['file']}:{b['line']} ({b['lang']})")
    if unmarked:
        print("blocks without a `<!-- run: here|slow|parse -->` marker: " + ", ".join(unmarked))
        return 1
    if args.list:
        return 0
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, ROOT)
        for name in ("tests", "benchmarks"):  # commands name the shipped cases and scripts by relative path
            os.symlink(os.path.join(ROOT, name), os.path.join(tmp, name))
        for f in sorted({b["file"] for b in found}):
            namespace = os.path.join(tmp, os.path.basename(f).replace(".md", "_blocks.py"))
            for b in (b for b in found if b["file"] == f):
                run = b["mark"] == "here" or (b["mark"] == "slow" and args.all)
                t0 = time.perf_counter()
                try:
                    if run:
                        run_block(b, namespace, env, tmp)
                    elif b["lang"] == "python":
                        compile(b["code"], f"{b['file']}:{b['line']}", "exec")  # at least it parses
                    else:
                        parse_only(b, env, tmp)
                except (subprocess.CalledProcessError, SystemExit, SyntaxError) as e:
                    failed.append(f"{b['file']}:{b['line']}")
                    print(f"FAILED {b['file']}:{b['line']}: {e}", flush=True)
                    continue
                print(
                    f"{'ran   ' if run else 'parsed'} {b['file']}:{b['line']} ({b['mark']}, "
                    f"{time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    if failed:
        print("failed: " + ", ".join(failed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
