"""`anfc bench`: how fast the closed loop runs, measured honestly and side by side.

Sections (each row of the one table says which):
- throughput: closed-loop scenario-steps per second (batch x steps / wall s, the median of
  `--repeats` timed runs after one warm-up run; XLA compile time reported separately) for every
  combination of controller, dtype, integrator, batch and device count; "all" devices shards the
  batch over every device with a `NamedSharding` (on CPU: forced host devices, one per core);
- numpy: the independent NumPy reference of `benchmarks/numpy_reference.py` on the same batches,
  and each JAX row's speed-up over it;
- grad: value-and-grad time over forward time of a tuning loss (mean squared errors), without
  checkpointing, with `jax.checkpoint` on each step and on 100-step segments;
- memory: peak RSS and XLA's own figure (`compiled.memory_analysis()`) for the forward pass and
  the gradient at two horizons;
- cache: cold compile and warm start of the paper run (`anfc paper`'s simulations) with JAX's
  persistent compilation cache in a fresh directory.
Every measurement runs in a fresh subprocess (`python -m anfc_jax.bench_worker SPEC`), so that
device count, 64-bit mode and peak RSS are each its own. Tests run it at tiny sizes only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from anfc_jax import bench_worker, xla_flags
from anfc_jax.jsonio import dump_json

SECTIONS = ("throughput", "numpy", "grad", "memory", "cache")
COLUMNS = ("tree", "fusion", "kind", "controller", "dtype", "integrator", "batch", "devices",
           "steps", "steps_per_s", "compile_s", "vs_numpy", "detail")  # fmt: skip


def _list(kind: type) -> Any:
    return lambda s: [kind(x) for x in s.split(",") if x]


def register(sub: Any) -> None:
    """Add the `bench` subcommand."""
    p = sub.add_parser(
        "bench",
        help="benchmark the closed loop (throughput, NumPy reference, gradients, memory, cache)",
        description=__doc__.split("\n\n")[0] + " Prints one table; --json writes its rows.",
    )
    p.add_argument("--quick", action="store_true", help="a small subset (about two minutes)")
    p.add_argument("--json", type=Path, default=None, help="write the rows to this JSON file")
    p.add_argument(
        "--sections",
        type=_list(str),
        default=None,
        help=f"comma-separated subset of {','.join(SECTIONS)} (default all)",
    )
    p.add_argument("--controllers", type=_list(str), default=None, help="default anfc,ctm")
    p.add_argument("--dtypes", type=_list(str), default=None, help="default float32,float64")
    p.add_argument(
        "--integrators", type=_list(str), default=None, help="default semi_implicit_euler,rk4"
    )
    p.add_argument("--batches", type=_list(int), default=None, help="default 1,256,4096,16384")
    p.add_argument(
        "--devices",
        type=_list(str),
        default=None,
        help="1 and/or all (default 1,all); all = every device, on CPU one per core",
    )
    p.add_argument("--duration", type=float, default=10.0, help="horizon in s (default 10)")
    p.add_argument("--dt", type=float, default=1e-3, help="time step in s (default 1e-3)")
    p.add_argument("--steps", type=int, default=None, help="steps per run (overrides the budget)")
    p.add_argument(
        "--budget",
        type=float,
        default=4.2e7,
        help="scenario-steps per timed run; bigger batches run shorter horizons "
        "(default 4.2e7: batch 4096 runs the full 10 s; RK4 and float64 a third/half)",
    )
    p.add_argument(
        "--numpy-budget",
        type=float,
        default=1.0e6,
        help="scenario-steps per timed NumPy run (default 1e6)",
    )
    p.add_argument("--repeats", type=int, default=3, help="timed runs per row (median; >= 3)")
    p.add_argument("--grad-batch", type=int, default=256, help="batch of the grad section")
    p.add_argument("--memory-batch", type=int, default=64, help="batch of the memory section")
    p.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="TREE",
        help="also run every measurement with the package in this source tree (e.g. "
        "`git worktree add /tmp/anfc-release v0.1.0`), in the same run, without XLA:CPU "
        "multi-output fusion unless that tree turns it on itself; its rows say tree=baseline",
    )
    p.set_defaults(run=_run)


def plan(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs `anfc bench` makes for its parsed arguments: one spec per worker process (a
    section's kind, its rows or settings), in the order they run."""
    q = args.quick
    sections = args.sections or (["throughput", "numpy", "grad"] if q else list(SECTIONS))
    ctrls = args.controllers or (["anfc"] if q else ["anfc", "ctm"])
    dtypes = args.dtypes or (["float32"] if q else ["float32", "float64"])
    integs = args.integrators or (["semi_implicit_euler"] if q else ["semi_implicit_euler", "rk4"])
    batches = args.batches or ([256, 4096] if q else [1, 256, 4096, 16384])
    devices = args.devices or ["1", "all"]
    horizon = int(round((2.0 if q and args.steps is None else args.duration) / args.dt))
    n_all = bench_worker.all_devices()
    specs: list[dict[str, Any]] = []

    def steps_for(batch: int, dtype: str, integ: str, budget: float) -> int:
        if args.steps is not None:
            return args.steps
        slow = (3.0 if integ == "rk4" else 1.0) * (2.0 if dtype == "float64" else 1.0)
        return max(100, min(horizon, int(budget / slow / batch)))

    common = {"dt": args.dt, "repeats": max(args.repeats, 1)}
    if "throughput" in sections:
        for dev in devices:
            n = 1 if dev == "1" else n_all
            for dtype in dtypes:
                rows = [
                    {"controller": c, "dtype": dtype, "integrator": i, "batch": b, "devices": n,
                     "steps": steps_for(b, dtype, i, args.budget)}
                    for c in ctrls for i in integs for b in batches if b % n == 0
                ]  # fmt: skip
                head = ("anfc", "float32", "semi_implicit_euler", 4096)
                if (
                    not q
                    and args.steps is None
                    and (dtype == "float32")
                    and 4096 % n == 0
                    and head[0] in ctrls
                    and head[2] in integs
                    and 4096 in batches
                ):
                    # the headline configuration once more with sensor noise, a key per scenario
                    rows.append(
                        {
                            "controller": "anfc",
                            "dtype": dtype,
                            "integrator": head[2],
                            "batch": 4096,
                            "devices": n,
                            "noise": "keys",
                            "steps": steps_for(4096, dtype, head[2], args.budget),
                        }
                    )
                if rows:
                    specs.append({"kind": "throughput", "rows": rows, "devices": n, **common})
    if "numpy" in sections:
        rows = [
            {"controller": c, "dtype": d, "integrator": i, "batch": b, "devices": 1,
             "steps": steps_for(b, d, i, args.numpy_budget)}
            for c in ctrls for d in dtypes for i in integs for b in batches if b > 1
            and (i == "semi_implicit_euler" or b == 4096 or len(batches) == 1)
        ]  # fmt: skip
        specs.append({"kind": "numpy", "rows": rows, **common})
    if "grad" in sections:
        steps = args.steps or int(round(2.0 / args.dt))
        specs.append({"kind": "grad", "batch": args.grad_batch, "steps": steps, **common})
    if "memory" in sections:
        horizons = [args.steps] if args.steps else [int(round(h / args.dt)) for h in (2.0, 10.0)]
        for steps in horizons:
            for mode in ("forward", "grad", "grad_remat", "grad_segment"):
                specs.append({"kind": "memory", "mode": mode, "batch": args.memory_batch,
                              "steps": steps, **common})  # fmt: skip
    if "cache" in sections:
        specs.append({"kind": "cache", "steps": args.steps or horizon, **common})
    return specs


def _run_spec(spec: dict[str, Any], tree: Path | None = None) -> list[dict[str, Any]]:
    """Run one spec in a fresh worker process: this package, or the one in source tree `tree`
    (a baseline, with XLA_FLAGS as it would see them: without this package's fusion flag)."""
    env = dict(os.environ)
    # each row sets its own device count: not the one this process got at import
    env["XLA_FLAGS"] = xla_flags.without_added_host_devices(env.get("XLA_FLAGS", ""))
    if tree is not None:
        env["XLA_FLAGS"] = xla_flags.without_fusion_flags(env.get("XLA_FLAGS", ""))
        env["PYTHONPATH"] = str(tree)
        env.pop(xla_flags.ENV_SWITCH, None)
    n = spec.get("devices", 1)
    if n == 1:  # not the one host device per core `import anfc_jax` asks for by default
        env[xla_flags.HOST_DEVICES_ENV] = "1"
    if n > 1 and bench_worker.platform() == "cpu":
        # one forced host device per core, one thread each; appended, so the row's count wins
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags.host_device_flags(n)).strip()
    rows_spec = spec.get("rows", [])
    if any(r["dtype"] == "float64" for r in rows_spec) or spec.get("x64"):
        env["JAX_ENABLE_X64"] = "1"
    if spec["kind"] == "cache":
        return _run_cache(spec, env, tree)
    out = subprocess.run(
        [sys.executable, "-m", "anfc_jax.bench_worker", json.dumps(spec)],
        env=env, capture_output=True, text=True, check=False, cwd=tree,
    )  # fmt: skip
    # a worker reports the fusion state it ran with; an older tree's worker does not: then
    # fusion was on if the flag was passed or the tree turns it on itself (it has xla_flags)
    fusion = xla_flags.FUSION_OPTION in env.get("XLA_FLAGS", "") or (
        tree is not None and (Path(tree) / "anfc_jax" / "xla_flags.py").is_file()
    )
    for line in reversed(out.stdout.splitlines()):
        if line.startswith(bench_worker.MARK):
            rows = json.loads(line[len(bench_worker.MARK) :])
            return [{"fusion": fusion, **r} for r in rows]
    tail = (out.stderr or out.stdout)[-2000:]
    raise RuntimeError(f"bench worker {spec['kind']} failed (exit {out.returncode}):\n{tail}")


def _run_cache(spec: dict[str, Any], env: dict[str, str], tree: Path | None = None
               ) -> list[dict[str, Any]]:  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="anfc-bench-cache-") as d:
        runs = []
        for label in ("cold", "warm"):
            s = {**spec, "cache_dir": d, "label": label}
            out = subprocess.run(
                [sys.executable, "-m", "anfc_jax.bench_worker", json.dumps(s)],
                env=env, capture_output=True, text=True, check=False, cwd=tree,
            )  # fmt: skip
            lines = [x for x in out.stdout.splitlines() if x.startswith(bench_worker.MARK)]
            if not lines:
                raise RuntimeError(f"bench cache worker failed:\n{(out.stderr or '')[-2000:]}")
            runs.append(json.loads(lines[-1][len(bench_worker.MARK) :])[0])
    cold, warm = runs
    # `import anfc_jax` (and jax) in a fresh interpreter: the worker imports it before timing
    code = ("import time; t = time.perf_counter(); import anfc_jax.study; "
            "print(time.perf_counter() - t)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=False, cwd=tree)  # fmt: skip
    t_import = float(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else float("nan")
    for r in (cold, warm):
        r["import_s"] = t_import
        r["detail"] = r["detail"].removesuffix(")") + f"; import {t_import:.2f} s)"
    return [cold, {**warm, "compile_s": warm["first_s"] - warm["steady_s"]}]


def add_speedups(rows: list[dict[str, Any]]) -> None:
    """Give each row that has a NumPy-reference row of the same controller, dtype, integrator
    and batch its ``vs_numpy`` speed-up (in place)."""
    ref = {
        (r["controller"], r["dtype"], r["integrator"], r["batch"]): r["steps_per_s"]
        for r in rows if r["kind"] == "numpy" and r.get("tree", "this") == "this"
    }  # fmt: skip
    for r in rows:
        key = (r.get("controller"), r.get("dtype"), r.get("integrator"), r.get("batch"))
        if r["kind"] == "throughput" and not r.get("noise") and key in ref and ref[key]:
            r["vs_numpy"] = r["steps_per_s"] / ref[key]


def _fmt(v: Any, col: str) -> str:
    if v is None:
        return ""
    if col == "steps_per_s":
        return f"{v / 1e6:.3f} M"
    if col == "vs_numpy":
        return f"{v:.1f}x"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as one aligned text table (steps/s in millions)."""
    cells = [list(COLUMNS)] + [[_fmt(r.get(c), c) for c in COLUMNS] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(COLUMNS))]
    lines = ["  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    unknown = set(args.sections or []) - set(SECTIONS)
    if unknown:
        raise ValueError(f"--sections {sorted(unknown)[0]!r} is unknown: allowed {SECTIONS}")
    specs = plan(args)
    machine = bench_worker.machine()
    print(f"anfc bench on {machine['cpu']} ({machine['cores']} cores, {machine['platform']}); "
          f"{len(specs)} worker processes", flush=True)  # fmt: skip
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    trees: list[tuple[str, Path | None]] = [("this", None)]
    if args.baseline is not None:
        if not (args.baseline / "anfc_jax" / "__init__.py").exists():
            raise ValueError(f"--baseline {args.baseline}: no anfc_jax package in that tree")
        trees.append(("baseline", args.baseline.resolve()))
    for spec in specs:
        for label, tree in trees:  # spec by spec, so that both see the same machine
            got = _run_spec(spec, tree)
            for r in got:
                r.setdefault("detail", "")
                r["tree"] = label
            rows.extend(got)
            print(f"  [{time.perf_counter() - t0:6.0f} s] {spec['kind']} ({label}): "
                  f"{len(got)} rows", flush=True)  # fmt: skip
    add_speedups(rows)
    print(format_table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"machine": machine, "command": " ".join(sys.argv), "rows": rows}
        dump_json(args.json, doc, indent=1, default=float)
        print(f"wrote {args.json}")
    return 0
