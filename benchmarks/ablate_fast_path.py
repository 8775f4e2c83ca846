"""Ablations of the closed loop's fast path, one change at a time, each in a fresh process.

ANFC (or `--controller ctm`), float32, semi-implicit Euler, batch 4096 (paper cases cycled),
`--steps` steps (default 2000), metrics only, `loop.rollout` natively batched. Every variant runs
in its own subprocess, so that XLA's flags (multi-output fusion on or off, one or two forced
host devices) are each its own. Prints one Markdown row per variant: M scenario-steps/s
(median of `--repeats` timed runs after a warm-up, the variants taking turns run by run, so
that a change in the machine's load hits them alike; the spread in brackets), XLA's cost analysis
per scenario-step and the number of loop kernels in the compiled program.

Variants name the tree (`--tree PATH` adds a second one, e.g. a `git worktree` of the previous
release, measured in the same run), the fusion flag, the device count and the workaround taken
out (by monkeypatching the module attribute the hot path looks up at trace time; a variant
whose attribute a tree does not have is reported as "n/a"):

    .venv/bin/python benchmarks/ablate_fast_path.py
    git worktree add /tmp/anfc-release 0448089
    .venv/bin/python benchmarks/ablate_fast_path.py --tree /tmp/anfc-release --variants all
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

FUSION = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"
MARK = "ABLATE "
HERE = Path(__file__).resolve().parents[1]

# what each workaround is replaced with when it is taken out
REMOVALS = ("fences", "sincos", "fast_max", "select", "tree_reduce")


def _patch(removed: str) -> bool:
    """Take one workaround out; False if this tree does not have it."""
    import functools

    import jax.numpy as jnp

    from anfc_jax import sim

    try:
        from anfc_jax import fastmath
    except ImportError:  # a tree without the workarounds
        return False

    if removed == "fences":
        if not hasattr(sim, "fencer"):
            return False
        sim.fencer = lambda on: fastmath.unfenced
        return True
    if removed == "sincos":
        from anfc_jax import arm

        found = False
        for mod in (sim, arm):
            if hasattr(mod, "sincos"):
                mod.sincos = lambda x: (jnp.sin(x), jnp.cos(x))
                found = True
        return found
    if removed == "fast_max":
        if not hasattr(fastmath, "fast_max"):
            return False
        fastmath.fast_max = jnp.maximum
        return True
    if removed == "select":
        import importlib

        found = False
        for name in ("anfc_jax.fastmath", "anfc_jax.sim", "anfc_jax.surface",
                     "anfc_jax.controllers.anfc", "anfc_jax.controllers.fuzzy"):  # fmt: skip
            mod = importlib.import_module(name)
            if hasattr(mod, "select"):
                mod.select = jnp.where
                found = True
        return found
    if removed == "tree_reduce":
        if not hasattr(fastmath, "tree_reduce"):
            return False
        fastmath.tree_reduce = lambda fn, xs: functools.reduce(fn, list(xs))
        return True
    raise ValueError(f"unknown removal {removed!r}: allowed {REMOVALS}")


def worker(spec: dict) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    jax.config.update("jax_enable_compilation_cache", False)
    import anfc_jax as anfc
    from anfc_jax import loop
    from anfc_jax._pytree import cast_floats

    for removed in (spec["removed"] or "").split("+"):
        if removed and not _patch(removed):
            print(MARK + json.dumps({"rate": None}), flush=True)
            return {}
    b, steps, n_dev, ctrl = spec["batch"], spec["steps"], spec["devices"], spec["controller"]
    cases = ("nominal", "stiffness", "mass", "joint_friction", "surface_friction")
    st = anfc.stack_scenarios([anfc.paper_scenario(c) for c in cases])
    idx = np.arange(b) % len(cases)
    sc = cast_floats(jax.tree_util.tree_map(lambda x: x[idx], st), jnp.float32)
    gains = anfc.AnfcGains.working() if ctrl == "anfc" else anfc.CtmGains()
    gains = cast_floats(gains, jnp.float32)
    args = (sc, gains, jax.random.PRNGKey(0), jnp.float32(1e-3), jnp.float32(0.5))

    def fn(sc, gains, key, dt, transient):
        return loop.rollout(sc, gains, key, dt, transient, loop.LoopSpec(ctrl, steps))[0]

    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("batch",))
    shard, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    shardings = (shard, repl, repl, repl, repl)
    args = jax.device_put(args, shardings)
    t0 = time.perf_counter()
    compiled = jax.jit(fn, in_shardings=shardings).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    ca = compiled.cost_analysis()
    ca = (ca[0] if isinstance(ca, list) else ca) or {}
    per = b / n_dev
    print(MARK + json.dumps({
        "compile_s": compile_s,
        "flops": ca.get("flops", 0.0) / per,
        "transcendentals": ca.get("transcendentals", 0.0) / per,
        "bytes": ca.get("bytes accessed", 0.0) / per,
        "kernels": compiled.as_text().count("kind=kLoop"),
    }), flush=True)  # fmt: skip
    for line in sys.stdin:  # one timed run per request, so that variants take turns
        if line.strip() != "run":
            break
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        print(MARK + json.dumps({"rate": b * steps / (time.perf_counter() - t0) / 1e6}), flush=True)
    return {}


class Variant:
    """One variant's resident worker process: compiled once, then timed on request."""

    def __init__(self, tree: Path, fusion: bool, devices: int, removed: str | None, args) -> None:
        self.label = (tree.name if tree != HERE else "this tree", "on" if fusion else "off",
                      devices, removed or "-")  # fmt: skip
        env = dict(os.environ)
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if "xla_backend_extra_options" not in f]  # fmt: skip
        if fusion:
            flags.append(FUSION)
        else:
            env["ANFC_XLA_FUSION"] = "0"  # this tree's own import-time default stays off
        if devices > 1:
            flags += [f"--xla_force_host_platform_device_count={devices}",
                      "--xla_cpu_multi_thread_eigen=false"]  # fmt: skip
        env["XLA_FLAGS"] = " ".join(flags)
        env["PYTHONPATH"] = str(tree)
        spec = {"batch": args.batch, "steps": args.steps, "devices": devices, "removed": removed,
                "controller": args.controller}  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", json.dumps(spec)], env=env, cwd=str(tree),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.info = self._read()
        self.rates: list[float] = []

    def _read(self) -> dict | None:
        for line in self.proc.stdout:
            if line.startswith(MARK):
                return json.loads(line[len(MARK) :])
        return None

    def run_once(self) -> None:
        if self.info is None or self.info.get("rate", 0) is None:
            return
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        got = self._read()
        if got is not None:
            self.rates.append(got["rate"])

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass
            self.proc.wait(timeout=60)

    def row(self) -> str:
        head = "| " + " | ".join(str(x) for x in self.label) + " | "
        if self.info is None:
            err = (self.proc.stderr.read() or "").strip().splitlines()
            return head + f"error: {err[-1] if err else '?'} | | | | | |"
        if self.info.get("rate", 0) is None:
            return head + "n/a | | | | | |"
        r, i = sorted(self.rates), self.info
        return (head + f"{statistics.median(r):.2f} ({r[0]:.1f}-{r[-1]:.1f}) | "
                f"{i['compile_s']:.1f} | {i['flops']:.0f} | {i['transcendentals']:.0f} | "
                f"{i['bytes']:.0f} | {i['kernels']} |")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--tree", type=Path, action="append", default=None,
                   help="a source tree to measure besides this one (repeatable)")  # fmt: skip
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--controller", default="anfc")
    p.add_argument("--variants", default="default",
                   help="'default' (flag off/on x 1/2 devices, then each removal with the flag "
                        "on, 2 devices) or 'all' (each removal also on 1 device)")  # fmt: skip
    args = p.parse_args()
    if args.worker:
        worker(json.loads(args.worker))
        return
    trees = [HERE] + [t.resolve() for t in args.tree or []]
    plan = [(False, 1, None), (False, 2, None), (True, 1, None), (True, 2, None)]
    dev_sets = (1, 2) if args.variants == "all" else (2,)
    plan += [(True, d, r) for d in dev_sets for r in REMOVALS + ("+".join(REMOVALS),)]
    variants = []
    for tree in trees:
        for fusion, devices, removed in plan:
            variants.append(Variant(tree, fusion, devices, removed, args))
            print(f"compiled {variants[-1].label}", file=sys.stderr, flush=True)
    for _ in range(args.repeats):  # round robin: slow drifts in the machine's load hit all alike
        for v in variants:
            v.run_once()
    print("| tree | fusion flag | devices | taken out | M/s, median (min-max) | compile s "
          "| flops / step | transc. / step | bytes / step | kernels |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for v in variants:
        v.close()
        print(v.row(), flush=True)


if __name__ == "__main__":
    main()
