"""The search box: a sweep's ``[space]`` read as bounds, and the map from the unit cube to plants.

Each entry of the space with ``low`` / ``high`` (``uniform``, ``normal``: searched on a linear
scale; ``loguniform``: on a log scale) is a searched coordinate; a fixed value stays fixed; a
``choice``, ``grid`` or ``case`` entry is refused (a box needs bounds). A search works on
u in [0, 1]^d; `Box.values` maps u to field values (numpy, float64) and `Box.values_jax` does
the same inside a traced function, so the objective is differentiable in u.

`Box.scaled(alpha)` is the box scaled by alpha around the nominal plant (in the search scale of
each coordinate: alpha = 0 is the nominal point, alpha = 1 the box itself), for the robustness
margin.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.scenario import Scenario
from anfc_jax.sweep.space import ParameterSpace

# Fields whose effect on the loss is a jump (a step change at change_time: the metrics window
# and every state after it move with it), so their gradient is zero almost everywhere.
BLACK_BOX_FIELDS = ("change_time",)


@dataclasses.dataclass(frozen=True)
class Box:
    """Bounds of the searched fields (hashable: it is a static argument of compiled calls).

    Attributes:
      names: the searched fields, in the space's order (dotted names, see
        `anfc_jax.sweep.space`). low, high: their bounds (field units). log: whether a
        coordinate is searched on a log scale. nominal: the nominal plant's value of each.
    """

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    log: tuple[bool, ...]
    nominal: tuple[float, ...]

    @property
    def dim(self) -> int:
        """Number of searched coordinates d."""
        return len(self.names)

    @property
    def gradient_mask(self) -> np.ndarray:
        """(d,) bool: True where gradients are used (every field but `BLACK_BOX_FIELDS`)."""
        return np.array([n not in BLACK_BOX_FIELDS for n in self.names], bool)

    def _scale(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        lg = np.asarray(self.log, bool)
        a = np.where(lg, np.log(np.where(lg, lo, 1.0)), lo)
        b = np.where(lg, np.log(np.where(lg, hi, 1.0)), hi)
        return a, b

    def values(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Field values (float64) at points u (..., d) of the unit cube (clipped to it)."""
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        a, b = self._scale()
        v = a + u * (b - a)
        lg = np.asarray(self.log, bool)
        v[..., lg] = np.exp(v[..., lg])
        v = np.clip(v, self.low, self.high)
        return {n: v[..., j] for j, n in enumerate(self.names)}

    @property
    def scale(self) -> np.ndarray:
        """(2, d) float64: each coordinate's bounds in its search scale (log for log fields);
        the traced argument of `values_jax`, so one compiled program serves every scaled box."""
        return np.stack(self._scale())

    def values_jax(self, u: jax.Array, scale: jax.Array | None = None) -> dict[str, jax.Array]:
        """`values` for one traced point u (d,), differentiable in u (no clipping).

        Args:
          u: the point. scale: (2, d) bounds in search scale (default: this box's `scale`).
        """
        scale = jnp.asarray(self.scale if scale is None else scale, u.dtype)
        z = scale[0] + u * (scale[1] - scale[0])
        return {
            n: (jnp.exp(z[j]) if lg else z[j])
            for j, (n, lg) in enumerate(zip(self.names, self.log, strict=True))
        }

    @property
    def shape_key(self) -> tuple:
        """What a compiled program depends on: the names and scales, not the bounds."""
        return (self.names, self.log)

    def unit(self, values: Mapping[str, Any]) -> np.ndarray:
        """The inverse of `values`: u (..., d) of given field values."""
        a, b = self._scale()
        cols = []
        for j, n in enumerate(self.names):
            v = np.asarray(values[n], float)
            cols.append(((np.log(v) if self.log[j] else v) - a[j]) / (b[j] - a[j]))
        return np.stack(cols, axis=-1)

    def scaled(self, alpha: float) -> Box:
        """The box scaled by alpha around the nominal point, in each coordinate's search scale
        (alpha = 0 collapses it onto the nominal point, where `values` is that point)."""
        if not (math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha = {alpha!r} must be a finite number >= 0")
        a, b = self._scale()
        nom = np.asarray(self.nominal, float)
        lg = np.asarray(self.log, bool)
        c = nom.copy()
        c[lg] = np.log(nom[lg])
        lo, hi = c - alpha * (c - a), c + alpha * (b - c)
        lo[lg], hi[lg] = np.exp(lo[lg]), np.exp(hi[lg])
        return dataclasses.replace(self, low=tuple(map(float, lo)), high=tuple(map(float, hi)))

    def to_dict(self) -> dict[str, Any]:
        """name -> {low, high, scale, nominal} (for manifests and reports)."""
        return {
            n: {"low": lo, "high": hi, "scale": "log" if lg else "linear", "nominal": nm}
            for n, lo, hi, lg, nm in zip(
                self.names, self.low, self.high, self.log, self.nominal, strict=True
            )
        }


def _base_value(base: Scenario, name: str) -> float:
    obj: Any = base
    for part in name.split("."):
        obj = getattr(obj, part)
    return float(np.ravel(np.asarray(obj))[0])


def box_from_space(
    space: ParameterSpace, nominal: Mapping[str, float] | None = None, where: str = "config"
) -> tuple[Box, Scenario]:
    """The box of a parsed space, and the base scenario (fixed entries applied, unbatched).

    Args:
      space: the parsed ``[space]`` table.
      nominal: name -> nominal value (default: the base `Scenario`'s own value of the field).
      where: the key prefix used in error messages.

    Raises:
      ValueError: naming the key, for an entry without bounds or an unknown nominal name.
    """
    names, low, high, log = [], [], [], []
    fixed: dict[str, np.ndarray] = {}
    for n, d in space.dists.items():
        if d.kind in ("uniform", "normal", "loguniform"):
            names.append(n)
            low.append(float(d.params["low"]))
            high.append(float(d.params["high"]))
            log.append(d.kind == "loguniform")
        elif d.kind == "fixed":
            fixed[n] = np.asarray([d.params["value"]])
        else:
            raise ValueError(
                f"{where}.space[{n!r}]: a search box needs low and high (dist = uniform, "
                f"loguniform or normal) or a fixed value, not dist = {d.kind!r}"
            )
    if not names:
        raise ValueError(f"{where}.space: the box is empty: give at least one field low and high")
    stacked = space.build(fixed, 1)
    base = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], stacked)
    # the searched fields' options switched on (a sensor or actuator option at its "off" value
    # is compiled out, see `anfc_jax.sensors`): the structure of the box's two corners
    ends = {n: np.asarray([lo, hi]) for n, lo, hi in zip(names, low, high, strict=True)}
    corners = space.build({**{k: np.repeat(v, 2) for k, v in fixed.items()}, **ends}, 2)
    base = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(corners),
                                        jax.tree_util.tree_leaves(base))  # fmt: skip
    nominal = dict(nominal or {})
    for k in nominal:
        if k not in names:
            raise ValueError(
                f"{where}.falsify.nominal.{k} is not a searched field: allowed {', '.join(names)}"
            )
        v = nominal[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{where}.falsify.nominal.{k} = {v!r} must be a finite number")
    nom = tuple(float(nominal.get(n, _base_value(base, n))) for n in names)
    box = Box(tuple(names), tuple(low), tuple(high), tuple(log), nom)
    return box, base


def check_nominal_inside(box: Box, where: str = "config") -> None:
    """Refuse a nominal point outside the box (the margin scales the box around it)."""
    for n, lo, hi, v in zip(box.names, box.low, box.high, box.nominal, strict=True):
        if not lo <= v <= hi:
            raise ValueError(
                f"{where}.falsify.nominal.{n} = {v:g} lies outside the box [{lo:g}, {hi:g}]: "
                f"set falsify.nominal.{n} inside it (the margin scales the box around it)"
            )
