"""Held-out evaluation of tuned gains with the exact model, and the figures of a tuning run.

Every number here comes from `anfc_jax.loop.rollout` (record=False): the exact sign at a
boundary layer of 0, no smooth twins. `evaluate_run` compares gains sets (paper, start, tuned,
and any others) on the held-out plants (their own seed) and on the six paper cases, and writes
`evaluation.csv` / `evaluation.md` (mean, p95 and worst RMS position and force error, divergence
rate and mean cost per gains set and horizon) and `paper_cases.csv` with the paper-case
thresholds; `plot_history` draws the loss curve and the gains over iterations.
"""

from __future__ import annotations

import csv
import functools
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.loop import LoopSpec, rollout
from anfc_jax.metrics import meets_spec
from anfc_jax.plots import file_subplots
from anfc_jax.tune.loss import LossSpec, SimSpec, tracking_cost
from anfc_jax.tune.plants import paper_batch, plant_batch

Array = jax.Array

# The simulator issue's paper-case thresholds over t in [2, 10] s: (position m, force N).
THRESHOLDS = {"noise": (0.01, 1.0)}
DEFAULT_THRESHOLD = (0.005, 0.5)


@functools.partial(jax.jit, static_argnames=("sim",))
def batch_metrics(gains: Any, sc: Any, keys: Array, *, sim: SimSpec) -> dict[str, Array]:
    """Exact metrics of every plant of a stacked scenario, (B, 2) keys (vmapped loop.rollout)."""

    def one(s: Any, k: Array) -> dict[str, Array]:
        spec = LoopSpec(sim.controller, sim.n_steps, integrator=sim.integrator, noisy=sim.noisy)
        m, _ = rollout(s, gains, k, sim.dt, sim.transient, spec)
        return m

    return jax.vmap(one)(sc, keys)


def batch_cost(gains: Any, sc: Any, keys: Array, *, sim: SimSpec, loss: LossSpec) -> Array:
    """Per-plant tracking cost (`tracking_cost`) with the exact model, shape (B,)."""
    return tracking_cost(batch_metrics(gains, sc, keys, sim=sim), loss)


def summarize(metrics: dict[str, Array], costs: Array) -> dict[str, float]:
    """Mean, p95 and worst RMS errors (over the non-diverged), divergence rate, mean cost."""
    out: dict[str, float] = {}
    div = np.asarray(metrics["diverged"], bool)
    for name, unit in (("rms_position_error", "m"), ("rms_force_error", "N")):
        v = np.asarray(metrics[name], np.float64)
        v = np.where(div, np.inf, v)
        ok = v[~div]
        out[f"{name}_mean_{unit}"] = float(np.mean(ok)) if ok.size else math.inf
        out[f"{name}_p95_{unit}"] = float(np.percentile(ok, 95)) if ok.size else math.inf
        out[f"{name}_worst_{unit}"] = float(np.max(v))
    out["divergence_rate"] = float(np.mean(div))
    out["mean_cost"] = float(np.mean(np.asarray(costs, np.float64)))
    return out


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.4g}"
    return str(v)


def markdown_table(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """A GitHub-flavoured Markdown table of the rows."""
    cols = columns or list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def evaluate_run(
    cfg: Any, gains_sets: dict[str, Any], out: str | Path, *, quiet: bool = False
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Evaluate gains sets on the held-out plants and the paper cases; write the tables.

    Returns:
      (summary rows per gains set, plant set and horizon; paper-case rows per gains set and case).
    """
    out = Path(out)
    ev = cfg["evaluate"]
    dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32
    cast = {k: cast_floats(g, dtype) for k, g in gains_sets.items()}
    rows, paper_rows = [], []
    for duration in ev["durations"]:
        sets = {"heldout": plant_batch(cfg, "heldout", duration)}
        if ev["paper_cases"]:
            sets["paper_cases"] = paper_batch(dtype, ev["seed"])
        for set_name, batch in sets.items():
            sim = SimSpec(
                cfg["controller"],
                cfg["dt"],
                int(round(duration / cfg["dt"])),
                ev["transient"],
                cfg["integrator"],
                batch.noisy,
            )
            for label, gains in cast.items():
                m = batch_metrics(gains, batch.scenarios, batch.keys, sim=sim)
                costs = tracking_cost(m, cfg.loss)
                rows.append(
                    {
                        "gains": label,
                        "plants": set_name,
                        "n": len(batch.labels),
                        "duration_s": duration,
                        **summarize(m, costs),
                    }
                )
                if set_name == "paper_cases" and duration == max(ev["durations"]):
                    paper_rows += _paper_rows(label, batch.labels, m)
    _write_csv(out / "evaluation.csv", rows)
    text = "# Held-out evaluation (exact model)\n\n" + markdown_table(rows) + "\n"
    if paper_rows:
        _write_csv(out / "paper_cases.csv", paper_rows)
        text += (
            f"\n## Paper cases, t in [{ev['transient']:g}, {max(ev['durations']):g}] s\n\n"
            + markdown_table(paper_rows)
            + "\n"
        )
    (out / "evaluation.md").write_text(text)
    if not quiet:
        print(text)
    return rows, paper_rows


def _paper_rows(label: str, cases: tuple[str, ...], m: dict[str, Array]) -> list[dict[str, Any]]:
    rows = []
    for i, case in enumerate(cases):
        pos_lim, force_lim = THRESHOLDS.get(case, DEFAULT_THRESHOLD)
        pos = float(m["rms_position_error"][i])
        force = float(m["rms_force_error"][i])
        div = bool(m["diverged"][i])
        met = meets_spec(
            {"diverged": div, "rms_position_error": pos, "rms_force_error": force},
            {"rms_position_error": pos_lim, "rms_force_error": force_lim},
        )
        rows.append(
            {
                "gains": label,
                "case": case,
                "rms_position_error_m": pos,
                "rms_force_error_N": force,
                "diverged": div,
                "meets_threshold": bool(met),
            }
        )
    return rows


def plot_history(
    history: list[dict[str, Any]], labels: list[str], out: str | Path, log_scale: list[bool]
) -> None:
    """loss_curve.png (training and validation loss per step) and gains_history.png."""
    out = Path(out)
    step = np.array([r["step"] for r in history])
    loss = np.array([r["loss"] for r in history])
    val = np.array([r["validation"] for r in history])
    stage = np.array([r["stage"] for r in history])
    fig, ax = file_subplots(figsize=(8, 4))
    ax.semilogy(step, loss, lw=1, label="training loss (smooth model)")
    has = np.isfinite(val)
    ax.semilogy(step[has], val[has], "o", ms=3, label="validation cost (exact model)")
    for s in np.flatnonzero(np.diff(stage)) + 1:
        ax.axvline(step[s] - 0.5, color="0.8", lw=0.8)
    ax.set_xlabel("optimiser step (vertical lines: next curriculum stage)")
    ax.set_ylabel("loss (1 = a threshold-level error)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss_curve.png", dpi=120)

    u = np.array([r["values"] for r in history])
    names = sorted(
        {lab.split("[")[0] for lab in labels}, key=[x.split("[")[0] for x in labels].index
    )
    ncol = min(3, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = file_subplots(nrow, ncol, figsize=(4 * ncol, 2.6 * nrow), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        cols = [j for j, lab in enumerate(labels) if lab.split("[")[0] == name]
        for j in cols:
            ax.plot(step, u[:, j], lw=1, label=labels[j][len(name) :] or name)
        if log_scale[cols[0]]:
            ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        if len(cols) > 1:
            ax.legend(fontsize=6)
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    fig.supxlabel("optimiser step")
    fig.tight_layout()
    fig.savefig(out / "gains_history.png", dpi=120)
