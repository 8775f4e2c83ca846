"""XLA:CPU options against the closed loop's forward pass, side by side in one run.

Each variant (a set of extra `XLA_FLAGS`, on top of each tree's own defaults: here multi-output
fusion, 512-bit vectors and one host device per core) is a resident worker process that compiles
the rows once; then the variants take turns, run by run, so that a change in the machine's load
hits them alike. A row is
`simulate_batch`'s program as `anfc bench` times it (`anfc_jax.bench_worker.rollout_fn`:
natively batched, in tiles, sharded over every host device): ANFC float32 noiseless, float32
noisy (a key per scenario) and float64 noiseless, 4096 paper scenarios, `--steps` steps. Prints
one Markdown row per variant and row: M scenario-steps/s, median of `--repeats` timed runs
(range in brackets), the compile time and the number of loop kernels in the compiled program.

    .venv/bin/python benchmarks/xla_cpu_flags.py --repeats 7 --json benchmarks/xla_cpu_flags.json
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

MARK = "FLAGS "
HERE = Path(__file__).resolve().parents[1]
VARIANTS = {
    "default": "",
    "small while loop as one call": "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion,"
                                    "xla_cpu_small_while_loop_byte_threshold=1000000000",
    "vector width 512": "--xla_cpu_prefer_vector_width=512",
    "vector width 256": "--xla_cpu_prefer_vector_width=256",
    "no fusion emitters": "--xla_cpu_use_fusion_emitters=false",
    "concurrency scheduler": "--xla_cpu_enable_concurrency_optimized_scheduler=true",
    "vector width 512 + concurrency scheduler": "--xla_cpu_prefer_vector_width=512 "
                                                "--xla_cpu_enable_concurrency_optimized_scheduler=true",
}
ROWS = (("float32", False), ("float32", True), ("float64", False))


def worker(spec: dict) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    jax.config.update("jax_enable_compilation_cache", False)
    from anfc_jax import bench_worker as bw

    b, steps = spec["batch"], spec["steps"]
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    shard, repl = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    progs, info = [], []
    for dtype, noisy in ROWS:
        jax.config.update("jax_enable_x64", dtype == "float64")
        sc = bw.scenario_batch(b, dtype, bw.CASES + (("noise",) if noisy else ()))
        gains = bw.cast_gains("anfc", dtype)
        key = jax.random.split(jax.random.PRNGKey(0), b) if noisy else jax.random.PRNGKey(0)
        args = (sc, gains, key, jnp.asarray(1e-3, dtype), jnp.asarray(0.5, dtype))
        f = bw.rollout_fn("anfc", "semi_implicit_euler", steps, noisy)
        key_sh = shard if noisy else repl
        shs = (shard, repl, key_sh, repl, repl)
        args = jax.device_put(args, shs)
        t0 = time.perf_counter()
        compiled = jax.jit(f, in_shardings=shs, out_shardings=(shard, None)).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(compiled(*args)[0])
        ok = float(np.mean(np.asarray(out["diverged"]))) if "diverged" in out else None
        text = compiled.as_text()
        info.append({"compile_s": compile_s, "kernels": text.count("kind=kLoop"),
                     "small_calls": text.count("xla_cpu_small_call"), "diverged": ok,
                     "rms_position_error": float(np.mean(np.asarray(out["rms_position_error"])))})
        progs.append((compiled, args))
    print(MARK + json.dumps(info), flush=True)
    for line in sys.stdin:  # one timed run of every row per request
        if line.strip() != "run":
            break
        rates = []
        for compiled, args in progs:
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args)[0])
            rates.append(b * steps / (time.perf_counter() - t0) / 1e6)
        print(MARK + json.dumps(rates), flush=True)


class Variant:
    def __init__(self, name: str, flags: str, tree: Path, args: argparse.Namespace) -> None:
        self.name = name if tree == HERE else f"{name} ({tree.name})"
        env = dict(os.environ)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
        env["PYTHONPATH"] = str(tree)
        spec = {"batch": args.batch, "steps": args.steps}
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", json.dumps(spec)], env=env, cwd=str(tree),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.info = self._read()
        self.rates: list[list[float]] = []

    def _read(self):
        for line in self.proc.stdout:
            if line.startswith(MARK):
                return json.loads(line[len(MARK):])
        return None

    def run_once(self) -> None:
        if self.info is None:
            return
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        got = self._read()
        if got is not None:
            self.rates.append(got)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)

    def rows(self) -> list[dict]:
        if self.info is None:
            err = (self.proc.stderr.read() or "").strip().splitlines()
            return [{"variant": self.name, "error": err[-1] if err else "?"}]
        out = []
        for j, (dtype, noisy) in enumerate(ROWS):
            r = sorted(rs[j] for rs in self.rates)
            out.append({"variant": self.name, "dtype": dtype, "noisy": noisy,
                        "median": statistics.median(r), "min": r[0], "max": r[-1],
                        **self.info[j]})  # fmt: skip
        return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names")
    p.add_argument("--json", default=None)
    p.add_argument("--tree", type=Path, action="append", default=None,
                   help="a source tree to measure besides this one, e.g. a `git worktree` of the "
                        "previous commit (repeatable)")  # fmt: skip
    args = p.parse_args()
    if args.worker:
        worker(json.loads(args.worker))
        return
    variants = []
    for tree in [HERE] + [t.resolve() for t in args.tree or []]:
        for name in args.variants.split(","):
            variants.append(Variant(name, VARIANTS[name], tree, args))
            print(f"compiled {variants[-1].name}", file=sys.stderr, flush=True)
    for _ in range(args.repeats):
        for v in variants:
            v.run_once()
    rows = []
    for v in variants:
        v.close()
        rows += v.rows()
    print("| variant | dtype | noise | M/s, median (min-max) | compile s | loop kernels | "
          "small calls | mean rms position error (m) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['variant']} | error: {r['error']} | | | | | | |")
            continue
        print(f"| {r['variant']} | {r['dtype']} | {'keys' if r['noisy'] else '-'} | "
              f"{r['median']:.2f} ({r['min']:.1f}-{r['max']:.1f}) | {r['compile_s']:.1f} | "
              f"{r['kernels']} | {r['small_calls']} | {r['rms_position_error']:.6g} |")
    if args.json:
        import anfc_jax.bench_worker as bw

        Path(args.json).write_text(json.dumps({"machine": bw.machine(), "steps": args.steps,
                                               "batch": args.batch, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
