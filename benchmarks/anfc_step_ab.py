"""The ANFC's step of this tree against another tree's, side by side in one process.

The other tree's `controllers.anfc.step` is compiled from its source into this tree's module
namespace (so everything else, the plant, the loop, the loss, is this tree's) and run as a copy
of this tree's ANFC kind with that step (both trees must share the `Controller` interface); the
closed loop runs each in turn: the tuning step's `batch_value_and_grad` of
sweeps/tune_rivals_anfc.toml (ANFC, noisy plants, CVaR 0.8, float32, nested remat) and the forward
`simulate_batch` of the same plants, on the library's default devices. Both programs of both
steps are compiled first, then called `--repeats` times interleaved; the best and the median of
each. The kernel census of each gradient's loops (`grad_kernel_census.census`) says what changed
in the compiled program. A step that changes the arithmetic changes float32 rounding, which a
plant near divergence amplifies (CVaR weighs it heavily): the gradients' difference is printed.

    git worktree add /tmp/anfc-prev <commit>
    .venv/bin/python benchmarks/anfc_step_ab.py --tree /tmp/anfc-prev \
      --json benchmarks/anfc_step_ab.json
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import platform
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tree", type=Path, required=True, help="the other source tree")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--horizon", type=float, default=2.5)
    p.add_argument("--repeats", type=int, default=8)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    import jax
    import numpy as np
    from grad_kernel_census import census
    from tuning_problem import tuning_problem

    import anfc_jax as anfc
    from anfc_jax.controllers import anfc as anfc_mod
    from anfc_jax.tune import loss as tl

    src = (args.tree / "anfc_jax" / "controllers" / "anfc.py").read_text()
    node = next(n for n in ast.parse(src).body
                if isinstance(n, ast.FunctionDef) and n.name == "step")  # fmt: skip
    namespace = dict(vars(anfc_mod))
    code = "from __future__ import annotations\n" + ast.get_source_segment(src, node)
    exec(compile(code, str(args.tree / "anfc_jax/controllers/anfc.py"), "exec"), namespace)
    other = dataclasses.replace(anfc.ANFC, name="anfc_other_tree",
                                controller=anfc.ANFC.controller._replace(step=namespace["step"]))
    steps = {"this": anfc.ANFC, "other": other}

    prob = tuning_problem(args.batch, args.horizon)
    u_r, base_r, gains, kw = prob.u_r, prob.base_r, prob.gains, prob.kw
    sc, keys, transient = prob.plants.scenarios, prob.plants.keys, prob.transient

    grads, forwards, loops = {}, {}, {}
    for name, kind in steps.items():
        kw_k = {**kw, "sim": dataclasses.replace(kw["sim"], controller=kind)}
        grads[name] = jax.jit(lambda a, b, c, d, kw_k=kw_k: tl.traceable_batch_value_and_grad(
            a, b, c, d, **kw_k)).lower(u_r, base_r, sc, keys).compile()  # fmt: skip
        forwards[name] = jax.jit(lambda s_, g_, k_, kind=kind: anfc.simulate_batch(
            s_, kind, g_, duration=args.horizon, key=k_, record=False,
            transient=transient).metrics).lower(sc, gains, keys).compile()  # fmt: skip
        loops[name] = [r for r in census(grads[name].as_text()) if r["innermost"]]

    outs = {n: jax.block_until_ready(g(u_r, base_r, sc, keys)) for n, g in grads.items()}
    for f in forwards.values():
        jax.block_until_ready(f(sc, gains, keys))
    tg = {n: [] for n in steps}
    tf = {n: [] for n in steps}
    for _ in range(args.repeats):
        for n in steps:
            t0 = time.perf_counter()
            jax.block_until_ready(forwards[n](sc, gains, keys))
            tf[n].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            jax.block_until_ready(grads[n](u_r, base_r, sc, keys))
            tg[n].append(time.perf_counter() - t0)

    g_other = np.asarray(outs["other"][1], np.float64)
    rows = []
    for n in steps:
        g = np.asarray(outs[n][1], np.float64)
        rows.append({
            "tree": n, "grad_s": min(tg[n]), "grad_median_s": float(np.median(tg[n])),
            "forward_s": min(tf[n]), "forward_median_s": float(np.median(tf[n])),
            "ratio": min(tg[n]) / min(tf[n]), "loss": float(outs[n][0]),
            "grad_rel_diff_vs_other": float(np.max(np.abs(g - g_other)) / np.max(np.abs(g_other))),
            "step_loop_kernels": [r["kernels"] for r in loops[n]],
        })  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps({
            "machine": platform.processor() or platform.machine(), "other_tree": str(args.tree),
            "devices": len(jax.local_devices()), "batch": args.batch, "horizon_s": args.horizon,
            "repeats": args.repeats, "rows": rows}, indent=1) + "\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
