"""`run_tuning`: config in, tuned gains, history, tables and figures out (what `anfc tune` runs).

Output directory: ``manifest.json`` (resolved config, its hash, overrides, package version),
``checkpoint.npz`` (tuner state, for ``resume``), ``history.csv`` (one row per step),
``tuned_gains.json`` (`anfc_jax.gains_io` format: `anfc paper --gains FILE` reads it),
``evaluation.csv`` / ``evaluation.md`` / ``paper_cases.csv`` and ``loss_curve.png`` /
``gains_history.png``; ``anfc-run.json`` says it holds a tuning run (`anfc_jax.run_dir`). A run
stopped by its skipped steps (`anfc_jax.tune.loop.SkippedStepsError`) writes its checkpoint and
history.csv, then raises.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

import anfc_jax
from anfc_jax import run_dir
from anfc_jax.controllers import AnfcGains
from anfc_jax.gains_io import save_gains
from anfc_jax.jsonio import dump_json
from anfc_jax.tune.config import TuneConfig, load_config
from anfc_jax.tune.evaluate import evaluate_run, plot_history
from anfc_jax.tune.loop import CHECKPOINT, HISTORY_KEYS, SkippedStepsError, tune


def write_history(path: Path, history: list[dict[str, Any]], labels: list[str]) -> None:
    """history.csv: the HISTORY_KEYS columns, then one column per tuned gains entry."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*HISTORY_KEYS, *labels])
        for r in history:
            w.writerow([r[k] for k in HISTORY_KEYS] + r["values"])


def run_tuning(
    config: str | Path | TuneConfig,
    out: str | Path,
    *,
    resume: bool = False,
    quiet: bool = False,
    overrides: list[str] | None = None,
    evaluate: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Tune, save the tuned gains and, unless `evaluate` is False, evaluate them.

    `out` must be new, empty or hold a tuning run: that run is continued with `resume`,
    replaced with `overwrite`, and refused without either (`anfc_jax.run_dir.claim`).

    Returns:
      {"gains": tuned gains, "state": final TunerState, "evaluation": summary rows,
       "paper_cases": paper-case rows}.
    """
    cfg = config if isinstance(config, TuneConfig) else load_config(config, overrides)
    out = Path(out)
    found = run_dir.describe(out)
    if resume and (found is None or found.kind == "tune") and not (out / CHECKPOINT).is_file():
        raise ValueError(
            f"--resume: {out} holds no tuning run to resume (no {CHECKPOINT}): drop --resume "
            "to start one"
        )
    run_dir.claim(out, "tune", resume=resume, overwrite=overwrite)  # another kind: refused
    manifest = {
        "config": cfg.raw,
        "config_hash": cfg.hash,
        "overrides": overrides or [],
        "version": anfc_jax.__version__,
    }
    dump_json(out / "manifest.json", manifest, default=str)
    labels = cfg.space.labels()
    try:
        state = tune(cfg, out, resume=resume, quiet=quiet)
    except SkippedStepsError as e:  # the steps it took, skipped ones included, then the error
        write_history(out / "history.csv", e.state.history, labels)
        raise
    tuned = cfg.space.to_gains(np.asarray(state.u), cfg.start_gains)
    save_gains(tuned, out / "tuned_gains.json")
    write_history(out / "history.csv", state.history, labels)
    result: dict[str, Any] = {"gains": tuned, "state": state, "evaluation": [], "paper_cases": []}
    if state.history:
        log = [s.transform == "log" for s in cfg.space.specs for _ in range(s.size)]
        plot_history(state.history, labels, out, log)
    if evaluate:
        sets: dict[str, Any] = {}
        if cfg["controller"] == "anfc":
            sets["paper"] = AnfcGains.paper()
        if cfg["start"] != "paper":
            sets["start"] = cfg.start_gains
        sets["tuned"] = tuned
        if cfg["controller"] == "anfc":
            sets["working"] = AnfcGains.working()
        rows, paper = evaluate_run(cfg, sets, out, quiet=quiet)
        result["evaluation"], result["paper_cases"] = rows, paper
    return result
