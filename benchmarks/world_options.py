"""What each option beyond the paper's world costs: closed-loop throughput with one option on,
against the default paper world, in one run (the same process, the same batch, interleaved repeats).

For each named scenario of `anfc_jax.catalogue.WORLD_CASES` (and the paper's nominal case as
the baseline) a batch of B identical copies runs `--steps` steps with `record=False` through
`simulate_batch` (every local device); each scenario is compiled once, then the scenarios are
timed round-robin `--repeats` times and the median is kept. Results: scenario-steps per second
and the ratio to the default world. Writes JSON rows to --json.

  python benchmarks/world_options.py --json benchmarks/world_options.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--controllers", default="anfc,ctm")
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--families", default="sensing,surfaces,paths")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from anfc_jax.catalogue import WORLD_CASES, named_scenario
    from anfc_jax.controllers import registry
    from anfc_jax.sim import simulate_batch

    names = ["nominal"] + [n for f in args.families.split(",") for n in WORLD_CASES[f]]
    dt, duration = 1e-3, args.steps * 1e-3
    rows: list[dict[str, Any]] = []
    for kind in args.controllers.split(","):
        runs = {}
        for name in names:
            sc = named_scenario(name)
            flat = sc.surface.kind == "flat" and sc.nominal_surface().kind == "flat"
            if not flat and not registry.get(kind).supports_surface_frame:
                continue
            batch = jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, (args.batch, *jnp.shape(a))), sc
            )

            def call(batch=batch, kind=kind):
                tr = simulate_batch(batch, kind, dt=dt, duration=duration, record=False)
                return jax.block_until_ready(tr.metrics["rms_force_error"])

            t0 = time.perf_counter()
            call()
            runs[name] = {"fn": call, "compile_s": time.perf_counter() - t0, "times": []}
        for _ in range(args.repeats):  # round-robin: machine drift hits every scenario alike
            for r in runs.values():
                t0 = time.perf_counter()
                r["fn"]()
                r["times"].append(time.perf_counter() - t0)
        base = float(np.median(runs["nominal"]["times"]))
        for name, r in runs.items():
            wall = float(np.median(r["times"]))
            rows.append({
                "controller": kind, "scenario": name, "batch": args.batch, "steps": args.steps,
                "wall_s": wall, "compile_s": r["compile_s"],
                "scenario_steps_per_s": args.batch * args.steps / wall,
                "cost_vs_default": wall / base,
            })  # fmt: skip
            print(f"{kind:6s} {name:28s} {args.batch * args.steps / wall / 1e6:7.2f} M/s  "
                  f"x{wall / base:5.2f}", flush=True)  # fmt: skip
    meta = {"machine": platform.machine(), "processor": platform.processor(),
            "devices": [str(d) for d in jax.local_devices()], "jax": jax.__version__}  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
