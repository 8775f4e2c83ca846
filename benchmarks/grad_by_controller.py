"""The tuning gradient of each controller against its own forward pass, side by side.

For each of the six `sweeps/tune_rivals_*.toml` (the same plants, loss, CVaR and remat for all;
noisy plants of the robustness box): one `batch_value_and_grad` of `--batch` training plants
over `--horizon` s against one forward `simulate_batch` of the same plants, gains, horizon and
devices (the library's default: one host device per core), each the best of `--repeats` calls
after a warm-up, in one process (each controller compiles its own two programs).

    .venv/bin/python benchmarks/grad_by_controller.py --json benchmarks/grad_by_controller.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ("anfc", "slotine_li", "impedance", "pid_force", "ctm_i", "ctm")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--horizon", type=float, default=2.5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp

    import anfc_jax as anfc
    from anfc_jax import bench_worker as bw
    from anfc_jax._pytree import cast_floats
    from anfc_jax.tune.config import load_config
    from anfc_jax.tune.loss import SimSpec, batch_value_and_grad
    from anfc_jax.tune.plants import plant_batch

    def best(fn):
        fn()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    def one(name: str) -> dict:
        cfg = load_config(str(ROOT / "sweeps" / f"tune_rivals_{name}.toml"),
                          [f"batch.train={args.batch}"])  # fmt: skip
        plants = plant_batch(cfg, "train", args.horizon)
        n_steps, transient = int(round(args.horizon / cfg["dt"])), 0.2 * args.horizon
        sim = SimSpec(cfg["controller"], cfg["dt"], n_steps, transient, cfg["integrator"],
                      plants.noisy)  # fmt: skip
        base = cast_floats(cfg.start_gains, jnp.float32)
        u = cfg.space.from_gains(cfg.start_gains, jnp.float32)
        kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=cfg.grad)
        gains = cfg.space.to_gains(u, base)

        def grad():
            return jax.block_until_ready(
                batch_value_and_grad(u, base, plants.scenarios, plants.keys, **kw)
            )

        def forward():
            t = anfc.simulate_batch(plants.scenarios, cfg["controller"], gains,
                                    duration=args.horizon, key=plants.keys, record=False,
                                    transient=transient)  # fmt: skip
            return jax.block_until_ready(t.metrics)

        tg, tf = best(grad), best(forward)
        return {"controller": name, "parameters": int(cfg.space.size), "grad_s": tg,
                "forward_s": tf, "ratio": tg / tf, "batch": args.batch,
                "horizon_s": args.horizon, "devices": len(jax.devices())}  # fmt: skip

    rows = []
    print("| controller | tuned parameters | gradient (s) | forward (s) | gradient / forward |")
    print("|---|---|---|---|---|")
    for name in args.controllers:
        r = one(name)
        rows.append(r)
        print(f"| {name} | {r['parameters']} | {r['grad_s']:.3f} | {r['forward_s']:.3f} | "
              f"{r['ratio']:.2f} |", flush=True)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"machine": bw.machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
