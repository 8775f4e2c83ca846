"""Distribution specs of a parameter space: parsing with errors naming the key, and the
elementwise float64 transforms from uniform bits (see `anfc_jax.sweep.space`)."""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Mapping
from typing import Any

import numpy as np

from anfc_jax.scenario import PAPER_CASES

DISTRIBUTIONS = ("fixed", "uniform", "loguniform", "normal", "choice", "grid")
_SPEC_KEYS = {
    "fixed": ({"value"}, set()),
    "uniform": ({"low", "high"}, set()),
    "loguniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std", "low", "high"}, set()),
    "choice": ({"values"}, {"weights"}),
    "grid": (set(), {"values", "low", "high", "num", "scale"}),
}


@dataclasses.dataclass(frozen=True)
class Dist:
    """One parsed spec. `kind` is one of DISTRIBUTIONS; `params` its normalised parameters."""

    name: str
    kind: str
    params: dict[str, Any]

    @property
    def support(self) -> list[Any]:
        """The values that bound what this spec can produce (endpoints, or every value)."""
        p = self.params
        if self.kind == "fixed":
            return [p["value"]]
        if self.kind in ("choice", "grid"):
            return list(p["values"])
        return [p["low"], p["high"]]

    def to_dict(self) -> dict[str, Any]:
        """The canonical spec (what the manifest records)."""
        return {"dist": self.kind, **self.params}


def _num(name: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"space[{name!r}].{key} = {v!r} must be a finite number")
    return float(v)


def parse_spec(name: str, spec: Any) -> Dist:
    """Parse one spec of `name` (see `anfc_jax.sweep.space`); ValueError names the key."""
    is_case = name == "case"
    if not isinstance(spec, Mapping):
        if is_case and isinstance(spec, str):
            return Dist(name, "fixed", {"value": spec})
        return Dist(name, "fixed", {"value": _num(name, "value", spec)})
    spec = dict(spec)
    if "grid" in spec and "dist" not in spec:
        spec = {"dist": "grid", "values": spec.pop("grid"), **spec}
    kind = spec.pop("dist", None)
    if kind not in DISTRIBUTIONS:
        raise ValueError(
            f"space[{name!r}].dist = {kind!r} is unknown: allowed {', '.join(DISTRIBUTIONS)} "
            "(or a bare number for a fixed value, or {grid = [...]})"
        )
    required, optional = _SPEC_KEYS[kind]
    for k in spec:
        if k not in required | optional:
            raise ValueError(
                f"space[{name!r}]: key {k!r} is unknown for dist {kind!r}: allowed "
                f"{', '.join(sorted(required | optional))}"
            )
    for k in sorted(required):
        if k not in spec:
            raise ValueError(f"space[{name!r}]: dist {kind!r} needs key {k!r}")
    if is_case and kind not in ("fixed", "choice", "grid"):
        raise ValueError(f"space['case'] must be fixed, a choice or a grid of {PAPER_CASES}")

    if kind == "fixed":
        v = spec["value"]
        return Dist(name, kind, {"value": v if is_case else _num(name, "value", v)})
    if kind in ("uniform", "loguniform", "normal"):
        p = {k: _num(name, k, spec[k]) for k in sorted(required)}
        if not p["low"] < p["high"]:
            raise ValueError(
                f"space[{name!r}]: low = {p['low']:g} must be below high = {p['high']:g}"
            )
        if kind == "loguniform" and p["low"] <= 0:
            raise ValueError(f"space[{name!r}]: loguniform needs low > 0, got {p['low']:g}")
        if kind == "normal" and p["std"] <= 0:
            raise ValueError(f"space[{name!r}]: normal needs std > 0, got {p['std']:g}")
        return Dist(name, kind, p)
    if kind == "grid" and "values" not in spec:
        missing = [k for k in ("low", "high", "num") if k not in spec]
        if missing:
            raise ValueError(
                f"space[{name!r}]: a grid needs values = [...] or low, high, num (missing "
                f"{', '.join(missing)})"
            )
        lo, hi = _num(name, "low", spec["low"]), _num(name, "high", spec["high"])
        num, scale = spec["num"], spec.get("scale", "linear")
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise ValueError(f"space[{name!r}].num = {num!r} must be an integer >= 1")
        if scale not in ("linear", "log"):
            raise ValueError(f"space[{name!r}].scale = {scale!r} is unknown: allowed linear, log")
        if scale == "log" and lo <= 0:
            raise ValueError(f"space[{name!r}]: a log grid needs low > 0, got {lo:g}")
        vals = np.geomspace(lo, hi, num) if scale == "log" else np.linspace(lo, hi, num)
        spec = {"values": [float(v) for v in vals]}
    values = spec["values"]
    if not isinstance(values, list | tuple) or not values:
        raise ValueError(f"space[{name!r}].values must be a non-empty list")
    if is_case:
        for v in values:
            if v not in PAPER_CASES:
                raise ValueError(
                    f"space['case'] value {v!r} is unknown: allowed {', '.join(PAPER_CASES)}"
                )
        values = list(values)
    else:
        values = [_num(name, "values", v) for v in values]
    p: dict[str, Any] = {"values": values}
    if kind == "choice" and "weights" in spec:
        w = spec["weights"]
        if not isinstance(w, list | tuple) or len(w) != len(values):
            raise ValueError(
                f"space[{name!r}].weights must be a list of {len(values)} numbers (one per value)"
            )
        w = [_num(name, "weights", x) for x in w]
        if min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"space[{name!r}].weights must be >= 0 with a positive sum")
        p["weights"] = w
    return Dist(name, kind, p)


def unit_uniforms(words: np.ndarray) -> np.ndarray:
    """(B, n) float64 uniforms in [0, 1) with 53 random bits, from two uint32 words each."""
    w = words[:, :-1].astype(np.uint64)
    hi, lo = w[..., 0] >> np.uint64(5), w[..., 1] >> np.uint64(6)
    return (hi * np.uint64(1 << 26) + lo).astype(np.float64) / float(1 << 53)


_STD_NORMAL = statistics.NormalDist()


def transform(d: Dist, u: np.ndarray) -> np.ndarray:
    """Map uniforms u in [0, 1) to the spec's distribution, elementwise in float64."""
    p = d.params
    if d.kind == "uniform":
        return np.clip(p["low"] + u * (p["high"] - p["low"]), p["low"], p["high"])
    if d.kind == "loguniform":
        a, b = math.log(p["low"]), math.log(p["high"])
        return np.clip(np.exp(a + u * (b - a)), p["low"], p["high"])
    if d.kind == "choice":
        w = np.asarray(p.get("weights", [1.0] * len(p["values"])), float)
        cdf = np.cumsum(w) / w.sum()
        pos = np.minimum(np.searchsorted(cdf, u, side="right"), len(w) - 1)
        return np.asarray(p["values"])[pos]
    # truncated normal by inverse CDF; reflect so the tail we invert is the lower one (precise)
    m, s, lo, hi = p["mean"], p["std"], p["low"], p["high"]
    flip = (lo - m) / s > 0
    a, b = ((m - hi) / s, (m - lo) / s) if flip else ((lo - m) / s, (hi - m) / s)
    pa, pb = _STD_NORMAL.cdf(a), _STD_NORMAL.cdf(b)
    q = np.clip(pa + u * (pb - pa), 1e-300, 1.0 - 1e-16)
    z = np.array([_STD_NORMAL.inv_cdf(float(x)) for x in q])
    return np.clip(m + s * (-z if flip else z), lo, hi)
