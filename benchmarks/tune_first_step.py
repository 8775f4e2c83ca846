"""The first tuning step of `anfc tune`, from a cold cache and from a warm one.

Runs `anfc tune sweeps/tune_rivals_anfc.toml` (each tree's own copy of the config) twice in
fresh processes with one cache directory: first empty (cold: trace, lower, compile, run), then
again, twice (warm: what JAX's compilation cache and the export cache serve), once per host
device count (``--host-devices``: 1, `anfc tune`'s default, and 2, the batch sharded over two
host devices, one per core here). Every run trains 1024
plants (``--set batch.train=1024``) for 2 steps of one 1 s stage, the config's first horizon,
and skips the evaluation. Per run it reports:

- ``first_step_s``: the first optimisation step's wall time, as the run's history.csv has it
  (``wall_s``: from the step's start to its end, gradient, optimiser update and bookkeeping);
- ``startup_s``: from launching the process to the first step's start (imports, config,
  plant batches, the first validation of the start gains);
- ``to_first_step_end_s``: the two together; ``second_step_s``: the second step (it ends the
  stage, so it validates too); ``process_s``: the whole process.

``--base DIR`` also runs another tree (say a git worktree of an earlier commit) the same way,
side by side, with the same Python. Writes benchmarks/tune_first_step.json.

  python benchmarks/tune_first_step.py --base /tmp/base79
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "sweeps/tune_rivals_anfc.toml"
OVERRIDES = ("batch.train=1024", "stages=[{duration = 1.0, steps = 2, transient = 0.2}]")

# Runs `anfc` (`anfc_jax.cli.main`) in this process after wrapping the progress bar, so that the
# first `update` (right after the first step's history row is written) stamps the wall clock.
DRIVER = r"""
import json, sys, time
import anfc_jax.experiment as ex

stamps = []
make = ex.progress

def progress(*a, **k):
    bar = make(*a, **k)
    update = bar.update

    def stamped(n=1):
        if n and not stamps:
            stamps.append(time.time())
        return update(n)

    bar.update = stamped
    return bar

ex.progress = progress
from anfc_jax.cli import main

rc = main(sys.argv[2:])
json.dump({"rc": rc, "first_step_end": stamps[0] if stamps else None}, open(sys.argv[1], "w"))
"""


def run_once(tree: Path, cache: Path, out: Path, host_devices: int) -> dict:
    """One `anfc tune` process in `tree`; its times (s)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("XLA_FLAGS", None)
    stamp = out / "stamp.json"
    argv = ["--cache-dir", str(cache), "--host-devices", str(host_devices),
            "tune", CONFIG, "--out", str(out), "--quiet", "--no-evaluate"]  # fmt: skip
    for o in OVERRIDES:
        argv += ["--set", o]
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(stamp), *argv], cwd=tree, env=env,
                          capture_output=True, text=True)  # fmt: skip
    t1 = time.time()
    if proc.returncode != 0:
        raise RuntimeError(f"anfc tune in {tree} failed:\n{proc.stderr[-3000:]}")
    end = json.loads(stamp.read_text())["first_step_end"]
    with open(out / "history.csv") as f:
        first, second = list(csv.DictReader(f))[:2]
    step = float(first["wall_s"])
    return {
        "first_step_s": round(step, 3),
        "startup_s": round(end - step - t0, 3),
        "to_first_step_end_s": round(end - t0, 3),
        "second_step_s": round(float(second["wall_s"]), 3),
        "process_s": round(t1 - t0, 3),
        "loss": float(first["loss"]),
    }


def commit(tree: Path) -> str:
    """The tree's commit (with '+dirty' when it has changes)."""

    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(tree), *a], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--", "anfc_jax")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def jax_version() -> str:
    """The JAX version of this Python (the one every run uses)."""
    from importlib.metadata import version

    return version("jax")


def bench_tree(tree: Path, host_devices: int) -> dict:
    """Cold, then warm twice, in fresh processes sharing one new cache directory."""
    with tempfile.TemporaryDirectory(prefix="anfc-first-step-") as tmp:
        cache = Path(tmp) / "cache"
        rows = {}
        for phase in ("cold", "warm", "warm_again"):
            out = Path(tmp) / phase
            out.mkdir()
            rows[phase] = run_once(tree, cache, out, host_devices)
            print(f"{tree} [{commit(tree)}] {host_devices} dev {phase}: {rows[phase]}",
                  flush=True)  # fmt: skip
        exports = sorted((cache / "exports").glob("*.jaxexport"))
        rows["export_cache_entries"] = len(exports)
    label = "." if tree == ROOT else str(tree)  # this repository, wherever it is checked out
    return {"tree": label, "commit": commit(tree), "host_devices": host_devices, **rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--base", type=Path, help="another tree to run the same way (a baseline)")
    p.add_argument("--host-devices", type=int, nargs="+", default=[1, 2],
                   help="host device counts to run (anfc --host-devices)")  # fmt: skip
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "tune_first_step.json")
    args = p.parse_args(argv)
    trees = [ROOT] + ([args.base.resolve()] if args.base else [])
    result = {
        "config": CONFIG,
        "overrides": list(OVERRIDES),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax_version(),
        },  # fmt: skip
        "runs": [bench_tree(tree, n) for n in args.host_devices for tree in trees],
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
