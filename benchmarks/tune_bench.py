"""Time and memory of one tuning-loss gradient: reverse mode with and without checkpointing,
and forward mode, against the forward pass, at 2 s and 10 s horizons.

Each (mode, horizon) runs in its own subprocess, so that its peak RSS is its own. For each it
reports: compile time, the best of 3 calls after a warm-up (wall and process CPU time), each
interleaved with a call of the forward pass (the same loss without a gradient, compiled in the
same process), so the ratio holds on a shared machine; XLA's compiled memory figure
(`compiled.memory_analysis()`: temp + arguments + outputs) and the process's peak RSS.

    .venv/bin/python benchmarks/tune_bench.py                   # batch 64, writes tune_bench.json
    .venv/bin/python benchmarks/tune_bench.py --batch 256 --horizons 10 --modes segment
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

# mode -> (GradSpec mode, remat) ; "loss" is the forward pass without a gradient
MODES = {
    "loss": None,
    "reverse_none": ("reverse", "none"),
    "reverse_step": ("reverse", "step"),
    "reverse_segment": ("reverse", "segment"),
    "forward_jacfwd": ("forward", "none"),
}
CONFIG = Path(__file__).resolve().parents[1] / "sweeps" / "tune_paper_start.toml"


def one(mode: str, horizon: float, batch: int, segment: int) -> dict:
    """Measure one configuration in this process (called in a fresh subprocess)."""
    import functools

    import jax
    import jax.numpy as jnp

    from anfc_jax._pytree import cast_floats
    from anfc_jax.tune.config import load_config
    from anfc_jax.tune.loss import GradSpec, SimSpec, plant_loss, traceable_batch_value_and_grad
    from anfc_jax.tune.plants import plant_batch

    cfg = load_config(CONFIG, [f"batch.train={batch}"])
    plants = plant_batch(cfg, "train", horizon)
    sim = SimSpec(n_steps=int(round(horizon / cfg["dt"])), transient=0.0, noisy=plants.noisy)
    u = cfg.space.from_gains(cfg.start_gains)
    base = cast_floats(cfg.start_gains, jnp.float32)
    per = functools.partial(
        plant_loss, space=cfg.space, loss=cfg.loss, sim=sim, grad=GradSpec(remat="none")
    )

    def forward(u_, base_, sc, keys):
        return jnp.mean(jax.vmap(lambda s, k: per(u_, base_, s, k)[0])(sc, keys))

    if MODES[mode] is None:
        fn = forward
    else:
        m, remat = MODES[mode]
        grad = GradSpec(mode=m, remat=remat, segment_steps=segment)
        fn = functools.partial(
            traceable_batch_value_and_grad, space=cfg.space, loss=cfg.loss, sim=sim, grad=grad
        )
    args = (u, base, plants.scenarios, plants.keys)
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    fwd = compiled if MODES[mode] is None else jax.jit(forward).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    jax.block_until_ready(fwd(*args))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def timed(f):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(*args))
        return time.perf_counter() - w, time.process_time() - c

    # interleaved, best of 3: the machine is shared, the ratio is what matters
    runs = [(timed(fwd), timed(compiled)) for _ in range(3)]
    f_wall, f_cpu = min(r[0][0] for r in runs), min(r[0][1] for r in runs)
    m_wall, m_cpu = min(r[1][0] for r in runs), min(r[1][1] for r in runs)
    xla = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
    return {
        "mode": mode,
        "horizon_s": horizon,
        "batch": batch,
        "n_steps": sim.n_steps,
        "segment_steps": segment if mode == "reverse_segment" else None,
        "n_params": cfg.space.size,
        "compile_s": compile_s,
        "wall_s": m_wall,
        "cpu_s": m_cpu,
        "forward_wall_s": f_wall,
        "forward_cpu_s": f_cpu,
        "ratio_wall": m_wall / f_wall,
        "ratio_cpu": m_cpu / f_cpu,
        "xla_bytes": int(xla),
        "xla_temp_bytes": int(mem.temp_size_in_bytes),
        "peak_rss_bytes": rss,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--horizons", type=float, nargs="+", default=[2.0, 10.0])
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    p.add_argument("--segment-steps", type=int, default=100)
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("tune_bench.json"))
    p.add_argument("--one", nargs=2, metavar=("MODE", "HORIZON"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        row = one(args.one[0], float(args.one[1]), args.batch, args.segment_steps)
        print(json.dumps(row))
        return 0
    rows = []
    for horizon in args.horizons:
        for mode in args.modes:
            cmd = [
                sys.executable,
                __file__,
                "--one",
                mode,
                str(horizon),
                "--batch",
                str(args.batch),
                "--segment-steps",
                str(args.segment_steps),
            ]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr[-2000:], file=sys.stderr)
                return 1
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(
                f"{mode:16s} {horizon:5.1f} s  compile {row['compile_s']:6.1f} s  "
                f"run {row['wall_s']:7.3f} s  x forward {row['ratio_wall']:5.2f} "
                f"(CPU {row['ratio_cpu']:5.2f})  XLA {row['xla_bytes'] / 2**20:8.1f} MiB  "
                f"RSS {row['peak_rss_bytes'] / 2**20:8.1f} MiB",
                flush=True,
            )
    print()
    print(
        "| mode | horizon (s) | batch | run (s) | forward (s) | x forward (wall) | x forward (CPU) "
        "| XLA memory (MiB) | peak RSS (MiB) | compile (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['mode']} | {r['horizon_s']:g} | {r['batch']} | {r['wall_s']:.3f} "
            f"| {r['forward_wall_s']:.3f} | {r['ratio_wall']:.2f} | {r['ratio_cpu']:.2f} "
            f"| {r['xla_bytes'] / 2**20:.1f} | {r['peak_rss_bytes'] / 2**20:.0f} "
            f"| {r['compile_s']:.1f} |"
        )
    meta = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    try:
        import jax

        meta["jax"] = jax.__version__
        meta["devices"] = [str(d) for d in jax.devices()]
    except ImportError:  # pragma: no cover
        pass
    args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
