"""Sobol' indices of a sweep's outputs: from a Saltelli design, or first-order from any sample.

- From the Saltelli design (`anfc_jax.sweep.design`): first order by Saltelli et al. (2010),
  S_i = mean(f(B) (f(AB_i) - f(A))) / V, total by Jansen (1999),
  ST_i = mean((f(A) - f(AB_i))^2) / (2 V), V the variance of f over A and B -- the estimators
  of SALib's Sobol' analysis (SALib.analyze.sobol) -- with percentile-bootstrap intervals
  over the base points (`sobol_indices`).
- For any other design, first-order indices from the given data (binned correlation ratio,
  bias-corrected: `first_order_given_data`).

The outputs (`sensitivity_outputs`) are the failure indicator (1 - `anfc_jax.metrics.meets_spec`),
divergence, log10 of each error metric capped at `LOG_CAPS`, and the contact-loss fraction;
`sobol_table` gives every output's indices per controller.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from anfc_jax.metrics import METRIC_NAMES, meets_spec
from anfc_jax.sweep.intervals import z_score
from anfc_jax.sweep.table import as_columns, controllers_of

__all__ = [
    "LOG_CAPS",
    "first_order_given_data",
    "sensitivity_outputs",
    "sobol_indices",
    "sobol_table",
]

# Caps of the log-error outputs of the Sobol' analysis: a diverged row (+inf) counts as the cap.
LOG_CAPS = {
    "rms_position_error": 1.0,  # m
    "max_position_error": 1.0,  # m
    "rms_force_error": 100.0,  # N
    "max_force_error": 100.0,  # N
    "peak_torque": 1e4,  # N m
}


def sensitivity_outputs(
    table: Any, success: Mapping[str, float], rows: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The outputs whose Sobol' indices the report computes, per row (float64).

    ``failure`` (1 - `anfc_jax.metrics.meets_spec`), ``diverged`` (0/1), ``log10 <error>`` of
    each error metric and the peak torque, capped at `LOG_CAPS` (a diverged row's +inf counts
    as the cap), and the contact-loss fraction as it is.
    """
    t = as_columns(table)
    if rows is not None:
        t = {k: v[rows] for k, v in t.items()}
    ok = meets_spec(t, success)
    out = {"failure": (~ok).astype(float), "diverged": t["diverged"].astype(bool).astype(float)}
    for m in METRIC_NAMES:
        if m in LOG_CAPS:
            v = np.nan_to_num(t[m].astype(float), nan=np.inf)
            out[f"log10 {m}"] = np.log10(np.clip(v, 1e-12, LOG_CAPS[m]))
        elif m == "contact_loss_fraction":
            out[m] = t[m].astype(float)
    return out


def _saltelli(y: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f(A) (N,), f(B) (N,), f(AB) (N, d)) from rows in Saltelli block order."""
    y = np.asarray(y, float)
    if y.ndim != 1 or len(y) % (d + 2):
        raise ValueError(f"y must be 1-D with a multiple of d + 2 = {d + 2} rows, got {y.shape}")
    blocks = y.reshape(-1, d + 2)
    return blocks[:, 0], blocks[:, -1], blocks[:, 1:-1]


def _estimates(fa: np.ndarray, fb: np.ndarray, fab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S1, ST) over the last axis of base points; leading axes are bootstrap replicates."""
    v = np.var(np.concatenate([fa, fb], axis=-1), axis=-1)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        s1 = np.mean(fb[..., None] * (fab - fa[..., None]), axis=-2) / v
        st = 0.5 * np.mean((fa[..., None] - fab) ** 2, axis=-2) / v
    return s1, st


def sobol_indices(
    y: np.ndarray, d: int, *, n_boot: int = 200, level: float = 0.95, seed: int = 0
) -> dict[str, Any]:
    """First-order and total Sobol' indices from a Saltelli design's outputs, with intervals.

    The outputs are centred first (as SALib does: the first-order estimator is not invariant
    to a shift, and centring lowers its variance).

    Args:
      y: (N (d + 2),) outputs of the rows in the design's order (blocks A, AB_1..AB_d, B).
      d: number of factors.
      n_boot: bootstrap replicates (resampling the N base points).
      level: interval level.
      seed: bootstrap seed.

    Returns:
      ``S1``, ``ST`` (d,), their percentile-bootstrap intervals ``S1_lo`` ... ``ST_hi``,
      SALib-style half-widths ``S1_conf``, ``ST_conf`` (z times the bootstrap standard
      deviation), ``N`` and ``variance`` (of f over A and B; 0 means a constant output, whose
      indices are NaN).
    """
    y = np.asarray(y, float)
    fa, fb, fab = _saltelli(y - y.mean() if len(y) else y, d)  # centred, as SALib does
    s1, st = _estimates(fa, fb, fab)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(fa), size=(n_boot, len(fa)))
    parts = [_estimates(fa[i], fb[i], fab[i]) for i in np.array_split(idx, -(-n_boot // 25))]
    b1, bt = (np.concatenate([q[k] for q in parts]) for k in (0, 1))
    a = (1 - level) / 2
    z = z_score(level)
    out: dict[str, Any] = {"N": len(fa), "variance": float(np.var(np.r_[fa, fb]))}
    for name, est, boot in (("S1", s1, b1), ("ST", st, bt)):
        out[name] = est
        if not np.isfinite(est).all():  # a constant output: nothing to apportion
            out[f"{name}_lo"] = out[f"{name}_hi"] = out[f"{name}_conf"] = np.full(d, np.nan)
            continue
        boot = np.where(np.isfinite(boot), boot, np.nan)  # a replicate with no variance
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN factor column
            out[f"{name}_lo"], out[f"{name}_hi"] = np.nanquantile(boot, [a, 1 - a], axis=0)
            out[f"{name}_conf"] = z * np.nanstd(boot, axis=0, ddof=1)
    return out


def first_order_given_data(
    x: np.ndarray,
    y: np.ndarray,
    *,
    bins: int = 20,
    n_boot: int = 200,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """First-order Sobol' index of one factor from any sample: a binned correlation ratio.

    S1 = Var(E[y | x]) / Var(y), with E[y | x] the mean over equal-count bins of x and the
    between-bins sum of squares corrected for its bias under no effect ((bins - 1) times the
    within-bins mean square); percentile-bootstrap interval.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = len(y)
    rank = np.argsort(np.argsort(x, kind="stable"), kind="stable")
    code = (rank * bins) // max(n, 1)

    def est(c: np.ndarray, v: np.ndarray) -> float:
        tot = np.sum((v - v.mean()) ** 2)
        if tot <= 0:
            return float("nan")
        cnt = np.bincount(c, minlength=bins)
        s = np.bincount(c, weights=v, minlength=bins)
        used = cnt > 0
        between = np.sum(s[used] ** 2 / cnt[used]) - v.sum() ** 2 / len(v)
        within = (tot - between) / max(len(v) - used.sum(), 1)
        return float((between - (used.sum() - 1) * within) / tot)

    point = est(code, y)
    rng = np.random.default_rng(seed)
    boot = np.empty(n_boot)
    for r in range(n_boot):  # one replicate at a time: O(n) memory
        i = rng.integers(0, n, size=n)
        boot[r] = est(code[i], y[i])
    a = (1 - level) / 2
    finite = boot[np.isfinite(boot)]
    lo, hi = np.quantile(finite, [a, 1 - a]) if len(finite) else (point, point)
    return {"S1": point, "S1_lo": float(lo), "S1_hi": float(hi)}


def sobol_table(
    table: Any,
    factors: Sequence[str],
    success: Mapping[str, float],
    design: str,
    controllers: Sequence[str] | None = None,
    *,
    n_boot: int = 200,
    level: float = 0.95,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per controller and output (`sensitivity_outputs`): each factor's Sobol' indices.

    With ``design = "saltelli"`` (rows in design order, `factors` the design's names in
    order): first-order and total indices with bootstrap intervals (`sobol_indices`); with any
    other design: first-order indices from the given data (`first_order_given_data`).
    Each output's ``_variance``; a constant output's indices are NaN, with a ``_note``.
    """
    t = as_columns(table)
    controllers = controllers_of(t) if controllers is None else controllers
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for c in controllers:
        rows = np.flatnonzero(t["controller"] == c)
        rows = rows[np.argsort(t["index"][rows], kind="stable")]
        ys = sensitivity_outputs(t, success, rows)
        out[c] = {}
        for name, y in ys.items():
            res: dict[str, Any] = {}
            if design == "saltelli":
                s = sobol_indices(y, len(factors), n_boot=n_boot, level=level)
                for k, f in enumerate(factors):
                    res[f] = {key: float(s[key][k]) for key in s if key not in ("N", "variance")}
                res["_variance"] = s["variance"]
            else:
                for f in factors:
                    x = t[f][rows]
                    if x.dtype.kind in "US":
                        x = np.unique(x, return_inverse=True)[1]
                    res[f] = first_order_given_data(x, y, n_boot=min(n_boot, 100), level=level)
                res["_variance"] = float(np.var(y))
            if not res["_variance"] > 0:
                res["_note"] = "constant output (zero variance): its Sobol' indices are undefined"
            out[c][name] = res
    return out

