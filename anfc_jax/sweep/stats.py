"""Statistics of a sweep's results: intervals, Sobol' indices, DGSM, importance sampling.

Every function takes plain arrays or the results table (a dict of numpy columns or a pandas
DataFrame, as `anfc_jax.sweep.run_sweep` returns it), so notebooks can call them directly;
`anfc_jax.sweep.report` assembles them into the report (`analyse` computes all of it). The
derivative-based measures are the one part that needs the simulator: `metric_gradients`
re-runs rows of a sweep through `jax.vjp`, `dgsm` summarises the gradients.

- Rates (success, divergence, each ``[success]`` spec's violation) with a 95% interval:
  Wilson's score interval (shown in the report) and Clopper-Pearson's exact one (in stats.json),
  and the total number of runs that would halve the interval's width at the same rate.
- Quantiles with distribution-free (order-statistic) intervals: the ranks l < u with
  P(X_(l) <= q-quantile <= X_(u)) >= level for any continuous distribution (binomial ranks).
- Sobol' indices from the Saltelli design (`anfc_jax.sweep.design`): first order by Saltelli et
  al. (2010), S_i = mean(f(B) (f(AB_i) - f(A))) / V, total by Jansen (1999),
  ST_i = mean((f(A) - f(AB_i))^2) / (2 V), V the variance of f over A and B -- the estimators
  of SALib's ``sobol.analyze`` -- with percentile-bootstrap intervals over the base points.
  For any other design, first-order indices from the given data (binned correlation ratio,
  bias-corrected).
- Derivative-based global sensitivity measures (DGSM): the mean squared gradient of log10 of
  each RMS error with respect to each continuous factor, normalised by the factor's range and
  the output's variance (an upper bound on the total Sobol' index).
- Importance sampling: weights 1 / q(u) of an ``importance`` design, the weighted failure
  estimate with its standard error, and its variance against plain Monte Carlo at the same
  number of runs; `fit_proposal` fits the proposal from a first pass.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.experiment import set_fields
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.sim import Checkpoint, LoopSpec, rollout
from anfc_jax.sweep.space import ParameterSpace

__all__ = [
    "INTERVAL_METHODS",
    "LOG_CAPS",
    "QUANTILES",
    "SMOOTH",
    "SWITCHING",
    "analyse",
    "as_columns",
    "clopper_pearson_interval",
    "dgsm",
    "failure_score",
    "first_order_given_data",
    "fit_proposal",
    "gradient_factors",
    "importance_estimate",
    "importance_weights",
    "metric_gradients",
    "quantile_interval",
    "rate_interval",
    "rate_table",
    "runs_to_halve",
    "sensitivity_outputs",
    "sobol_indices",
    "sobol_table",
    "space_of",
    "wilson_interval",
]

INTERVAL_METHODS = ("wilson", "clopper-pearson")
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)  # the report's error quantiles
# Caps of the log-error outputs of the Sobol' analysis: a diverged row (+inf) counts as the cap.
LOG_CAPS = {
    "rms_position_error": 1.0,  # m
    "max_position_error": 1.0,  # m
    "rms_force_error": 100.0,  # N
    "max_force_error": 100.0,  # N
    "peak_torque": 1e4,  # N m
}


def as_columns(table: Any) -> dict[str, np.ndarray]:
    """A results table (dict of arrays or pandas DataFrame) as a dict of numpy columns."""
    if hasattr(table, "to_dict") and hasattr(table, "columns"):
        return {str(c): table[c].to_numpy() for c in table.columns}
    return {k: np.asarray(v) for k, v in table.items()}


def _z(level: float) -> float:
    from scipy.stats import norm

    if not 0 < level < 1:
        raise ValueError(f"level = {level!r} is out of range: allowed (0, 1)")
    return float(norm.ppf(0.5 + level / 2))


# ---------------------------------------------------------------------------- rates


def wilson_interval(k: float, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval of a binomial rate with k successes in n trials."""
    if n <= 0:
        return (float("nan"), float("nan"))
    z = _z(level)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(max(p * (1 - p) / n + z * z / (4 * n * n), 0.0)) / den
    lo = 0.0 if k <= 0 else max(0.0, mid - half)  # exact ends: no rounding residue at 0 / n
    hi = 1.0 if k >= n else min(1.0, mid + half)
    return (lo, hi)


def clopper_pearson_interval(k: float, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson's exact (conservative) interval of a binomial rate, k of n."""
    from scipy.stats import beta

    if n <= 0:
        return (float("nan"), float("nan"))
    a = (1 - level) / 2
    lo = 0.0 if k <= 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k >= n else float(beta.ppf(1 - a, k + 1, n - k))
    return (lo, hi)


def _interval(k: float, n: int, level: float, method: str) -> tuple[float, float]:
    if method == "wilson":
        return wilson_interval(k, n, level)
    if method == "clopper-pearson":
        return clopper_pearson_interval(k, n, level)
    raise ValueError(f"method = {method!r} is unknown: allowed {', '.join(INTERVAL_METHODS)}")


def runs_to_halve(k: int, n: int, level: float = 0.95, method: str = "wilson") -> int:
    """Total runs whose interval is half as wide as that of k in n, at the same rate k / n.

    About 4n for a rate well inside (0, 1); about 2n for a rate of 0 or 1, whose interval
    shrinks like 1 / n.
    """
    if n <= 0:
        return 0
    lo, hi = _interval(k, n, level, method)
    target = (hi - lo) / 2
    p = k / n

    def width(m: int) -> float:
        a, b = _interval(p * m, m, level, method)
        return b - a

    m_hi = 2 * n
    while width(m_hi) > target:
        m_hi *= 2
    m_lo = max(n, m_hi // 2)
    while m_hi - m_lo > max(1, m_lo // 1000):
        mid = (m_lo + m_hi) // 2
        m_lo, m_hi = (m_lo, mid) if width(mid) <= target else (mid, m_hi)
    return int(m_hi)


def rate_interval(
    k: int, n: int, level: float = 0.95, method: str = "wilson"
) -> dict[str, float | int | str]:
    """A rate k / n with its interval by `method`, the other method's, and runs to halve it."""
    lo, hi = _interval(k, n, level, method)
    cp = clopper_pearson_interval(k, n, level)
    w = wilson_interval(k, n, level)
    return {
        "k": int(k),
        "n": int(n),
        "rate": k / n if n else float("nan"),
        "lo": lo,
        "hi": hi,
        "method": method,
        "level": level,
        "wilson": list(w),
        "clopper_pearson": list(cp),
        "runs_to_halve": runs_to_halve(int(k), int(n), level, method),
    }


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
    controllers = list(dict.fromkeys(ctrl)) if controllers is None else list(controllers)
    out: dict[str, dict[str, Any]] = {}
    for c in controllers:
        rows = ctrl == c
        n = int(rows.sum())
        div = t["diverged"][rows].astype(bool)
        ok = ~div
        viol = {}
        for m, bound in success.items():
            bad = ~(t[m][rows] < bound)
            ok &= ~bad
            viol[m] = rate_interval(int(bad.sum()), n, level, method)
        out[c] = {
            "success": rate_interval(int(ok.sum()), n, level, method),
            "divergence": rate_interval(int(div.sum()), n, level, method),
            "violation": viol,
        }
    return out


# ------------------------------------------------------------------------ quantiles


def quantile_interval(x: np.ndarray, q: float, level: float = 0.95) -> dict[str, float]:
    """The q-quantile of x with a distribution-free (order-statistic) interval.

    The interval [x_(l), x_(u)] (1-based order statistics) takes l and u from the
    Binomial(n, q) quantiles, so that it covers the true quantile with probability at least
    `level` for any continuous distribution; an end beyond the sample is -inf / +inf. +inf
    values (diverged rows) are ordinary large values here. A ``note`` says why, when an entry
    is not finite (null in stats.json).
    """
    from scipy.stats import binom

    v = np.sort(np.asarray(x, float))
    n = len(v)
    if not 0 < q < 1:
        raise ValueError(f"q = {q!r} is out of range: allowed (0, 1)")
    if n == 0:
        return {"q": q, "value": float("nan"), "lo": float("nan"), "hi": float("nan")}
    a = (1 - level) / 2
    lo_rank = int(binom.ppf(a, n, q))  # P(B < l) <= a with B ~ Binomial(n, q)
    hi_rank = int(binom.ppf(1 - a, n, q)) + 1
    point = v[min(n - 1, max(0, math.ceil(q * n) - 1))]  # inverted-CDF quantile
    out = {
        "q": q,
        "value": float(point),
        "lo": float(v[lo_rank - 1]) if lo_rank >= 1 else float("-inf"),
        "hi": float(v[hi_rank - 1]) if hi_rank <= n else float("inf"),
        "level": level,
    }
    note = _quantile_note(out, n, lo_rank < 1, hi_rank > n)
    if note:
        out["note"] = note
    return out


def _quantile_note(r: Mapping[str, float], n: int, open_lo: bool, open_hi: bool) -> str:
    """Why `quantile_interval`'s non-finite entries (null in stats.json) are so; "" if none."""
    parts = [
        f"{end}: {inf}, the interval is open ({n} runs are too few to bound the {r['q']:g} "
        f"quantile {side} at level {r['level']:g})"
        for end, inf, side, o in (
            ("lo", "-inf", "below", open_lo),
            ("hi", "+inf", "above", open_hi),
        )
        if o
    ]
    shown = [k for k, o in (("value", False), ("lo", open_lo), ("hi", open_hi)) if not o]
    if any(math.isinf(r[k]) for k in shown):
        parts.append("+inf values are diverged runs")
    return "; ".join(parts)


# -------------------------------------------------------------------- Sobol' indices


def sensitivity_outputs(
    table: Any, success: Mapping[str, float], rows: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The outputs whose Sobol' indices the report computes, per row (float64).

    ``failure`` (1 - success), ``diverged`` (0/1), ``log10 <error>`` of each error metric and
    the peak torque, capped at `LOG_CAPS` (a diverged row's +inf counts as the cap), and the
    contact-loss fraction as it is.
    """
    t = as_columns(table)
    sel = slice(None) if rows is None else rows
    div = t["diverged"][sel].astype(bool)
    ok = ~div
    for m, bound in success.items():
        ok &= t[m][sel] < bound
    out = {"failure": (~ok).astype(float), "diverged": div.astype(float)}
    for m in METRIC_NAMES:
        if m in LOG_CAPS:
            v = np.nan_to_num(t[m][sel].astype(float), nan=np.inf)
            out[f"log10 {m}"] = np.log10(np.clip(v, 1e-12, LOG_CAPS[m]))
        elif m == "contact_loss_fraction":
            out[m] = t[m][sel].astype(float)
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
    z = _z(level)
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
    controllers = list(dict.fromkeys(t["controller"])) if controllers is None else controllers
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


# --------------------------------------------------------------- importance sampling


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
    z = _z(level)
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

    A row fails exactly when its score is >= 1 (or it diverged); the importance-sampling fit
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


# ------------------------------------------------- derivative-based measures (DGSM)

# The smooth twin of each RMS metric that the rollout's loss terms carry (its square's mean).
SMOOTH = {
    "rms_position_error": "mean_square_position_error",  # m^2
    "rms_force_error": "mean_square_force_error",  # N^2
}
_CONTINUOUS = ("uniform", "loguniform", "normal")
# Switching times: a discrete-time rollout's metrics are piecewise constant in them (the change
# lands on a step), so their gradient is 0 almost everywhere and a DGSM would be blind to them.
SWITCHING = ("change_time",)


def gradient_factors(space: Any) -> tuple[str, ...]:
    """The names a gradient is taken with respect to: varied, continuous, not switching times."""
    return tuple(
        n
        for n in space.random_names
        if n in space.varied and space.dists[n].kind in _CONTINUOUS and n not in SWITCHING
    )


def _with_factors(sc: Any, names: Sequence[str], x: Any) -> Any:
    """The stacked Scenario with each name set to its column of x (B, d); traceable."""
    return set_fields(sc, {n: x[:, k] for k, n in enumerate(names)})


_PROGRAMS: dict[Any, Any] = {}


def _program(kind: str, n_steps: int, integrator: str, noisy: bool, names: tuple, smooth: tuple):
    """jit of x -> (log10 RMS metrics (B, M), their gradients (B, M, d), metrics)."""
    key = (kind, n_steps, integrator, noisy, names, smooth)
    if key in _PROGRAMS:
        return _PROGRAMS[key]

    def run(x, sc, gains, keys, dt, transient):
        def obj(x):
            checkpoint = Checkpoint(remat="segment", segment_steps=100)
            loop_spec = LoopSpec(kind, n_steps, integrator=integrator, noisy=noisy,
                                 loss_terms=True, checkpoint=checkpoint)  # fmt: skip
            m, _ = rollout(_with_factors(sc, names, x), gains, keys, dt, transient, loop_spec)
            # log10 of the RMS error: 0.5 log10 of its mean square (finite before divergence)
            y = jnp.stack([0.5 * jnp.log10(m[s]) for s in smooth], axis=-1)
            return y, m

        y, pullback, m = jax.vjp(obj, x, has_aux=True)
        eye = jnp.eye(len(smooth), dtype=y.dtype)
        grads = [pullback(jnp.broadcast_to(eye[j], y.shape))[0] for j in range(len(smooth))]
        return y, jnp.stack(grads, axis=1), m

    _PROGRAMS[key] = jax.jit(run)
    return _PROGRAMS[key]


def metric_gradients(
    cfg: Any,
    indices: np.ndarray,
    label: str | None = None,
    metrics: Sequence[str] = tuple(SMOOTH),
    x: np.ndarray | None = None,
) -> dict[str, Any]:
    """Gradients of log10 RMS error metrics w.r.t. the factors, rows of a sweep, via jax.vjp.

    Re-runs scenarios `indices` of the sweep `cfg` (a `anfc_jax.sweep.config.SweepConfig`) with
    controller `label` (default: the first) through `anfc_jax.sim.rollout` with its smooth loss
    terms, batched, in one compiled program (cached per layout); log10 RMS = 0.5 log10 of the
    mean square, whose gradient is exact (the RMS's sqrt is not differentiable at 0).

    Args:
      x: (B, d) factor values to use instead of the sampled ones (finite differences).

    Returns:
      ``names`` (the d factors, `gradient_factors`), ``x`` (B, d), ``metrics`` (M names),
      ``y`` (B, M) log10 RMS errors (log10 m, log10 N), ``grad`` (B, M, d) their gradients
      (per unit of each factor), ``diverged`` (B,).
    """
    spec = cfg.controllers[0] if label is None else {s.label: s for s in cfg.controllers}[label]
    for m in metrics:
        if m not in SMOOTH:
            raise ValueError(f"metrics: {m!r} has no smooth twin: allowed {', '.join(SMOOTH)}")
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    names = gradient_factors(cfg.space)
    sc, values, keys = cfg.space.sample_with_keys(cfg.seed, np.asarray(indices, np.int64))
    if x is None:
        x = np.stack([np.asarray(values[n], float) for n in names], axis=-1)
    gains = spec.gains_in(dtype)
    fn = _program(
        spec.kind, cfg.n_steps, cfg.integrator, cfg.space.may_be_noisy, names,
        tuple(SMOOTH[m] for m in metrics),
    )  # fmt: skip
    y, g, out = fn(
        jnp.asarray(x, dtype), cast_floats(sc, dtype), cast_floats(gains, dtype),
        jnp.asarray(keys), jnp.asarray(cfg.dt, dtype), jnp.asarray(cfg.transient, dtype),
    )  # fmt: skip
    jax.block_until_ready(g)
    return {
        "names": names,
        "x": np.asarray(x, float),
        "metrics": tuple(metrics),
        "y": np.asarray(y, float),
        "grad": np.asarray(g, float),
        "diverged": np.asarray(out["diverged"], bool),
    }


def dgsm(
    grads: Mapping[str, Any], space: Any, rows: np.ndarray | None = None, level: float = 0.95
) -> dict[str, dict[str, Any]]:
    """Derivative-based global sensitivity measures from `metric_gradients`' output.

    Per metric and factor: nu = mean of the squared gradient over the rows kept, and the
    normalised measure nu C / V, with V the variance of the output over those rows and
    C = (b - a)^2 / pi^2 for a uniform factor on [a, b] (then nu C / V bounds the total Sobol'
    index of the output restricted to those rows from above, Sobol' & Kucherenko 2009), else
    the factor's sample variance.

    Args:
      grads: `metric_gradients`' output.
      space: the sweep's `anfc_jax.sweep.space.ParameterSpace`.
      rows: (B,) bool, the rows to keep (the report keeps the rows that met the specs: near
        the stability boundary the gradient of a 10 s closed loop explodes, by orders of
        magnitude, and would swamp the mean); rows that diverged or have a non-finite
        gradient are always left out. ``_max_left_out`` is the largest |gradient| x range of
        the rows left out, per factor.
      level: level of the percentile-bootstrap intervals ``nu_lo``, ``nu_hi`` (over rows) and
        ``normalised_lo``, ``normalised_hi``.
    """
    ok = ~np.asarray(grads["diverged"], bool)
    ok &= np.isfinite(grads["grad"]).all(axis=(1, 2)) & np.isfinite(grads["y"]).all(axis=1)
    if rows is not None:
        ok &= np.asarray(rows, bool)
    span = np.array([np.ptp(space.dists[n].support) for n in grads["names"]], float)
    out: dict[str, dict[str, Any]] = {}
    for j, m in enumerate(grads["metrics"]):
        g = grads["grad"][ok, j, :]
        y = grads["y"][ok, j]
        v = float(np.var(y)) if ok.sum() > 1 else float("nan")
        left = np.nan_to_num(np.abs(grads["grad"][~ok, j, :]) * span, nan=np.inf)
        res: dict[str, Any] = {
            "_rows": int(ok.sum()),
            "_left_out": int((~ok).sum()),
            "_variance": v,
            "_max_left_out": dict(
                zip(grads["names"], left.max(axis=0, initial=0.0).tolist(), strict=True)
            ),
        }
        if not v > 0:
            res["_note"] = (
                f"{int(ok.sum())} rows kept, output variance {v:g}: the normalised measures "
                "are undefined" + ("" if len(g) else ", and so is nu")
            )
        if np.isinf(left).any():
            res["_note_left_out"] = "_max_left_out +inf: a left-out row has a non-finite gradient"
        boot = _boot_mean_square(g, level).T  # (d, 2)
        for k, n in enumerate(grads["names"]):
            d = space.dists[n]
            if d.kind == "uniform":
                c = (d.params["high"] - d.params["low"]) ** 2 / math.pi**2
            else:
                c = float(np.var(grads["x"][ok, k]))
            nu = float(np.mean(g[:, k] ** 2)) if len(g) else float("nan")
            lo, hi = boot[k]
            scale = c / v if v > 0 else float("nan")
            res[n] = {
                "nu": nu,
                "nu_lo": float(lo),
                "nu_hi": float(hi),
                "rms_effect": math.sqrt(nu) * span[k],
                "normalised": nu * scale,
                "normalised_lo": float(lo) * scale,
                "normalised_hi": float(hi) * scale,
            }
        out[f"log10 {m}"] = res
    return out


def _boot_mean_square(g: np.ndarray, level: float, n_boot: int = 500) -> np.ndarray:
    """(2, d) percentile-bootstrap interval of the mean of g**2 over the rows of g (N, d)."""
    if not len(g):
        return np.full((2, g.shape[1]), np.nan)
    rng = np.random.default_rng(0)
    reps = np.stack(
        [np.mean(g[rng.integers(0, len(g), len(g))] ** 2, axis=0) for _ in range(n_boot)]
    )
    a = (1 - level) / 2
    return np.quantile(reps, [a, 1 - a], axis=0)


# ------------------------------------------------------------------- all of it at once


def space_of(config: Mapping[str, Any]) -> Any:
    """The `ParameterSpace` of a canonical config (a manifest's ``config``)."""
    return ParameterSpace.from_dict(config["space"], n=config["n"])


def analyse(
    table: Any,
    config: Mapping[str, Any],
    *,
    dgsm_result: Mapping[str, Any] | None = None,
    level: float = 0.95,
    n_boot: int = 200,
) -> dict[str, Any]:
    """Every statistic of the report's sections, for a results table and its canonical config.

    Returns a dict with ``rates`` (`rate_table`), ``quantiles`` (per controller and RMS error
    metric: `quantile_interval` at 5 ... 99%), ``design``, ``sobol`` (`sobol_table`), ``dgsm``
    (as given), ``ranking`` (per controller and output: the factors by total (or first-order)
    Sobol' index and by normalised DGSM, and Spearman's rank correlation) and, for an
    ``importance`` design, ``importance`` (`importance_estimate` of failure and divergence).
    """
    t = as_columns(table)
    success = dict(config["success"])
    space = space_of(config)
    controllers = list(dict.fromkeys(t["controller"]))
    design = space.design.kind
    out: dict[str, Any] = {"level": level, "interval_method": "wilson", "design": design}
    weighted = design == "importance"
    if not weighted:
        out["rates"] = rate_table(t, success, controllers, level)
    out["quantiles"] = {
        c: {
            m: [quantile_interval(t[m][t["controller"] == c], q, level) for q in QUANTILES]
            for m in ("rms_position_error", "rms_force_error")
        }
        for c in controllers
    }
    if weighted:
        out["importance"] = _importance(t, success, space, config["seed"], controllers, level)
    else:
        factors = space.random_names if design == "saltelli" else tuple(space.varied)
        factors = tuple(f for f in factors if f in t)
        out["sobol"] = sobol_table(t, factors, success, design, controllers, n_boot=n_boot)
        out["sobol_factors"] = [f for f in factors if f in space.varied]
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
