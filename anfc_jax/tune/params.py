"""Parameterisation of the tuned gains: a flat vector u in a box <-> a controller's gains.

Each tuned field (a dot path into the gains dataclass, e.g. ``"K"`` or
``"memberships.s_widths"``) has a transform and bounds [lo, hi] on its value:
- ``"log"``: value = exp(u), so the gain is positive by construction (needs lo > 0); a step of
  size h in u is a relative change of about h in the gain, the same for K = 30 and Gamma = 5000.
- ``"linear"``: value = lo + (hi - lo) u with u in [0, 1]; the way to tune a gain whose start
  value is the bound itself (the paper's boundary layer and leakage are 0) or a signed one
  (membership centres). Scaling by the range keeps Adam's per-coordinate step meaningful.

The box is kept by projection after every optimiser step (`project`), and `to_gains` clips u into
it as well, so every gains value it returns lies in [lo, hi] whatever u it is given.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

TRANSFORMS = ("log", "linear")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One tuned gains field.

    Attributes:
      name: dot path into the gains (``"K"``, ``"memberships.s_widths"``, ``"Kp"``).
      transform: ``"log"`` or ``"linear"`` (see module docstring).
      lo, hi: bounds on the value, in the field's own unit.
      shape: the field's array shape (filled in by `ParamSpace.build`).
    """

    name: str
    transform: str
    lo: float
    hi: float
    shape: tuple[int, ...] = ()

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def _get(gains: Any, name: str) -> Any:
    obj = gains
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _replace(gains: Any, name: str, value: Any) -> Any:
    head, _, rest = name.partition(".")
    if rest:
        return dataclasses.replace(gains, **{head: _replace(getattr(gains, head), rest, value)})
    return dataclasses.replace(gains, **{head: value})


def tunable_fields(gains: Any) -> tuple[str, ...]:
    """Dot paths of the fields that can be tuned (the float arrays of the gains)."""
    out = []
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if dataclasses.is_dataclass(v):
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(v)]
        else:
            out.append(f.name)
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class ParamSpace:
    """The tuned fields, in order; hashable, so it can be a static argument of `jax.jit`."""

    specs: tuple[ParamSpec, ...]

    @classmethod
    def build(cls, table: dict[str, dict[str, Any]], start: Any) -> ParamSpace:
        """Validate a config table ``{name: {transform, lo, hi}}`` against the start gains.

        Raises:
          ValueError: naming the key, for an unknown field or transform, bounds that are not
            ordered or not allowed by the gains class, or a start value outside the bounds.
        """
        if not table:
            raise ValueError("params: at least one gains field must be tuned")
        allowed = tunable_fields(start)
        specs = []
        for name, spec in table.items():
            where = f"params.{name}"
            if name not in allowed:
                raise ValueError(f"{where} is not a tunable field: allowed {', '.join(allowed)}")
            unknown = set(spec) - {"transform", "lo", "hi"}
            if unknown:
                raise ValueError(
                    f"{where}.{sorted(unknown)[0]} is unknown: allowed transform, lo, hi"
                )
            transform = spec.get("transform", "log")
            if transform not in TRANSFORMS:
                raise ValueError(
                    f"{where}.transform = {transform!r}: allowed {', '.join(TRANSFORMS)}"
                )
            try:
                lo, hi = float(spec["lo"]), float(spec["hi"])
            except KeyError as e:
                raise ValueError(
                    f"{where}.{e.args[0]} is missing: bounds lo < hi are required"
                ) from e
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f"{where}: bounds lo = {lo:g}, hi = {hi:g} must be finite, lo < hi"
                )
            if transform == "log" and lo <= 0:
                raise ValueError(
                    f"{where}.lo = {lo:g} is out of range for transform 'log': allowed > 0"
                )
            value = np.asarray(_get(start, name), np.float64)
            for bound in (lo, hi):  # let the gains class check its own ranges (ValueError)
                _replace(start, name, np.full(value.shape, bound))
            tol = 1e-6 * max(abs(lo), abs(hi))
            if np.any(value < lo - tol) or np.any(value > hi + tol):
                raise ValueError(
                    f"{where}: start value {value.ravel().tolist()} is out of range: allowed "
                    f"[{lo:g}, {hi:g}]"
                )
            specs.append(ParamSpec(name, transform, lo, hi, tuple(value.shape)))
        return cls(tuple(specs))

    @property
    def size(self) -> int:
        """Length of the flat parameter vector u."""
        return sum(s.size for s in self.specs)

    def labels(self) -> list[str]:
        """One label per entry of u, e.g. ``K[2]`` or ``memberships.s_widths[1,0]``."""
        out = []
        for s in self.specs:
            for idx in np.ndindex(*s.shape) if s.shape else [()]:
                out.append(s.name + (f"[{','.join(map(str, idx))}]" if idx else ""))
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box [u_lo, u_hi] of the flat vector u."""
        lo, hi = [], []
        for s in self.specs:
            a, b = (math.log(s.lo), math.log(s.hi)) if s.transform == "log" else (0.0, 1.0)
            lo += [a] * s.size
            hi += [b] * s.size
        return np.asarray(lo), np.asarray(hi)

    def project(self, u: Array) -> Array:
        """u clipped into its box (the projection applied after every optimiser step)."""
        lo, hi = self.bounds()
        return jnp.clip(u, jnp.asarray(lo, u.dtype), jnp.asarray(hi, u.dtype))

    def _split(self, u: Array) -> list[Array]:
        out, i = [], 0
        for s in self.specs:
            out.append(u[i : i + s.size].reshape(s.shape))
            i += s.size
        return out

    def values(self, u: Array) -> dict[str, Array]:
        """The gains values (field unit) of every tuned field, clipped into [lo, hi]."""
        out = {}
        for s, v in zip(self.specs, self._split(self.project(jnp.asarray(u))), strict=True):
            out[s.name] = jnp.exp(v) if s.transform == "log" else s.lo + (s.hi - s.lo) * v
        return out

    def to_gains(self, u: Array, base: Any) -> Any:
        """`base` with the tuned fields set from u (differentiable; works on tracers)."""
        gains = base
        for name, v in self.values(u).items():
            gains = _replace(gains, name, v.astype(jnp.asarray(_get(base, name)).dtype))
        return gains

    def from_gains(self, gains: Any, dtype: Any = jnp.float32) -> Array:
        """The flat u of given gains (inverse of `to_gains` on the tuned fields)."""
        parts = []
        for s in self.specs:
            v = np.asarray(_get(gains, s.name), np.float64).ravel()
            if s.transform == "log":
                parts.append(np.log(np.clip(v, s.lo, s.hi)))
            else:
                parts.append((np.clip(v, s.lo, s.hi) - s.lo) / (s.hi - s.lo))
        return jnp.asarray(np.concatenate(parts), dtype)
