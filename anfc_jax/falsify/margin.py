"""The robustness margin: the largest scale alpha of the box around the nominal plant for which
the search finds no violation within its budget, by bisection.

``Box.scaled(alpha)`` scales every coordinate around the nominal plant in its search scale
(alpha = 1 is the config's box, alpha = 0 the nominal plant). The nominal plant is evaluated
first (if it violates the spec, the margin is 0); then the search runs at ``alpha_max`` (if it
finds nothing, the margin is reported as at least alpha_max) and bisection halves
[alpha_ok, alpha_fail] ``iterations`` times. Every search at every alpha uses the same seed,
so the candidates are the same points of the unit cube mapped into the scaled boxes.

This is a bound found by search, not a proof: no violation was found up to the reported
alpha, but a stronger search might find one below it; only the witness at alpha_fail is a
certificate (it proves the true margin is below alpha_fail).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.falsify.box import Box, check_nominal_inside
from anfc_jax.falsify.config import FalsifyConfig, load_config
from anfc_jax.falsify.report import resimulate, save_witness
from anfc_jax.falsify.run import make_evaluator
from anfc_jax.falsify.search import run_trials
from anfc_jax.plots import member, scenario_figure
from anfc_jax.sweep.store import write_json

NOT_A_PROOF = (
    "a bound found by search, not a proof: the search found no violation for alpha <= "
    "alpha_margin within its budget, but a stronger search might find one below it; the "
    "witness at alpha_fail proves that the true margin is below alpha_fail"
)


def _check_scaled(cfg: FalsifyConfig, box: Box, where: str) -> None:
    """Build the plants at the scaled box's extremes (one field at a time, and all corners low
    and high) so a non-physical scale fails here, naming the key."""
    space = cfg.sweep.space
    fixed = {n: d.params["value"] for n, d in space.dists.items() if d.kind == "fixed"}
    nom = dict(zip(box.names, box.nominal, strict=True))
    points = [
        dict(zip(box.names, box.low, strict=True)),
        dict(zip(box.names, box.high, strict=True)),
    ]
    for n, lo, hi in zip(box.names, box.low, box.high, strict=True):
        points += [{**nom, n: lo}, {**nom, n: hi}]
    for p in points:
        try:
            space.build({k: np.asarray([v]) for k, v in {**fixed, **p}.items()}, 1)
        except ValueError as e:
            raise ValueError(f"{where}: the box scaled by it is not physical: {e}") from None


def _search(cfg: FalsifyConfig, box: Box) -> dict[str, Any]:
    ev = make_evaluator(cfg, box)
    s = dataclasses.replace(cfg.search, seed=cfg.search.seed)
    log = run_trials(ev, cfg.margin.method, [0], s, cfg.margin.budget)[0]
    u = np.concatenate(log.u)
    rho = np.concatenate(log.rho)
    j = int(np.argmin(rho))
    return {
        "falsified": bool(rho[j] < 0),
        "best_value": float(rho[j]),
        "best_u": u[j],
        "best_params": {n: float(v[j]) for n, v in box.values(u).items()},
        "simulations": log.used,
    }


def robustness_margin(
    config: str | Path | Mapping[str, Any] | FalsifyConfig,
    out_dir: str | Path | None = None,
    *,
    overrides: Iterable[str] = (),
    quiet: bool = True,
) -> dict[str, Any]:
    """Bisect on the box scale alpha for the first alpha at which the search finds a violation.

    Args:
      config: a TOML path, a config dict or a loaded config; ``[margin]`` sets the search
        method and budget at each alpha, ``alpha_max`` and the number of bisection steps,
        ``nominal`` of ``[falsify]`` the nominal plant (it must lie in the box).
      out_dir: if given, ``margin.json`` and the witness (``margin_witness.npz`` / ``.png``,
        the plant at alpha_fail re-simulated with its time series) are written there.
      overrides: ``KEY=VALUE`` strings (ignored when `config` is already loaded).
      quiet: no per-alpha lines on stderr.

    Returns:
      ``alpha_margin`` (the largest alpha tried without a violation found), ``alpha_fail``
      (the smallest alpha with one; None if none up to alpha_max), ``witness`` (its plant and
      rho), ``history`` (every alpha tried), ``note`` (`NOT_A_PROOF`).
    """
    import sys

    t0 = time.perf_counter()
    cfg = config if isinstance(config, FalsifyConfig) else load_config(config, overrides)
    check_nominal_inside(cfg.box)
    mg = cfg.margin
    _check_scaled(cfg, cfg.box.scaled(mg.alpha_max), f"config.margin.alpha_max = {mg.alpha_max:g}")

    history: list[dict[str, Any]] = []

    def record(alpha: float, res: dict[str, Any]) -> None:
        history.append({"alpha": alpha, **{k: v for k, v in res.items() if k != "best_u"}})
        if not quiet:
            state = "violation" if res["falsified"] else "no violation"
            print(
                f"alpha = {alpha:.4g}: {state} (best rho {res['best_value']:.3g}, "
                f"{res['simulations']:.0f} simulations)",
                file=sys.stderr,
            )

    nominal_box = cfg.box.scaled(0.0)
    rho0, _ = make_evaluator(cfg, nominal_box).forward(np.full((1, cfg.box.dim), 0.5))
    nominal = {
        "falsified": bool(rho0[0] < 0),
        "best_value": float(rho0[0]),
        "best_u": np.full(cfg.box.dim, 0.5),
        "best_params": dict(zip(cfg.box.names, cfg.box.nominal, strict=True)),
        "simulations": 1.0,
    }
    record(0.0, nominal)
    lo, hi, witness = 0.0, None, None
    if nominal["falsified"]:
        hi, witness = 0.0, (nominal_box, nominal)
    else:
        res = _search(cfg, cfg.box.scaled(mg.alpha_max))
        record(mg.alpha_max, res)
        if res["falsified"]:
            hi, witness = mg.alpha_max, (cfg.box.scaled(mg.alpha_max), res)
            for _ in range(mg.iterations):
                mid = 0.5 * (lo + hi)
                box = cfg.box.scaled(mid)
                res = _search(cfg, box)
                record(mid, res)
                if res["falsified"]:
                    hi, witness = mid, (box, res)
                else:
                    lo = mid
        else:
            lo = mg.alpha_max
    out: dict[str, Any] = {
        "alpha_margin": lo,
        "alpha_fail": hi,
        "alpha_max": mg.alpha_max,
        "method": mg.method,
        "budget_per_alpha": mg.budget,
        "nominal": dict(zip(cfg.box.names, cfg.box.nominal, strict=True)),
        "witness": None
        if witness is None
        else {
            "alpha": hi,
            "objective": witness[1]["best_value"],
            "params": witness[1]["best_params"],
        },
        "history": history,
        "simulations": float(sum(h["simulations"] for h in history)),
        "wall_s": time.perf_counter() - t0,
        "note": NOT_A_PROOF,
    }
    if hi is None:
        out["note"] = (
            f"no violation found up to alpha_max = {mg.alpha_max:g}: the margin is at least that "
            "as far as this search can tell; " + NOT_A_PROOF
        )
    if out_dir is not None:
        _write(cfg, out, witness, Path(out_dir))
    return out


def _write(cfg: FalsifyConfig, out: dict[str, Any], witness: Any, root: Path) -> None:
    root.mkdir(parents=True, exist_ok=True)
    if witness is not None:
        box, res = witness
        traj = resimulate(cfg, box, res["best_u"][None])
        extra = {n: v for n, v in res["best_params"].items()}
        extra["alpha"] = out["alpha_fail"]
        extra["search_objective"] = res["best_value"]
        save_witness(root / "margin_witness.npz", traj, 0, extra)
        params = ", ".join(f"{n} = {v:.4g}" for n, v in res["best_params"].items())
        title = f"{cfg.name}: first violation at alpha = {out['alpha_fail']:.4g}\n{params}"
        scenario_figure(member(traj, 0), title, root / "margin_witness.png")
    write_json(root / "margin.json", out)
