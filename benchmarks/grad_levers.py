"""Levers on the tuning gradient, each an ablation row against the forward of the same plants.

One process, the library's default devices (one host device per core), sweeps/tune_rivals_anfc.toml
(ANFC, noisy plants of the robustness box, CVaR 0.8, plant clip, float32), `--batch` plants over
`--horizon` s. Each row is one `batch_value_and_grad` program, compiled afresh (the compile time
is `lower` + `compile`), called once to warm up, then `--repeats` interleaved pairs (the forward
`simulate_batch` of the same plants, horizon and devices; the gradient) timed, the best of each
(wall and process CPU time). Memory: XLA's `memory_analysis()` of the compiled gradient (its
temporary buffers, per device) and the process's peak RSS so far (rows that store more run last).
The gradient of each row is compared with the first row's (the default), relative to its largest
entry.

Levers: the segment length of the segment remat; whole-step `jax.checkpoint` and no remat; a
`jax.checkpoint` policy (or ``prevent_cse=False``) on the segments instead of recompute-everything;
forward mode (`jacfwd` over the tuned parameters, the library's ``grad.mode = "forward"``); the
gains broadcast per plant in a natively batched gradient program (the forward's layout, instead
of the per-plant `vmap`; `native_per_plant_value_and_grad`); and, as a yardstick, the value
alone through the gradient's program layout (per plant, vmapped, sharded: `map_members`), which
says how much of the ratio is the layout rather than reverse mode.

The plants, gains and parameters are `benchmarks/tuning_problem.py`'s, as in the other gradient
benchmarks beside it.

    .venv/bin/python benchmarks/grad_levers.py            # benchmarks/grad_levers.json
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import platform
import resource
import time
from pathlib import Path


def policy_scan_steps(policy, prevent_cse: bool):
    """`loop.Checkpoint.scan` with `jax.checkpoint(policy=..., prevent_cse=...)` on the
    segments."""
    import jax
    import jax.numpy as jnp

    def scan_steps(self, step, carry0, n_steps):
        assert self.remat == "segment" and not self.truncate and n_steps > self.segment_steps
        seg = int(self.segment_steps)
        n_seg, tail = divmod(n_steps, seg)

        def segment(carry, start, length):
            return jax.lax.scan(step, carry, start + jnp.arange(length))

        outer = jax.checkpoint(functools.partial(segment, length=seg), policy=policy,
                               prevent_cse=prevent_cse)  # fmt: skip
        carry, records = jax.lax.scan(outer, carry0, jnp.arange(n_seg) * seg)
        if tail:
            carry, _ = segment(carry, n_seg * seg, tail)
        return carry, records

    return scan_steps


def native_per_plant_value_and_grad(u, base, sc, keys, *, space, loss, sim, grad, tile=None):
    """`tune.loss.per_plant_value_and_grad` natively batched: the gains broadcast per plant
    (the batch axis last, before the sets' axis for the fuzzy sets, as the batched rollout lays
    out a scenario), one rollout of each device's slice, the gradient of the sum of the plants'
    losses w.r.t. the (B, P) per-plant parameters: row i is plant i's own gradient."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    from anfc_jax.loop import LOSS_TERMS
    from anfc_jax.tune import loss as tl
    from anfc_jax.tune.closed_loop import closed_loop_metrics

    assert loss.divergence == "mask" and grad.mode == "reverse"
    weights = (loss.position_weight, loss.force_weight, loss.torque_weight, loss.contact_weight)

    def per_plant_gains(us, base_):
        g = jax.vmap(lambda v: tl.smooth_twin(space.to_gains(v, base_), loss.smooth_width))(us)
        sets = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -2) if a.ndim > 1 else a, g.memberships)
        return dataclasses.replace(jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), g),
                                   memberships=sets)  # fmt: skip

    def local(sc_, keys_, u_, base_):
        def total(us):
            m = closed_loop_metrics(
                sc_, per_plant_gains(us, base_), keys_, sim.dt, sim.transient,
                controller=sim.controller, n_steps=sim.n_steps, integrator=sim.integrator,
                noisy=sim.noisy, remat=grad.remat, segment_steps=grad.segment_steps,
                truncate=grad.truncate,
            )  # fmt: skip
            value = sum(w * m[name] for w, name in zip(weights, LOSS_TERMS, strict=True))
            bad = m["diverged"] | ~jnp.isfinite(value)
            penalty = jax.lax.stop_gradient(jnp.asarray(loss.divergence_penalty, value.dtype))
            value = jnp.where(bad, penalty, value)
            return jnp.sum(value), (value, {"diverged": m["diverged"], "bad": bad})

        us = jnp.broadcast_to(u_, (keys_.shape[0],) + u_.shape)
        (_, (values, aux)), grads = jax.value_and_grad(total, has_aux=True)(us)
        return values, aux, grads

    devices = jax.local_devices()
    if len(devices) < 2:
        return local(sc, keys, u, base)
    assert keys.shape[0] % len(devices) == 0
    rows, rep = PartitionSpec("batch"), PartitionSpec()
    return jax.shard_map(local, mesh=Mesh(np.array(devices), ("batch",)),
                         in_specs=(rows, rows, rep, rep), out_specs=rows,
                         check_vma=False)(sc, keys, u, base)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=float, default=2.5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", nargs="*", default=None, help="run only these rows (by lever name)")
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("grad_levers.json"))
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from tuning_problem import tuning_problem

    import anfc_jax as anfc
    from anfc_jax import loop
    from anfc_jax.batching import map_members
    from anfc_jax.tune import loss as tl

    prob = tuning_problem(args.batch, args.horizon)
    cfg, sim, gains, transient = prob.cfg, prob.sim, prob.gains, prob.transient
    u_r, base_r, n_steps = prob.u_r, prob.base_r, sim.n_steps
    sc, keys = prob.plants.scenarios, prob.plants.keys

    def forward():
        t = anfc.simulate_batch(sc, "anfc", gains, duration=args.horizon, key=keys,
                                record=False, transient=transient)  # fmt: skip
        return jax.block_until_ready(t.metrics)

    def timed(f):
        w, c = time.perf_counter(), time.process_time()
        f()
        return time.perf_counter() - w, time.process_time() - c

    cp = jax.checkpoint_policies
    d = cfg.grad
    rows_spec = [  # (lever, GradSpec, scan_steps override or None, what it is)
        ("default", d, None, f"segment remat, {d.segment_steps} steps (sweeps' config)"),
        *[
            (f"segment {s}", dataclasses.replace(d, segment_steps=s), None, f"segment remat, {s}")
            for s in (25, 50, 200, 400)
        ],  # fmt: skip
        ("step", dataclasses.replace(d, remat="step"), None, "jax.checkpoint on each step"),
        *[
            (
                f"nested {s}",
                dataclasses.replace(d, remat="nested", segment_steps=s),
                None,
                f"checkpointed {s}-step segments of checkpointed steps",
            )
            for s in (50, 100, 200)
        ],  # fmt: skip
        (
            "policy nothing_saveable",
            d,
            policy_scan_steps(cp.nothing_saveable, True),
            "segments, policy nothing_saveable",
        ),
        (
            "policy dots_no_batch",
            d,
            policy_scan_steps(cp.dots_with_no_batch_dims_saveable, True),
            "segments, policy dots_with_no_batch_dims_saveable",
        ),
        ("prevent_cse off", d, policy_scan_steps(None, False), "segments, prevent_cse=False"),
        (
            "forward mode",
            dataclasses.replace(d, mode="forward", remat="none"),
            None,
            f"jacfwd over the {cfg.space.size} parameters",
        ),
        ("value only (vmapped)", d, None, "the loss alone in the gradient's layout"),
        ("native batch", d, "native", "gains broadcast per plant, natively batched rollout"),
        (
            "policy everything_saveable",
            d,
            policy_scan_steps(cp.everything_saveable, True),
            "segments, policy everything_saveable",
        ),
        ("none", dataclasses.replace(d, remat="none"), None, "no remat: every step's residuals"),
    ]
    if args.only:
        rows_spec = [r for r in rows_spec if r[0] in args.only or r[0] == "default"]

    forward()  # compile the forward once
    original, original_per_plant = loop.Checkpoint.scan, tl.per_plant_value_and_grad
    rows, g0 = [], None
    for lever, grad, override, what in rows_spec:
        kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=grad)
        if lever.startswith("value only"):

            def program(u_, base_, sc_, keys_, kw=kw):
                fn = functools.partial(tl.plant_loss, **kw)
                values = map_members(lambda m, a, b: fn(a, b, *m)[0], (sc_, keys_), u_, base_)
                w = tl.batch_weights(values, kw["loss"].cvar_alpha)
                return jnp.sum(w * values), jnp.zeros_like(u_), {}
        else:

            def program(u_, base_, sc_, keys_, kw=kw):  # a fresh function: a fresh trace
                return tl.traceable_batch_value_and_grad(u_, base_, sc_, keys_, **kw)

        if override == "native":
            tl.per_plant_value_and_grad = native_per_plant_value_and_grad
        else:
            loop.Checkpoint.scan = override or original
        try:
            t0 = time.perf_counter()
            compiled = jax.jit(program).lower(u_r, base_r, sc, keys).compile()
            compile_s = time.perf_counter() - t0
        finally:
            loop.Checkpoint.scan, tl.per_plant_value_and_grad = original, original_per_plant
        mem = compiled.memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None

        def grad_call(compiled=compiled):
            return jax.block_until_ready(compiled(u_r, base_r, sc, keys))

        value, g, _ = grad_call()
        runs = [(timed(forward), timed(grad_call)) for _ in range(args.repeats)]
        fw, fc = min(r[0][0] for r in runs), min(r[0][1] for r in runs)
        gw, gc = min(r[1][0] for r in runs), min(r[1][1] for r in runs)
        g = np.asarray(g, np.float64)
        if g0 is None:
            g0, v0 = g, float(value)
        row = {
            "lever": lever, "what": what, "grad_s": gw, "grad_cpu_s": gc, "forward_s": fw,
            "forward_cpu_s": fc, "ratio": gw / fw, "ratio_cpu": gc / fc, "compile_s": compile_s,
            "temp_MiB": None if temp is None else temp / 2**20,
            "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "loss": float(value), "loss_rel_diff": abs(float(value) - v0) / abs(v0),
            "grad_rel_diff": None if lever.startswith("value only")
            else float(np.max(np.abs(g - g0)) / np.max(np.abs(g0))),
        }  # fmt: skip
        rows.append(row)
        print(json.dumps(row), flush=True)
        args.json.write_text(json.dumps({
            "machine": platform.processor() or platform.machine(),
            "devices": len(jax.local_devices()), "batch": args.batch, "horizon_s": args.horizon,
            "n_steps": n_steps, "parameters": cfg.space.size, "repeats": args.repeats,
            "rows": rows}, indent=1) + "\n")  # fmt: skip

    print(
        "| lever | gradient (s) | gradient CPU (s) | forward (s) | x forward (wall) | "
        "x forward (CPU) | compile (s) | temp (MiB) | peak RSS (MiB) | gradient vs default |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        temp = "-" if r["temp_MiB"] is None else f"{r['temp_MiB']:.0f}"
        diff = "-" if r["grad_rel_diff"] is None else f"{r['grad_rel_diff']:.1e}"
        print(f"| {r['lever']} | {r['grad_s']:.3f} | {r['grad_cpu_s']:.3f} | "
              f"{r['forward_s']:.3f} | {r['ratio']:.1f} | {r['ratio_cpu']:.1f} | "
              f"{r['compile_s']:.1f} | {temp} | "
              f"{r['peak_rss_MiB']:.0f} | {diff} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
