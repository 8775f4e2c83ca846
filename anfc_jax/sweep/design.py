"""Designs of experiments for a sweep's ``[space]``: which unit-cube point scenario i gets.

A design maps scenario index i to a point u_i in [0, 1)^d, one coordinate per distributed name
of the space (in sorted name order, `anfc_jax.sweep.space.ParameterSpace.random_names`); each
name's inverse CDF (`anfc_jax.sweep.dists.transform`) turns its coordinate into a value.
Kinds (``[space] design = "sobol"`` or a table ``design = { kind = "sobol", scramble = true }``):

- ``random`` (default): independent draws, u_i from ``fold_in(PRNGKey(seed), i)`` (see
  `anfc_jax.sweep.space`);
- ``sobol``: Owen-scrambled Sobol' sequence (`scipy.stats.qmc.Sobol`), point i of the sequence;
  best with n a power of two;
- ``halton``: scrambled Halton sequence (`scipy.stats.qmc.Halton`), point i;
- ``lhs``: Latin hypercube of the sweep's n points (`scipy.stats.qmc.LatinHypercube`): the only
  design whose points depend on n (it is generated whole, once per process, and cached);
- ``saltelli``: the design Sobol' indices need (Saltelli 2010), in blocks of d + 2 rows: from
  the 2d-dimensional scrambled Sobol' point j = i // (d + 2), with A_j its first d and B_j its
  last d coordinates, row r = i % (d + 2) is A_j (r = 0), A_j with coordinate r - 1 taken from
  B_j (r = 1..d), or B_j (r = d + 1) -- SALib's order without second-order terms. n must be a
  multiple of d + 2; `anfc_jax.sweep.sobol.sobol_indices` reads the blocks back;
- ``importance``: draws from a proposal density q on the unit cube, for rare failures: with
  probability ``defensive`` a uniform point, else every name in ``proposal`` from its
  Beta(a, b) (the other names uniform); the weight of a row is 1 / q(u_i)
  (`anfc_jax.sweep.importance.importance_weights`); `anfc_jax.sweep.importance.fit_proposal`
  fits the table from a first pass.

Determinism: every kind but ``lhs`` is a pure function of (seed, i) (the scrambled sequences are
generated from ``numpy.random.default_rng(seed)`` and fast-forwarded to i; ``importance`` uses
the JAX bits of ``fold_in(PRNGKey(seed), i)``); ``lhs`` is a pure function of (seed, n, i). So
rows never depend on chunk size, device or process count. Sensor-noise keys stay
``fold_in(fold_in(PRNGKey(seed), i), tag)``, except in the Saltelli design, where the rows of a
block built from A_j share the noise key of the block's first row (the noise sample path is an
unlisted input, and the estimators need it to come from A wherever the listed inputs do).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from anfc_jax.validate import check_bool, check_float, check_int

DESIGNS = ("random", "sobol", "halton", "lhs", "saltelli", "importance")
_KEYS: dict[str, set[str]] = {
    "random": set(),
    "sobol": {"scramble"},
    "halton": {"scramble"},
    "lhs": {"scramble", "strength"},
    "saltelli": {"scramble"},
    "importance": {"defensive", "proposal"},
}
_RUN_GAP = 4096  # indices further apart than this are generated as separate runs


@dataclasses.dataclass(frozen=True)
class Design:
    """A parsed design (see module docstring). `params` holds the normalised options."""

    kind: str = "random"
    params: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def is_random(self) -> bool:
        """Independent draws from the JAX bits (the default, and ``importance``)."""
        return self.kind in ("random", "importance")

    def to_dict(self) -> dict[str, Any]:
        """The canonical table (what the manifest records)."""
        return {"kind": self.kind, **self.params}

    def block(self, d: int) -> int:
        """Rows per independent block: d + 2 for ``saltelli``, else 1."""
        return d + 2 if self.kind == "saltelli" else 1

    def noise_indices(self, indices: np.ndarray, d: int) -> np.ndarray:
        """The index whose noise key each row uses (itself, but see the Saltelli design)."""
        idx = np.asarray(indices, np.int64)
        if self.kind != "saltelli":
            return idx
        j, r = np.divmod(idx, d + 2)
        return np.where(r == d + 1, idx, j * (d + 2))

    def unit_points(self, seed: int, indices: np.ndarray, d: int, n: int | None) -> np.ndarray:
        """(B, d) float64 points in [0, 1) of the rows `indices` (quasi-random kinds only).

        Args:
          seed: the sweep's seed (>= 0).
          indices: scenario indices, (B,) integers >= 0.
          d: number of random names of the space.
          n: the sweep's size (needed by ``lhs`` only).
        """
        idx = np.asarray(indices, np.int64)
        if self.is_random:
            raise ValueError(f"design {self.kind!r} draws its points from JAX bits")
        scramble = bool(self.params.get("scramble", True))
        if d == 0:
            return np.zeros((len(idx), 0))
        if self.kind == "lhs":
            if n is None:
                raise ValueError("space.design = 'lhs' needs the sweep's size n")
            if len(idx) and idx.max() >= n:
                raise ValueError(f"design 'lhs': index {idx.max()} is out of range [0, {n})")
            pts = _lhs(int(seed), d, int(n), scramble, int(self.params.get("strength", 1)))
            return pts[idx]
        if self.kind in ("sobol", "halton"):
            return _sequence(self.kind, int(seed), d, scramble, idx)
        # saltelli: blocks of d + 2 rows from the 2d-dimensional Sobol' point of the block
        j, r = np.divmod(idx, d + 2)
        base = _sequence("sobol", int(seed), 2 * d, scramble, j)
        a, b = base[:, :d], base[:, d:]
        out = np.where((r == d + 1)[:, None], b, a)
        cols = np.arange(d)[None, :]
        swap = (cols == (r - 1)[:, None]) & ((r >= 1) & (r <= d))[:, None]
        return np.where(swap, b, out)

    def proposal_density(self, u: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        """q(u) of the ``importance`` design at points u (B, d), columns in `names` order."""
        from scipy.stats import beta

        alpha = float(self.params.get("defensive", 0.2))
        prod = np.ones(len(u))
        for k, n in enumerate(names):
            if n in self.params.get("proposal", {}):
                p = self.params["proposal"][n]
                prod *= beta.pdf(u[:, k], p["a"], p["b"])
        return alpha + (1.0 - alpha) * prod

    def proposal_points(
        self, u0: np.ndarray, pick: np.ndarray, names: tuple[str, ...]
    ) -> np.ndarray:
        """``importance`` points from uniforms u0 (B, d) and component uniforms pick (B,)."""
        from scipy.stats import beta

        alpha = float(self.params.get("defensive", 0.2))
        u = u0.copy()
        from_q = pick >= alpha
        for k, n in enumerate(names):
            if n in self.params.get("proposal", {}):
                p = self.params["proposal"][n]
                u[from_q, k] = beta.ppf(u0[from_q, k], p["a"], p["b"])
        return np.clip(u, 0.0, np.nextafter(1.0, 0.0))


def parse_design(spec: Any, random_names: tuple[str, ...], has_grid: bool) -> Design:
    """Parse ``[space] design``; ValueError names the key and the allowed values.

    Args:
      spec: None (random), a kind name, or a table ``{kind = ..., <options>}``.
      random_names: the space's names drawn from distributions (uniform, normal, choice ...).
      has_grid: whether the space has grid names (only the random design combines with them).
    """
    if spec is None:
        return Design()
    if isinstance(spec, str):
        spec = {"kind": spec}
    if not isinstance(spec, Mapping):
        raise ValueError(
            f"space.design = {spec!r} must be a name or a table: allowed {', '.join(DESIGNS)}"
        )
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in DESIGNS:
        raise ValueError(f"space.design.kind = {kind!r} is unknown: allowed {', '.join(DESIGNS)}")
    for k in spec:
        if k not in _KEYS[kind]:
            allowed = ", ".join(sorted(_KEYS[kind] | {"kind"}))
            raise ValueError(f"space.design.{k} is unknown for kind {kind!r}: allowed {allowed}")
    if kind != "random" and has_grid:
        raise ValueError(
            f"space.design = {kind!r} cannot be combined with grid names: use a uniform or "
            "choice distribution, or design = 'random'"
        )
    params: dict[str, Any] = {}
    if "scramble" in spec:
        params["scramble"] = check_bool("space.design.scramble", spec["scramble"])
    if "strength" in spec:
        params["strength"] = check_int("space.design.strength", spec["strength"], 1, 2)
    if kind == "saltelli" and not random_names:
        raise ValueError("space.design = 'saltelli' needs at least one distributed name")
    if kind == "importance":
        params.update(_parse_importance(spec, random_names))
    return Design(kind, params)


def _parse_importance(spec: dict[str, Any], random_names: tuple[str, ...]) -> dict[str, Any]:
    alpha = check_float("space.design.defensive", spec.get("defensive", 0.2), 0, 1, lo_open=True)
    prop = spec.get("proposal")
    if not isinstance(prop, Mapping) or not prop:
        raise ValueError(
            "space.design.proposal must be a table name = {a, b} (Beta parameters on the unit "
            "interval) for at least one name"
        )
    out: dict[str, dict[str, float]] = {}
    for n, ab in prop.items():
        if n not in random_names:
            raise ValueError(
                f"space.design.proposal: {n!r} is not a distributed name of the space: allowed "
                f"{', '.join(random_names)}"
            )
        if not isinstance(ab, Mapping) or set(ab) != {"a", "b"}:
            raise ValueError(f"space.design.proposal.{n} must be a table {{a, b}}")
        out[str(n)] = {
            k: check_float(f"space.design.proposal.{n}.{k}", ab[k], 0, 1e4, lo_open=True)
            for k in ("a", "b")
        }
    return {"defensive": alpha, "proposal": out}


def check_size(design: Design, n: int, d: int) -> None:
    """Refuse a sweep size that the design cannot fill (Saltelli: whole blocks of d + 2)."""
    if design.kind == "saltelli" and n % (d + 2):
        lo = (n // (d + 2)) * (d + 2)
        raise ValueError(
            f"config.n = {n} must be a multiple of d + 2 = {d + 2} for space.design = 'saltelli' "
            f"({d} distributed names): e.g. n = {max(lo, d + 2)} or {lo + d + 2}"
        )


def _engine(kind: str, seed: int, d: int, scramble: bool) -> Any:
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    if kind == "sobol":
        return qmc.Sobol(d, scramble=scramble, rng=rng)
    return qmc.Halton(d, scramble=scramble, rng=rng)


def _sequence(kind: str, seed: int, d: int, scramble: bool, idx: np.ndarray) -> np.ndarray:
    """Points idx of a (scrambled) Sobol' or Halton sequence: fast-forwarded runs of indices."""
    out = np.empty((len(idx), d))
    if not len(idx):
        return out
    order = np.argsort(idx, kind="stable")
    s = idx[order]
    breaks = np.flatnonzero(np.diff(s) > _RUN_GAP) + 1
    for run in np.split(np.arange(len(s)), breaks):
        lo, hi = int(s[run[0]]), int(s[run[-1]])
        eng = _engine(kind, seed, d, scramble)
        if lo:
            eng.fast_forward(lo)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Sobol' balance wants powers of two: not our n
            pts = eng.random(hi - lo + 1)
        out[order[run]] = pts[s[run] - lo]
    return out


@functools.lru_cache(maxsize=4)
def _lhs(seed: int, d: int, n: int, scramble: bool, strength: int) -> np.ndarray:
    from scipy.stats import qmc

    if strength == 2:
        p = math.isqrt(n)
        if p * p != n or d > p + 1:
            raise ValueError(
                f"space.design.strength = 2 needs n = p^2 for a prime p with d <= p + 1; got "
                f"n = {n}, d = {d}"
            )
    rng = np.random.default_rng(seed)
    eng = qmc.LatinHypercube(d, scramble=scramble, strength=strength, rng=rng)
    pts = eng.random(n)
    pts.setflags(write=False)
    return pts
