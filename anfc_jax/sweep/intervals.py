"""Intervals of a rate and of a quantile, from plain counts and samples.

- A binomial rate k / n with a 95% interval: Wilson's score interval (`wilson_interval`, what
  the reports show) or Clopper-Pearson's exact one (`clopper_pearson_interval`), and the total
  number of runs that would halve the interval's width at the same rate (`runs_to_halve`);
  `rate_interval` gives all of it in one dict.
- A quantile with a distribution-free (order-statistic) interval (`quantile_interval`): the
  ranks l < u with P(X_(l) <= q-quantile <= X_(u)) >= level for any continuous distribution
  (binomial ranks).

`anfc_jax.sweep.summary` applies them to a sweep's results table, per controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from anfc_jax.validate import check_float

__all__ = [
    "INTERVAL_METHODS",
    "clopper_pearson_interval",
    "quantile_interval",
    "rate_interval",
    "runs_to_halve",
    "wilson_interval",
    "z_score",
]

INTERVAL_METHODS = ("wilson", "clopper-pearson")


def z_score(level: float) -> float:
    """The standard normal quantile z with P(|Z| <= z) = level (1.96 at 0.95)."""
    from scipy.stats import norm

    check_float("level", level, 0, 1, lo_open=True, hi_open=True)
    return float(norm.ppf(0.5 + level / 2))

def wilson_interval(k: float, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval of a binomial rate with k successes in n trials."""
    if n <= 0:
        return (float("nan"), float("nan"))
    z = z_score(level)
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
    check_float("q", q, 0, 1, lo_open=True, hi_open=True)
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

