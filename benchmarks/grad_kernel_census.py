"""Where the tuning gradient's time goes: a census of the kernels XLA:CPU compiles for each loop
of the gradient program, and the gradient against the forward pass as plants per device grow.

The program is the tuning step's `batch_value_and_grad` of sweeps/tune_rivals_anfc.toml (ANFC,
noisy plants of the robustness box, CVaR 0.8, float32, the default nested remat), with the
library's default devices (one host device per core) and gradient tiles. Each `while` loop of
the compiled (optimised) HLO is listed with its body's kernels (fusions: each one a pass over
the tile's arrays), how many of them have a single output, a single operand, or consist of one
lone elementwise operation (a negate, a multiply...), its copies and its carried arrays. The
innermost loops are the time steps: the forward pass, the segment's recompute (which also
stacks the carries) and the backward step (the step recomputed and transposed). The forward
`simulate_batch` program of the same plants is counted the same way.

Then, for `--per-device` plants on each device: the gradient and the forward of the same plants,
interleaved, the best of `--repeats` (wall), in this process.

    .venv/bin/python benchmarks/grad_kernel_census.py --json benchmarks/grad_kernel_census.json
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
import re
import time
from pathlib import Path

_COMP = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$")
_OP = re.compile(r"= \S+ ([\w\-]+)\(")
_NOT_WORK = ("parameter", "broadcast", "bitcast", "constant")  # no arithmetic of their own


def computations(hlo: str) -> dict[str, list[str]]:
    """The instruction lines of each computation of an HLO module's text, by name."""
    comps: dict[str, list[str]] = {}
    cur = None
    for line in hlo.splitlines():
        m = _COMP.match(line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
        elif cur is not None and line.startswith("  "):
            comps[cur].append(line)
    return comps


def census(hlo: str) -> list[dict]:
    """One row per `while` loop: its body's kernels and what they are."""
    comps = computations(hlo)
    rows = []
    for line in hlo.splitlines():
        m = re.search(r" while\(.*body=%([\w.\-]+)", line)
        if not m:
            continue
        body = comps[m.group(1)]
        carried = line.split(" = ", 1)[1].split(" while(", 1)[0]
        kernels, lone = [], collections.Counter()
        for ins in body:
            f = re.search(r" fusion\((.*?)\), kind=.*calls=%([\w.\-]+)", ins)
            if not f:
                continue
            shape = ins.split(" = ", 1)[1].split(" fusion(", 1)[0]
            ops = [o for o in (_OP.search(x) for x in comps[f.group(2)]) if o]
            ops = [o.group(1) for o in ops if o.group(1) not in _NOT_WORK]
            kernels.append((len(f.group(1).split(", ")), len(re.findall(r"\w+\[", shape))))
            if len(ops) == 1:
                lone[ops[0]] += 1
        rows.append({
            "body": m.group(1),
            "innermost": not any(" while(" in ins for ins in body),
            "kernels": len(kernels),
            "single_output": sum(1 for _, n in kernels if n == 1),
            "single_operand": sum(1 for n, _ in kernels if n == 1),
            "operands_ge_20": sum(1 for n, _ in kernels if n >= 20),
            "lone_op_kernels": sum(lone.values()),
            "lone_ops": dict(lone.most_common(6)),
            "copies": sum(1 for ins in body if " copy(" in ins),
            "carried_arrays": len(re.findall(r"\w+\[", carried)),
        })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=1024, help="plants of the census program")
    p.add_argument("--horizon", type=float, default=2.5)
    p.add_argument("--per-device", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    from tuning_problem import tuning_problem

    import anfc_jax as anfc
    from anfc_jax import loop
    from anfc_jax.tune import loss as tl

    n_dev = len(jax.local_devices())

    def setup(batch: int):
        prob = tuning_problem(batch, args.horizon)
        sc, keys = prob.plants.scenarios, prob.plants.keys
        grad = jax.jit(lambda a, b, c, d: tl.traceable_batch_value_and_grad(a, b, c, d, **prob.kw))
        compiled = grad.lower(prob.u_r, prob.base_r, sc, keys).compile()

        def grad_call():
            return jax.block_until_ready(compiled(prob.u_r, prob.base_r, sc, keys))

        def forward():
            t = anfc.simulate_batch(sc, "anfc", prob.gains, duration=args.horizon, key=keys,
                                    record=False, transient=prob.transient)  # fmt: skip
            return jax.block_until_ready(t.metrics)

        return prob, compiled, grad_call, forward

    prob, compiled, _, _ = setup(args.batch)
    grad_loops = census(compiled.as_text())
    fwd_fn = jax.jit(
        lambda sc, g, k: loop.rollout(
            sc,
            g,
            k,
            jnp.asarray(prob.sim.dt, jnp.float32),
            jnp.asarray(prob.transient, jnp.float32),
            loop.LoopSpec("anfc", prob.sim.n_steps, integrator=prob.sim.integrator,
                          noisy=prob.plants.noisy, tile=512),
        )[0]
    )
    sc, keys = prob.plants.scenarios, prob.plants.keys
    fwd_loops = census(fwd_fn.lower(sc, prob.gains, keys).compile().as_text())

    timing = []
    for per in args.per_device:
        q, _, grad_call, forward = setup(per * n_dev)
        grad_call(), forward()
        g, f = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            forward()
            f.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            grad_call()
            g.append(time.perf_counter() - t0)
        steps = per * n_dev * q.sim.n_steps
        row = {"plants_per_device": per, "plants": per * n_dev, "grad_s": min(g),
               "forward_s": min(f), "ratio": min(g) / min(f),
               "grad_ns_per_plant_step": 1e9 * min(g) * n_dev / steps,
               "forward_ns_per_plant_step": 1e9 * min(f) * n_dev / steps}  # fmt: skip
        timing.append(row)
        print(json.dumps(row), flush=True)

    out = {"machine": platform.processor() or platform.machine(), "devices": n_dev,
           "batch": args.batch, "horizon_s": args.horizon, "gradient_loops": grad_loops,
           "forward_loops": fwd_loops, "timing": timing}  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| program | loop | kernels | single output | single operand | lone op | >= 20 "
        "operands | copies | carried arrays |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rows in (("gradient", grad_loops), ("forward", fwd_loops)):
        for r in rows:
            kind = "step" if r["innermost"] else "outer"
            print(
                f"| {name} | {kind} | {r['kernels']} | {r['single_output']} | "
                f"{r['single_operand']} | {r['lone_op_kernels']} {r['lone_ops']} | "
                f"{r['operands_ge_20']} | {r['copies']} | {r['carried_arrays']} |"
            )
    print(
        "\n| plants per device | gradient (s) | forward (s) | ratio | gradient ns per plant-step "
        "(core) | forward ns |"
    )
    print("|---|---|---|---|---|---|")
    for r in timing:
        print(
            f"| {r['plants_per_device']} | {r['grad_s']:.3f} | {r['forward_s']:.3f} | "
            f"{r['ratio']:.1f} | {r['grad_ns_per_plant_step']:.0f} | "
            f"{r['forward_ns_per_plant_step']:.0f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
