"""Every statistic of a sweep's results, computed (rendered by `anfc_jax.sweep.report`).

`analyse(table, config)` computes what a report shows and its ``stats.json`` holds, from a
results table and its canonical config (a manifest's ``config``):

- per controller (`controller_stats`): rows, success and divergence rates, RMS-error
  quantiles; a row *succeeds* when it meets the config's ``[success]`` spec
  (`anfc_jax.metrics.meets_spec`: not diverged and each metric below its bound, by default
  RMS force error < 1 N and RMS position error < 1 cm);
- every rate with a 95% interval (`rate_table`: Wilson's, Clopper-Pearson's beside it, and the
  runs that would halve it; `anfc_jax.sweep.intervals`) and error quantiles with
  distribution-free intervals;
- the influence of each varied factor on failure (`influence`: the spread of binned failure
  rates, bins from `factor_bins`);
- Sobol' indices (`anfc_jax.sweep.sobol`), or for an ``importance`` design the weighted
  failure estimate (`anfc_jax.sweep.importance`);
- derivative-based measures when given (`anfc_jax.sweep.dgsm.read_dgsm`), ranked against the
  Sobol' indices (Spearman's rho).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from anfc_jax.metrics import meets_spec
from anfc_jax.sweep.importance import importance_estimate, importance_weights
from anfc_jax.sweep.intervals import quantile_interval, rate_interval
from anfc_jax.sweep.sobol import sensitivity_outputs, sobol_table
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.sweep.table import as_columns, controllers_of

__all__ = [
    "ERROR_METRICS",
    "N_BINS",
    "QUANTILES",
    "analyse",
    "controller_stats",
    "factor_bins",
    "influence",
    "rate_table",
    "sample_quantile",
    "space_of",
]

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)  # the report's error quantiles
ERROR_METRICS = ("rms_position_error", "rms_force_error")  # the errors it summarises
N_BINS = 10  # bins of a numeric factor (equal counts)


def space_of(config: Mapping[str, Any]) -> ParameterSpace:
    """The `ParameterSpace` of a canonical config (a manifest's ``config``)."""
    return ParameterSpace.from_dict(config["space"], n=config["n"])


# ------------------------------------------------------------------------------ rates


def rate_table(
    table: Any,
    success: Mapping[str, float],
    controllers: Sequence[str] | None = None,
    level: float = 0.95,
    method: str = "wilson",
) -> dict[str, dict[str, Any]]:
    """Per controller: success, divergence and each spec's violation rate, with intervals.

    A spec ``metric < bound`` is violated when the metric is not below the bound (a diverged
    row's error is +inf, so it violates every error spec).
    """
    t = as_columns(table)
    ctrl = t["controller"]
    controllers = controllers_of(t) if controllers is None else list(controllers)
    met = meets_spec(t, success)
    out: dict[str, dict[str, Any]] = {}
    for c in controllers:
        rows = ctrl == c
        n = int(rows.sum())
        div = t["diverged"][rows].astype(bool)
        viol = {
            m: rate_interval(int((~(t[m][rows] < bound)).sum()), n, level, method)
            for m, bound in success.items()
        }
        out[c] = {
            "success": rate_interval(int(met[rows].sum()), n, level, method),
            "divergence": rate_interval(int(div.sum()), n, level, method),
            "violation": viol,
        }
    return out


# ----------------------------------------------------------------- per controller


def sample_quantile(v: np.ndarray, q: Any) -> Any:
    """Sample quantiles without interpolation, so +inf (diverged) rows give inf, not NaN."""
    return np.quantile(v, q, method="inverted_cdf")


def controller_stats(
    table: Any, controllers: Sequence[str], success: Mapping[str, float]
) -> dict[str, dict[str, Any]]:
    """Per controller: rows, success and divergence rate, error quantiles (m, N)."""
    table = as_columns(table)
    ok = meets_spec(table, success)
    out = {}
    for c in controllers:
        rows = table["controller"] == c
        n = int(rows.sum())
        st: dict[str, Any] = {
            "n": n,
            "success_rate": float(ok[rows].mean()) if n else float("nan"),
            "divergence_rate": float(table["diverged"][rows].mean()) if n else float("nan"),
        }
        for m in ERROR_METRICS:
            v = table[m][rows]
            st[m] = {
                f"q{round(q * 100):02d}": float(sample_quantile(v, q)) if n else float("nan")
                for q in QUANTILES
            }
            if n and np.isinf(list(st[m].values())).any():
                st[m]["note"] = "+inf quantiles (null in JSON): diverged runs count as +inf"
        out[c] = st
    return out


# ------------------------------------------------------------------- factor influence


def factor_bins(v: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray | None]:
    """A factor's bin per row, the bins' labels, and their numeric centres (None for a
    categorical factor): each value its own bin up to `N_BINS` values, else `N_BINS`
    equal-count bins."""
    if v.dtype.kind in "US" or len(np.unique(v)) <= N_BINS:
        cats = np.unique(v)
        codes = np.searchsorted(cats, v)
        centres = None if v.dtype.kind in "US" else cats.astype(float)
        return codes, [f"{c:.3g}" if centres is not None else str(c) for c in cats], centres
    edges = np.quantile(v, np.linspace(0, 1, N_BINS + 1))
    edges = np.unique(edges)
    codes = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2)
    centres = 0.5 * (edges[:-1] + edges[1:])
    return codes, [f"{c:.3g}" for c in centres], centres


def influence(
    table: Any, factors: Sequence[str], controllers: Sequence[str], ok: np.ndarray
) -> dict[str, float]:
    """Per factor: the spread (max - min) of binned failure rates, averaged over controllers.

    `ok` is each row's success (`anfc_jax.metrics.meets_spec`).
    """
    table = as_columns(table)
    out = {}
    for f in factors:
        codes, _, _ = factor_bins(table[f])
        spreads = []
        for c in controllers:
            rows = table["controller"] == c
            rates = [1 - ok[rows & (codes == b)].mean() for b in np.unique(codes[rows])]
            spreads.append(max(rates) - min(rates) if rates else 0.0)
        out[f] = float(np.mean(spreads))
    return out


# ------------------------------------------------------------------- all of it at once


def analyse(
    table: Any,
    config: Mapping[str, Any],
    *,
    controllers: Sequence[str] | None = None,
    factors: Sequence[str] | None = None,
    dgsm_result: Mapping[str, Any] | None = None,
    level: float = 0.95,
    n_boot: int = 200,
) -> dict[str, Any]:
    """Every statistic of a sweep's report, for a results table and its canonical config.

    Args:
      table: the results table (`anfc_jax.sweep.table.as_columns` reads it).
      config: the canonical config (a manifest's ``config``).
      controllers: the labels, in the report's order (default: the table's); one without
        rows in the table has only its ``controllers`` entry (n = 0, rates NaN).
      factors: the varied factors, in the report's order (default: the space's; a manifest's
        ``varied`` keeps the order of the config as written).
      dgsm_result: the DGSM per controller (`anfc_jax.sweep.dgsm.read_dgsm`), if any.
      level: the level of every interval.
      n_boot: bootstrap replicates of the Sobol' intervals.

    Returns:
      A dict (what ``stats.json`` holds) with ``controllers`` (`controller_stats`),
      ``influence`` (`influence` of each varied factor), ``success`` (the spec), ``level``,
      ``interval_method``, ``design``, ``rates`` (`rate_table`; not for an ``importance``
      design, whose rows are the proposal's), ``quantiles`` (per controller and RMS error
      metric: `quantile_interval` at `QUANTILES`), ``sobol`` (`sobol_table`) and
      ``sobol_factors``, or for an ``importance`` design ``importance``
      (`anfc_jax.sweep.importance.importance_estimate` of failure and divergence), ``dgsm``
      (as given) and ``ranking`` (per controller and output: the factors by total (or
      first-order) Sobol' index and by normalised DGSM, and Spearman's rank correlation).
    """
    t = as_columns(table)
    success = dict(config["success"])
    space = space_of(config)
    listed = controllers_of(t) if controllers is None else list(controllers)
    seen = set(controllers_of(t))
    controllers = [c for c in listed if c in seen]  # those with rows
    factors = [f for f in (space.varied if factors is None else factors) if f in t]
    ok = meets_spec(t, success)
    design = space.design.kind
    out: dict[str, Any] = {
        "controllers": controller_stats(t, listed, success),
        "influence": influence(t, factors, controllers, ok) if factors else {},
        "success": success,
        "level": level,
        "interval_method": "wilson",
        "design": design,
    }
    weighted = design == "importance"
    if not weighted:
        out["rates"] = rate_table(t, success, controllers, level)
    out["quantiles"] = {
        c: {
            m: [quantile_interval(t[m][t["controller"] == c], q, level) for q in QUANTILES]
            for m in ERROR_METRICS
        }
        for c in controllers
    }
    if weighted:
        out["importance"] = _importance(t, success, space, config["seed"], controllers, level)
    else:
        names = space.random_names if design == "saltelli" else tuple(space.varied)
        names = tuple(f for f in names if f in t)
        out["sobol"] = sobol_table(t, names, success, design, controllers, n_boot=n_boot)
        out["sobol_factors"] = [f for f in names if f in space.varied]
    out["dgsm"] = dict(dgsm_result or {})
    out["ranking"] = _rankings(out)
    return out


def _importance(t, success, space, seed, controllers, level) -> dict[str, Any]:
    res = {}
    for c in controllers:
        rows = t["controller"] == c
        w = importance_weights(space, int(seed), t["index"][rows])
        fail = sensitivity_outputs(t, success, np.flatnonzero(rows))
        res[c] = {
            "failure": importance_estimate(fail["failure"], w, level),
            "divergence": importance_estimate(fail["diverged"], w, level),
        }
    return res


def _rankings(out: Mapping[str, Any]) -> dict[str, Any]:
    """Per controller and output with both: Sobol' and DGSM orders, Spearman's rho."""
    from scipy.stats import spearmanr

    res: dict[str, Any] = {}
    for c, per_out in out.get("dgsm", {}).items():
        sob = out.get("sobol", {}).get(c, {})
        for name, dg in per_out.items():
            if name not in sob:
                continue
            key = "ST" if out["design"] == "saltelli" else "S1"
            fs = [f for f in dg if not f.startswith("_") and f in sob[name]]
            a = np.array([sob[name][f][key] for f in fs])
            b = np.array([dg[f]["normalised"] for f in fs])
            rho = float(spearmanr(a, b).statistic) if len(fs) > 2 else float("nan")
            res.setdefault(c, {})[name] = {
                "index": key,
                "by_sobol": [fs[i] for i in np.argsort(-a)],
                "by_dgsm": [fs[i] for i in np.argsort(-b)],
                "spearman": rho,
            }
            if not math.isfinite(rho):
                res[c][name]["note"] = (
                    "spearman undefined: fewer than 3 factors"
                    if len(fs) <= 2
                    else "spearman undefined: an index is undefined or a ranking has no spread"
                )
    return res
