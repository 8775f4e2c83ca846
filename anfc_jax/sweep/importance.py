"""Importance sampling of rare failures: the weights, the weighted estimate, the proposal fit.

An ``importance`` design (`anfc_jax.sweep.design`) draws rows from a proposal q on the unit
cube; `importance_weights` gives each row's likelihood ratio 1 / q(u), `importance_estimate`
the weighted failure estimate with its standard error and its variance against plain Monte
Carlo at the same number of runs, and `fit_proposal` fits the proposal from a first pass
(cross-entropy on its failures, or on the rows closest to failing by `failure_score`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from anfc_jax.sweep.intervals import z_score
from anfc_jax.sweep.table import as_columns

__all__ = ["failure_score", "fit_proposal", "importance_estimate", "importance_weights"]


def importance_weights(space: Any, seed: int, indices: np.ndarray) -> np.ndarray:
    """Likelihood ratios p(x) / q(x) = 1 / q(u) of the rows of an ``importance`` design."""
    if space.design.kind != "importance":
        raise ValueError(f"space.design = {space.design.kind!r} is not an importance design")
    u = space.unit_points(seed, np.asarray(indices, np.int64))
    return 1.0 / space.design.proposal_density(u, space.random_names)


def importance_estimate(
    fail: np.ndarray, weights: np.ndarray, level: float = 0.95
) -> dict[str, float]:
    """The importance-sampling estimate of a failure rate, against plain Monte Carlo.

    p = mean(w 1[fail]) with variance var(w 1[fail]) / N (normal interval, clipped at 0);
    ``mc_variance`` = p (1 - p) / N is plain Monte Carlo's at the same N and rate;
    ``variance_ratio`` = mc_variance / variance (> 1: importance sampling wins), and
    ``equivalent_mc_runs`` = N times it; ``ess`` is Kish's effective sample size of the weights.
    """
    f = np.asarray(fail, float)
    w = np.asarray(weights, float)
    n = len(f)
    wf = w * f
    p = float(wf.mean())
    var = float(wf.var(ddof=1) / n) if n > 1 else float("nan")
    z = z_score(level)
    se = math.sqrt(var) if var == var else float("nan")
    mc_var = p * (1 - p) / n
    ratio = mc_var / var if var > 0 else float("nan")
    return {
        "n": n,
        "failures": int(f.sum()),
        "rate": p,
        "se": se,
        "lo": max(0.0, p - z * se),
        "hi": p + z * se,
        "variance": var,
        "mc_variance": mc_var,
        "variance_ratio": ratio,
        "equivalent_mc_runs": n * ratio if ratio == ratio else float("nan"),
        "ess": float(w.sum() ** 2 / np.sum(w**2)),
        "mean_weight": float(w.mean()),
        **({} if var > 0 else {"note": _no_variance_note(n, int(f.sum()))}),
    }


def _no_variance_note(n: int, failures: int) -> str:
    if n < 2:
        return "fewer than 2 runs: variance, se and the variance ratio are undefined"
    return (
        f"weighted indicator has zero variance ({failures} failures in {n} runs): the variance "
        "ratio and equivalent MC runs are undefined"
    )


def failure_score(table: Any, success: Mapping[str, float]) -> np.ndarray:
    """How close each row is to failing: max over the specs of metric / bound (+inf diverged).

    A row meets the spec (`anfc_jax.metrics.meets_spec`) exactly when its score is below 1
    (a diverged row scores +inf, a NaN metric +inf); the importance-sampling fit
    uses the highest scores as its elite set when the first pass has few failures.
    """
    t = as_columns(table)
    score = np.zeros(len(t["diverged"]))
    with np.errstate(over="ignore", invalid="ignore"):
        for m, bound in success.items():
            score = np.maximum(score, np.nan_to_num(t[m].astype(float), nan=np.inf) / bound)
    return np.where(t["diverged"].astype(bool), np.inf, score)


def fit_proposal(
    u: np.ndarray,
    fail: np.ndarray,
    names: Sequence[str],
    *,
    score: np.ndarray | None = None,
    elite: float = 0.02,
    defensive: float = 0.3,
    widen: float = 1.5,
    min_failures: int = 5,
) -> dict[str, Any]:
    """An ``importance`` design table fitted to the failures of a first pass (cross-entropy).

    The elite set is the failing rows, plus, with a `score` (`failure_score`), the fraction
    `elite` of rows that came closest to failing. For each name whose elite coordinates (on
    the unit cube) are not uniform-looking -- mean more than 3 standard errors from 0.5, or
    variance below half the uniform's 1/12 -- a Beta(a, b) with the elite mean and `widen`
    times its variance, kept unimodal (a, b >= 1, by narrowing it at the same mean: a U-shaped
    fit would put the proposal's mass on both ends); the other names stay uniform. A mixture
    with the nominal (uniform) density of weight `defensive` bounds every weight by
    1 / defensive.

    Args:
      u: (N, d) unit-cube points of the first pass (`ParameterSpace.unit_points`).
      fail: (N,) failure indicator of the first pass.
      names: the d names (the space's `random_names`).
    """
    u = np.asarray(u, float)
    fail = np.asarray(fail, bool)
    if fail.sum() < min_failures:
        raise ValueError(
            f"fit_proposal: {int(fail.sum())} failures in the first pass; need at least "
            f"{min_failures} (run a larger first pass)"
        )
    sel = fail.copy()
    if score is not None:
        sel |= np.asarray(score, float) >= np.quantile(score, 1 - elite)
    x_el = u[sel]
    se = math.sqrt(1 / 12 / len(x_el))
    prop: dict[str, dict[str, float]] = {}
    for k, n in enumerate(names):
        m, v = float(x_el[:, k].mean()), float(x_el[:, k].var(ddof=1))
        if abs(m - 0.5) <= 3 * se and v >= 0.5 / 12:
            continue
        v = min(widen * v, 0.95 * m * (1 - m))
        common = m * (1 - m) / v - 1
        a, b = m * common, (1 - m) * common
        shrink = max(1.0, 1.0 / min(a, b))  # unimodal
        prop[str(n)] = {"a": round(a * shrink, 4), "b": round(b * shrink, 4)}
    if not prop:
        raise ValueError("fit_proposal: the failures look uniform in every name; use plain MC")
    return {"kind": "importance", "defensive": defensive, "proposal": prop}
