"""Parameter spaces: which Scenario fields a sweep varies, and how, parsed from a TOML table.

A space maps *names* to *specs*. Names address `Scenario` fields with dots:

- top level: ``change_time`` (s), ``stiffness_factor``, ``mass_factor``,
  ``joint_friction_factor``, ``surface_friction_factor`` (multipliers applied from change_time
  on), ``noise`` (fraction), ``angle_noise_scale`` (rad), ``radius`` (m), ``force`` (N),
  ``angular_speed`` (rad/s), ``ramp_time`` (s);
- ``arm.<field>``: ``l1 l2 l3`` (m), ``m1 m2 m3`` (kg), ``waist_inertia`` (kg m^2), ``g``
  (m/s^2), ``joint_viscous`` (N m s/rad), ``joint_coulomb`` (N m), ``coulomb_width`` (rad/s);
  a vector field (the joint frictions) gets the same sampled value on all three joints;
- ``surface.<field>``: ``stiffness`` (N/m), ``damping`` (N s/m), ``g0 g1 g2`` (-), ``b1 b2``
  (s/m), ``velocity_width`` (m/s);
- ``case``: one of the paper's six cases (`anfc_jax.scenario.PAPER_CASES`), which sets the
  change factors and the noise of that case; it cannot be combined with those five names.

The list is derived from the dataclasses (`allowed_names()`), so new fields are picked up
(the nested options ``sensors.<field>``, ``actuators.<field>``, ``path.<field>`` and
``force_profile.<field>`` of the richer world among them).

The base scenario, which every unvaried field comes from, is `Scenario()` unless the table
names one: ``base = "figure_eight"`` (any name of `anfc_jax.catalogue.named_scenario`: a paper
case, a path, sensing or surface scenario). That is how a sweep, a tuning run or a worst-case
search runs on another path, surface, sensor or actuator model: their kinds are static.

Specs (TOML inline tables; a nested table ``[space.surface]`` works like the dotted name):

- a bare number (or ``{dist = "fixed", value = x}``): fixed value;
- ``{dist = "uniform", low, high}``; ``{dist = "loguniform", low, high}`` (low > 0);
- ``{dist = "normal", mean, std, low, high}``: normal truncated to [low, high] (required);
- ``{dist = "choice", values = [...], weights = [...]}`` (weights optional);
- ``{grid = [...]}``, ``{dist = "grid", values = [...]}`` or
  ``{dist = "grid", low, high, num, scale = "linear" | "log"}``: a grid value.

Grids form a full factorial: with grid sizes s_1..s_k (G = prod s_j), scenario i takes grid
cell ``i % G`` (row-major, the last grid fastest), so any prefix of G consecutive indices covers
the grid once; random names are drawn independently on top.

A design (``design = "sobol"``, or a table ``design = { kind = ..., ... }``; default
``"random"``) chooses the unit-cube point each scenario's distributed names map from: independent
random bits (below), a scrambled Sobol' or Halton sequence, a Latin hypercube, the Saltelli design
of Sobol' indices, or an importance-sampling proposal (see `anfc_jax.sweep.design`).

Determinism: scenario i's key is ``fold_in(PRNGKey(seed), i)``; with the random design each name
draws 53 random bits from ``fold_in(key_i, crc32(name))``, and its sensor-noise key is
``fold_in(key_i, crc32("__noise__"))``. Only integer bits come from JAX; the transforms
(uniform, log, inverse normal CDF) run elementwise in float64 numpy / Python, so a scenario's
values depend only on (seed, i, its spec), never on the batch, chunk size, device or process
count.

Validation happens at parse time (`from_dict`), naming the key: unknown names or spec keys,
bad distributions, and supports that leave a field's physical range (probed by building the
scenario at every support endpoint, and at every corner of radius x arm.l2 x arm.l3 for the
reach constraint). `sample` validates the sampled batch again, concretely.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import zlib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.catalogue import named_scenario
from anfc_jax.experiment import set_fields
from anfc_jax.scenario import Scenario, paper_scenario
from anfc_jax.sweep.design import Design, parse_design
from anfc_jax.sweep.dists import Dist, parse_spec, transform, unit_uniforms

__all__ = ["ParameterSpace", "allowed_names"]

# the nested parameter groups (arm, surface, sensors, actuators, ...): their array fields are
# addressed as "group.field"; their static fields (kinds, step counts) are not sampled
_SUB = tuple(
    f.name for f in dataclasses.fields(Scenario) if dataclasses.is_dataclass(f.default_factory)
)
_COUPLED = ("radius", "arm.l2", "arm.l3")  # the reach constraint couples these
_NOISE_TAG = zlib.crc32(b"__noise__")
_PICK_TAG = zlib.crc32(b"__component__")  # importance design: mixture component of a row
_DISTRIBUTED = ("uniform", "loguniform", "normal", "choice")
# The fields a paper case sets (see `anfc_jax.scenario.paper_scenario`).
_CASE_FIELDS = (
    "stiffness_factor",
    "mass_factor",
    "joint_friction_factor",
    "surface_friction_factor",
    "noise",
)


def allowed_names(base: Scenario | None = None) -> tuple[str, ...]:
    """Every name a space may vary: Scenario fields, ``arm.*``, ``surface.*`` and ``case``."""
    base = Scenario() if base is None else base
    out = []
    for f in dataclasses.fields(base):
        v = getattr(base, f.name)
        if f.name in _SUB:
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(v)
                    if not g.metadata.get("static", False)]  # fmt: skip
        elif not dataclasses.is_dataclass(v):
            out.append(f.name)
    return (*out, "case")


def _flatten(d: Mapping[str, Any], allowed: tuple[str, ...]) -> dict[str, Any]:
    """Accept dotted names and nested tables ({"surface": {"stiffness": ...}}) alike."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k in _SUB and isinstance(v, Mapping) and "dist" not in v and "grid" not in v:
            for kk, vv in v.items():
                out[f"{k}.{kk}"] = vv
        else:
            out[k] = v
    for k in out:
        if k not in allowed:
            raise ValueError(f"space: unknown name {k!r}: allowed {', '.join(allowed)}")
    return out


def _is_partial(spec: Any) -> bool:
    return isinstance(spec, Mapping) and "dist" not in spec and "grid" not in spec


def _refuse_partial_entries(flat: Mapping[str, Any]) -> None:
    """A table without ``dist`` or ``grid`` is what ``--set space.NAME.KEY=...`` leaves where the
    space has no entry NAME: a ValueError naming it and the entries there are."""
    for name, spec in flat.items():
        if not _is_partial(spec):
            continue
        given = ", ".join(f"{k} = {v!r}" for k, v in spec.items())
        others = [n for n, s in flat.items() if n != name and not _is_partial(s)]
        raise ValueError(
            f"space[{name!r}] = {{{given}}} names no dist: the space has no entry {name!r} to "
            f"change (its entries: {', '.join(others) or 'none'}); a new entry needs a whole "
            'spec, e.g. {dist = "uniform", low = ..., high = ...}'
        )


@functools.partial(jax.jit, static_argnames=("tags",))
def _derive(seed_key: jax.Array, idx: jax.Array, tags: tuple[int, ...]) -> jax.Array:
    """(B, n_tags + 1, 2) uint32: per scenario, two random words per tag, then its noise key."""

    def one(i):
        k = jax.random.fold_in(seed_key, i)
        words = [jax.random.bits(jax.random.fold_in(k, t), (2,), jnp.uint32) for t in tags]
        return jnp.stack([*words, jax.random.fold_in(k, _NOISE_TAG)])

    return jax.vmap(one)(idx)


class ParameterSpace:
    """A parsed, validated parameter space over a base Scenario (see module docstring)."""

    def __init__(
        self,
        dists: dict[str, Dist],
        base: Scenario,
        design: Design | None = None,
        n: int | None = None,
    ) -> None:
        self.dists = dists
        self.base = base
        self.design = Design() if design is None else design
        self.n = n
        self._grid_names = tuple(n for n, d in dists.items() if d.kind == "grid")
        self._grid_shape = tuple(len(dists[n].params["values"]) for n in self._grid_names)
        # the design's coordinates are in sorted name order, so that they do not depend on the
        # order of the TOML table (the config hash does not, and manifests store keys sorted)
        self._random_names = tuple(sorted(n for n, d in dists.items() if d.kind in _DISTRIBUTED))
        self._tags = tuple(zlib.crc32(n.encode()) for n in self._random_names)
        if self.design.kind == "importance":
            self._tags = (*self._tags, _PICK_TAG)
        if len(set(self._tags) | {_NOISE_TAG}) != len(self._tags) + 1:  # pragma: no cover
            raise ValueError("space: two names hash to the same stream; rename one")
        self._validate_supports()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_dict(
        cls, d: Mapping[str, Any], base: Scenario | None = None, n: int | None = None
    ) -> ParameterSpace:
        """Parse and validate a space table; raises ValueError naming the offending key.

        Args:
          d: name -> spec (see module docstring), dotted names or nested tables, and optionally
            ``design`` (see `anfc_jax.sweep.design`).
          base: the scenario every unvaried field comes from (default `Scenario()`).
          n: the sweep's number of scenarios (the Latin hypercube design needs it).
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"space must be a table, got {type(d).__name__}")
        d = dict(d)
        base_name = d.pop("base", None)
        if base_name is not None:
            if not isinstance(base_name, str):
                raise ValueError("space.base must be the name of a scenario")
            try:
                base = named_scenario(base_name)
            except ValueError as e:
                raise ValueError(f"space.base: {e}") from None
        base = Scenario() if base is None else base
        design_spec = d.pop("design", None)
        flat = _flatten(d, allowed_names(base))
        _refuse_partial_entries(flat)
        dists = {n: parse_spec(n, s) for n, s in flat.items()}
        if "case" in dists:
            clash = [n for n in _CASE_FIELDS if n in dists]
            if clash:
                raise ValueError(
                    f"space['case'] sets {', '.join(_CASE_FIELDS)}; it cannot be combined with "
                    f"space[{clash[0]!r}]"
                )
        random_names = tuple(n for n, s in dists.items() if s.kind in _DISTRIBUTED)
        has_grid = any(s.kind == "grid" for s in dists.values())
        design = parse_design(design_spec, random_names, has_grid)
        return cls(dists, base, design, n)

    @property
    def names(self) -> tuple[str, ...]:
        """Every name in the space, in declaration order."""
        return tuple(self.dists)

    @property
    def varied(self) -> tuple[str, ...]:
        """The names that take more than one value."""
        return tuple(n for n, d in self.dists.items() if len(set(map(str, d.support))) > 1)

    @property
    def grid_size(self) -> int:
        """Number of grid cells G (1 without grids)."""
        return int(np.prod(self._grid_shape)) if self._grid_shape else 1

    @property
    def random_names(self) -> tuple[str, ...]:
        """The names drawn from a distribution, sorted: the design's coordinates, in order."""
        return self._random_names

    def to_dict(self) -> dict[str, Any]:
        """The canonical spec of every name, and the design unless random (for manifests)."""
        out: dict[str, Any] = {n: d.to_dict() for n, d in self.dists.items()}
        if self.design != Design():
            out["design"] = self.design.to_dict()
        return out

    def unit_points(self, seed: int, indices: np.ndarray) -> np.ndarray:
        """(B, d) float64 unit-cube points of the rows, one column per `random_names` entry."""
        idx = _check_indices(indices)
        if self.design.is_random:
            return self._from_words(self._words(seed, idx))
        return self.design.unit_points(seed, idx, len(self._random_names), self.n)

    def _from_words(self, words: np.ndarray) -> np.ndarray:
        u = unit_uniforms(words)
        if self.design.kind == "importance":
            u = self.design.proposal_points(u[:, :-1], u[:, -1], self._random_names)
        return u

    # --------------------------------------------------------------------- sampling

    def keys(self, seed: int, indices: np.ndarray) -> np.ndarray:
        """Sensor-noise PRNG keys, (B, 2) uint32: fold_in(fold_in(PRNGKey(seed), i), tag)."""
        idx = self.design.noise_indices(_check_indices(indices), len(self._random_names))
        return self._words(seed, idx)[:, -1]

    def sample(self, seed: int, indices: np.ndarray) -> tuple[Scenario, dict[str, np.ndarray]]:
        """Scenarios `indices` of the sweep with this `seed`.

        Returns:
          A stacked Scenario (leading axis B = len(indices)), validated concretely, and the
          value of every name per scenario (float64 arrays; strings for ``case``).
        """
        sc, values, _ = self.sample_with_keys(seed, indices)
        return sc, values

    def sample_with_keys(
        self, seed: int, indices: np.ndarray
    ) -> tuple[Scenario, dict[str, np.ndarray], np.ndarray]:
        """`sample` and `keys` in one pass: (Scenario, values, (B, 2) uint32 noise keys)."""
        idx = _check_indices(indices)
        if self.design.is_random:  # one pass over the JAX bits: points and noise keys
            words = self._words(seed, idx)
            u, keys = self._from_words(words), words[:, -1]
        else:
            u, keys = self.unit_points(seed, idx), self.keys(seed, idx)
        values: dict[str, np.ndarray] = {}
        cell = idx % self.grid_size
        grid_pos = np.unravel_index(cell, self._grid_shape) if self._grid_shape else ()
        for n, d in self.dists.items():
            if d.kind == "grid":
                pos = grid_pos[self._grid_names.index(n)]
                values[n] = np.asarray(d.params["values"])[pos]
            elif d.kind == "fixed":
                values[n] = np.full(len(idx), d.params["value"])
            else:
                values[n] = transform(d, u[:, self._random_names.index(n)])
        try:
            sc = self.build(values, len(idx))
        except ValueError as e:
            raise ValueError(f"space: a sampled scenario is not physical: {e}") from None
        return sc, values, keys

    @property
    def may_be_noisy(self) -> bool:
        """Whether any scenario of the space can have sensor noise (noise > 0)."""
        if "case" in self.dists:
            return "noise" in self.dists["case"].support or float(self.base.noise) > 0
        if "noise" in self.dists:
            return max(self.dists["noise"].support) > 0
        return bool(np.any(np.asarray(self.base.noise) > 0))

    def build(self, values: Mapping[str, np.ndarray], batch: int) -> Scenario:
        """The stacked Scenario that sets each name to its per-scenario value (validated)."""
        sc = jax.tree_util.tree_map(
            lambda a: np.broadcast_to(np.asarray(a), (batch, *np.shape(a))).copy(), self.base
        )
        fields: dict[str, np.ndarray] = {}
        for n, v in values.items():
            if n == "case":
                cases = [paper_scenario(str(c)) for c in v]
                for f in _CASE_FIELDS:
                    fields[f] = np.array([float(getattr(c, f)) for c in cases])
            else:
                fields[n] = np.asarray(v, float)
        return set_fields(sc, fields, validate=True)

    def _words(self, seed: int, indices: np.ndarray) -> np.ndarray:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed = {seed!r} must be a non-negative integer")
        idx = _check_indices(indices)
        # pad to a power of two (>= 64) so that few batch sizes are ever compiled
        size = max(64, 1 << max(len(idx) - 1, 0).bit_length())
        padded = np.zeros(size, np.uint32)
        padded[: len(idx)] = idx
        w = _derive(jax.random.PRNGKey(int(seed)), jnp.asarray(padded), self._tags)
        return np.asarray(w)[: len(idx)]

    # ------------------------------------------------------------------- validation

    def _validate_supports(self) -> None:
        """Build the scenario at every support endpoint (and reach corners) to refuse ranges."""
        low = {n: d.support[0] for n, d in self.dists.items()}
        rows: list[tuple[str, dict[str, Any]]] = [("every name at its first value", low)]
        coupled = [n for n in _COUPLED if n in self.dists]
        for n, d in self.dists.items():
            for v in d.support[1:]:
                what = f"space[{n!r}] = {v!r}"
                if d.kind in ("uniform", "loguniform", "normal"):
                    what = f"space[{n!r}] high = {v!r}"
                if n in coupled and len(coupled) > 1:
                    others = ", ".join(f"{k} = {low[k]!r}" for k in coupled if k != n)
                    what += f" (with {others})"
                rows.append((what, {**low, n: v}))
        corners = itertools.product(*[self.dists[n].support for n in coupled]) if coupled else ()
        for combo in corners:
            vals = dict(zip(coupled, combo, strict=True))
            desc = ", ".join(f"{k} = {v!r}" for k, v in vals.items())
            rows.append((f"space[{coupled[0]!r}] with {desc}", {**low, **vals}))
        for what, vals in rows:
            try:
                self.build({k: np.asarray([v]) for k, v in vals.items()}, 1)
            except ValueError as e:
                if what.startswith("every name"):
                    what = _first_culprit(self, low, e)
                raise ValueError(f"{what} makes the plant non-physical: {e}") from None


def _first_culprit(space: ParameterSpace, low: dict[str, Any], err: Exception) -> str:
    """Name the key whose first value breaks the base scenario, for a clear message."""
    for n, v in low.items():
        try:
            space.build({n: np.asarray([v])}, 1)
        except ValueError:
            ranged = space.dists[n].kind in ("uniform", "loguniform", "normal")
            return f"space[{n!r}] {'low ' if ranged else ''}= {v!r}"
    return "the space"


def _check_indices(indices: Any) -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise ValueError("indices must be a 1-D array of integers")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= 2**32):
        raise ValueError("indices must lie in [0, 2**32)")
    return idx
