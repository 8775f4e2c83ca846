"""The tuning gradient at the sweeps' scale: one `batch_value_and_grad` (the tuning step's
gradient, sweeps/tune_rivals_anfc.toml: ANFC, noisy plants of the robustness box, CVaR 0.8,
segment remat, plant clip) against one forward `simulate_batch` of the same plants, horizon
and devices, for this tree and a previous one, 1 and 2 host devices, side by side in one run.

Each (tree, devices, batch, horizon, tile) runs in a fresh process: compile time of the first
gradient call, then `--repeats` interleaved pairs (forward, gradient) timed, the best of each
(wall and process CPU time), and the process's peak RSS. The machine may be shared: compare
the ratios of one row, and rows of one run.

    .venv/bin/python benchmarks/grad_scale_bench.py --base /tmp/base20   # grad_scale_bench.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "sweeps" / "tune_rivals_anfc.toml"

WORKER = r"""
import json, resource, sys, time
import jax, jax.numpy as jnp
import anfc_jax as anfc
from anfc_jax._pytree import cast_floats
from anfc_jax.tune import loss as tl
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import SimSpec, batch_value_and_grad
from anfc_jax.tune.plants import plant_batch
config, batch, horizon, tile, repeats = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), \
    sys.argv[4], int(sys.argv[5])
if tile != "default":
    tl.grad_tile = lambda: None if tile == "none" else int(tile)
cfg = load_config(config, [f"batch.train={batch}"])
plants = plant_batch(cfg, "train", horizon)
n_steps = int(round(horizon / cfg["dt"]))
transient = 0.2 * horizon
sim = SimSpec(cfg["controller"], cfg["dt"], n_steps, transient, cfg["integrator"], plants.noisy)
base = cast_floats(cfg.start_gains, jnp.float32)
u = cfg.space.from_gains(cfg.start_gains, jnp.float32)
kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=cfg.grad)
gains = cfg.space.to_gains(u, base)
def grad():
    return jax.block_until_ready(batch_value_and_grad(u, base, plants.scenarios, plants.keys, **kw))
def forward():
    t = anfc.simulate_batch(plants.scenarios, "anfc", gains, duration=horizon, key=plants.keys,
                            record=False, transient=transient)
    return jax.block_until_ready(t.metrics)
t0 = time.perf_counter(); grad(); first = time.perf_counter() - t0
forward()
def timed(f):
    w, c = time.perf_counter(), time.process_time(); f()
    return time.perf_counter() - w, time.process_time() - c
runs = [(timed(forward), timed(grad)) for _ in range(repeats)]
fw, fc = min(r[0][0] for r in runs), min(r[0][1] for r in runs)
gw, gc = min(r[1][0] for r in runs), min(r[1][1] for r in runs)
print("ROW " + json.dumps({"devices": len(jax.local_devices()), "first_s": first,
    "grad_s": gw, "grad_cpu_s": gc, "forward_s": fw, "forward_cpu_s": fc,
    "ratio": gw / fw, "ratio_cpu": gc / fc, "grad_Msteps_s": batch * n_steps / gw / 1e6,
    "forward_Msteps_s": batch * n_steps / fw / 1e6,
    "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def one(tree: Path, devices: int, batch: int, horizon: float, tile: str, repeats: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ANFC_HOST_DEVICES")}
    env.update(PYTHONPATH=str(tree), JAX_PLATFORMS="cpu", ANFC_HOST_DEVICES="0")
    if devices > 1:
        env["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={devices} "
                            "--xla_cpu_multi_thread_eigen=false")  # fmt: skip
    cmd = [sys.executable, "-c", WORKER, str(tree / "sweeps" / CONFIG.name), str(batch),
           str(horizon), tile, str(repeats)]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tree)
    rows = [x for x in out.stdout.splitlines() if x.startswith("ROW ")]
    if not rows:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(rows[-1][4:])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--base", type=Path, default=None, help="a previous source tree to compare")
    p.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    p.add_argument("--horizons", type=float, nargs="+", default=[2.5])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    p.add_argument("--tiles", nargs="+", default=["default"], help="this tree: default, none, N")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("grad_scale_bench.json"))
    args = p.parse_args(argv)
    trees = [("this", ROOT)] + ([("previous", args.base.resolve())] if args.base else [])
    rows = []
    for horizon, batch, dev in itertools.product(args.horizons, args.batches, args.devices):
        for label, tree in trees:
            for tile in args.tiles if label == "this" else ["default"]:
                r = one(tree, dev, batch, horizon, tile, args.repeats)
                r.update(tree=label, batch=batch, horizon_s=horizon, tile=tile)
                rows.append(r)
                print(json.dumps(r), flush=True)
                args.json.write_text(json.dumps({"machine": platform.processor(),
                                                 "rows": rows}, indent=1) + "\n")  # fmt: skip
    print(
        "| tree | devices | plants | horizon (s) | tile | gradient (s) | forward (s) | ratio "
        "(wall) | ratio (CPU) | gradient M steps/s | first call (s) | peak RSS (MiB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['tree']} | {r['devices']} | {r['batch']} | {r['horizon_s']} | {r['tile']} | "
              f"{r['grad_s']:.2f} | {r['forward_s']:.3f} | {r['ratio']:.1f} | "
              f"{r['ratio_cpu']:.1f} | {r['grad_Msteps_s']:.2f} | {r['first_s']:.1f} | "
              f"{r['peak_rss_MiB']:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
