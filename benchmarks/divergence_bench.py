"""Masking against the barrier surrogate (``loss.divergence``) on the soft-and-light corner of
the robustness box: the divergence rate of held-out plants after equal numbers of steps.

The corner: surface stiffness 2-4 kN/m and masses x0.5-x0.8 (the rest of the box of
sweeps/robustness_100k.toml as it is: joint and surface friction, noise, change times scaled to
the horizon). Both runs start from the same gains, see the same training plants and take the
same steps of the optimiser of sweeps/tune_rivals_anfc.toml (Adam, clip, CVaR 0.8, plant
clip); only ``loss.divergence`` differs. Every `--every` steps the held-out corner plants run
the exact model (`anfc_jax.tune.evaluate.batch_metrics`) and their divergence rate is logged.

    .venv/bin/python benchmarks/divergence_bench.py            # writes divergence_bench.json
    .venv/bin/python benchmarks/divergence_bench.py --start paper --steps 10
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
import tomllib
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "sweeps" / "tune_rivals_anfc.toml"
CORNER = {
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 4000.0},
    "mass_factor": {"dist": "uniform", "low": 0.5, "high": 0.8},
}


def run(args: argparse.Namespace) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from anfc_jax._pytree import cast_floats
    from anfc_jax.controllers import resolve
    from anfc_jax.tune.config import load_config
    from anfc_jax.tune.evaluate import batch_metrics
    from anfc_jax.tune.loop import apply_update, make_optimizer
    from anfc_jax.tune.loss import SimSpec, batch_value_and_grad
    from anfc_jax.tune.plants import plant_batch

    raw = tomllib.loads(CONFIG.read_text())
    raw["space"].update(CORNER)
    raw["start"] = args.start
    raw["batch"].update(train=args.train, heldout=args.heldout)
    cfg = load_config(raw)
    n_steps = int(round(args.horizon / cfg["dt"]))
    train = plant_batch(cfg, "train", args.horizon)
    held = plant_batch(cfg, "heldout", args.horizon)
    start = resolve("anfc").preset(args.start)
    base = cast_floats(start, jnp.float32)
    stage = dataclasses.replace(cfg.stages[0], duration=args.horizon, steps=args.steps)
    sim = SimSpec("anfc", cfg["dt"], n_steps, 0.2 * args.horizon, cfg["integrator"], True)
    project = jax.jit(cfg.space.project)
    out = {}
    for divergence in ("mask", "barrier"):
        loss = dataclasses.replace(cfg.loss, divergence=divergence)
        kw = dict(space=cfg.space, loss=loss, sim=sim, grad=cfg.grad)
        opt = make_optimizer(cfg, stage)
        u = cfg.space.from_gains(start, jnp.float32)
        opt_state = opt.init(u)
        log = []

        def held_rate(u_):
            m = batch_metrics(cfg.space.to_gains(u_, base), held.scenarios, held.keys, sim=sim)
            return float(np.mean(np.asarray(m["diverged"])))

        t_steps = 0.0
        for step in range(args.steps + 1):
            if step % args.every == 0:
                log.append({"step": step, "heldout_diverged": held_rate(u)})
            if step == args.steps:
                break
            t0 = time.perf_counter()
            value, g, info = batch_value_and_grad(u, base, train.scenarios, train.keys, **kw)
            u, opt_state, _ = apply_update(opt, project, u, opt_state, g)
            jax.block_until_ready(u)
            t_steps += time.perf_counter() - t0 if step else 0.0
            if step % args.every == 0:
                log[-1].update(loss=float(value), train_diverged=float(jnp.mean(info["diverged"])))
            rate = float(jnp.mean(info["diverged"]))
            dt_step = time.perf_counter() - t0
            print(
                divergence,
                step,
                f"{float(value):.1f}",
                f"{rate:.3f}",
                f"{dt_step:.2f} s",
                flush=True,
            )
        out[divergence] = {"log": log, "step_s": t_steps / max(1, args.steps - 1)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--start", default="working", help="the ANFC preset both runs start from")
    p.add_argument("--train", type=int, default=64)
    p.add_argument("--heldout", type=int, default=256)
    p.add_argument("--horizon", type=float, default=2.5)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("divergence_bench.json"))
    args = p.parse_args(argv)
    import jax

    result = {
        "machine": platform.processor() or platform.machine(),
        "devices": len(jax.local_devices()),
        "settings": vars(args) | {"json": args.json.name},
        "runs": run(args),
    }
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    for name, r in result["runs"].items():
        rates = " ".join(f"{e['step']}:{e['heldout_diverged']:.3f}" for e in r["log"])
        print(f"{name:8s} held-out divergence rate by step {rates}  ({r['step_s']:.2f} s/step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
