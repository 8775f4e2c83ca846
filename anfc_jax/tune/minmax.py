"""Min-max tuning (``loss.objective = "worst_case"``): a pool of adversarial plants, refreshed by
a worst-case search at the current gains, trained on together with the random batch.

Counterexample-guided, as in the falsification literature: every ``[minmax].every`` optimiser
steps (from step 0) a short search of the tuning box (`anfc_jax.falsify`: the config's
``[space]`` read as a `Box`, the stage's horizon, change times scaled as the training batch's,
the exact model at the *current* gains, one `Evaluator` call per round) minimises the spec margin
rho (log_margin, the sweep spec ``rms_force_error < force_bound``, ``rms_position_error <
position_bound``, no divergence) on ``budget`` simulation-equivalents; its ``add`` lowest-rho
plants (greedily, at least ``min_distance`` apart in the unit cube, L-inf) join the pool. The
pool holds at most ``pool`` plants; when full, the *oldest* are dropped (first in, first out),
so the pool follows the current gains and a plant that still fails is found again by a later
search. The outer step is the batch loss (`anfc_jax.tune.loss`: mean, or CVaR at the
[loss] table's cvar_alpha) over the union of the training batch and the pool, in one compiled
call of fixed size (train + pool slots; the empty slots masked out).

Search round r uses trial index r of ``method`` with ``seed`` (`anfc_jax.falsify.search.
trial_rng`), and the pool is stored in the checkpoint in unit-cube coordinates (the stage's box
maps it to plants), so a resumed run repeats the uninterrupted one. The sensor-noise key of
every pool plant is PRNGKey(seed), the key its search used (common random numbers).

A diverged plant costs the loss its constant penalty with zero gradient (`anfc_jax.tune.loss`):
pool plants that still diverge steer the step only through the CVaR's choice of the worst
rows, not through their own gradient.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.falsify.box import Box, box_from_space
from anfc_jax.falsify.config import search_settings
from anfc_jax.falsify.evaluate import Evaluator
from anfc_jax.falsify.methods import METHODS
from anfc_jax.falsify.objective import Spec
from anfc_jax.falsify.search import SearchSettings, run_trials
from anfc_jax.scenario import Scenario
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.validate import check_float, check_int

MINMAX_DEFAULTS: dict[str, Any] = {
    "every": 5,
    "budget": 64,
    "add": 2,
    "pool": 8,
    "method": "hybrid",
    "seed": 0,
    "screen": 16,
    "starts": 2,
    "popsize": 8,
    "grad_cost": 6.0,
    "tile": 16,
    "min_distance": 0.05,
    "force_bound": 1.0,
    "position_bound": 0.01,
}


@dataclasses.dataclass(frozen=True)
class MinmaxSpec:
    """The validated ``[minmax]`` table.

    Attributes:
      every: optimiser steps between searches (a search at every multiple, from step 0).
      budget: simulation-equivalents per search. add: plants added to the pool per search.
      pool: the pool's capacity (oldest dropped). method: a `anfc_jax.falsify` method.
      seed: the searches' seed and the pool's noise key. screen, starts, popsize, grad_cost:
        the method's settings (as in a falsify config's ``[falsify]``). tile: rows per
        vectorised call of the search. min_distance: the least L-inf distance between the
        plants one search adds (unit cube). force_bound (N), position_bound (m): the spec.
    """

    every: int
    budget: int
    add: int
    pool: int
    method: str
    seed: int
    screen: int
    starts: int
    popsize: int
    grad_cost: float
    tile: int
    min_distance: float
    force_bound: float
    position_bound: float
    box: Box
    base: Scenario = dataclasses.field(compare=False)

    def search_settings(self) -> SearchSettings:
        """The falsify settings of one search (one trial)."""
        return search_settings({
            "methods": [self.method], "budget": self.budget, "trials": 1, "seed": self.seed,
            "noise_seed": self.seed, "grad_cost": self.grad_cost, "remat": "segment",
            "batch_trials": 1, "screen": self.screen, "starts": self.starts,
            "popsize": self.popsize,
        }, where="minmax")  # fmt: skip


def _int(key: str, v: Any, lo: int, hi: int) -> int:
    return check_int(f"minmax.{key}", v, lo, hi)


def _float(key: str, v: Any, lo: float, hi: float, *, lo_closed: bool = False) -> float:
    return check_float(f"minmax.{key}", v, lo, hi, lo_open=not lo_closed)


def minmax_spec(raw: Mapping[str, Any], plants: ParameterSpace) -> MinmaxSpec:
    """Validate the ``[minmax]`` table (defaults filled in) against the tuning ``[space]``."""
    unknown = set(raw) - set(MINMAX_DEFAULTS)
    if unknown:
        raise ValueError(
            f"minmax.{sorted(unknown)[0]} is unknown: allowed {', '.join(MINMAX_DEFAULTS)}"
        )
    r = {**MINMAX_DEFAULTS, **raw}
    if r["method"] not in METHODS:
        raise ValueError(
            f"minmax.method = {r['method']!r} is unknown: allowed {', '.join(METHODS)}"
        )
    pool = _int("pool", r["pool"], 1, 4096)
    screen = _int("screen", r["screen"], 1, 10**6)
    starts = _int("starts", r["starts"], 1, 10**4)
    if starts > screen:
        raise ValueError(f"minmax.starts = {starts} must not exceed minmax.screen = {screen}")
    box, base = box_from_space(plants, where="tune")
    return MinmaxSpec(
        every=_int("every", r["every"], 1, 10**7),
        budget=_int("budget", r["budget"], 1, 10**7),
        add=_int("add", r["add"], 1, pool),
        pool=pool,
        method=r["method"],
        seed=_int("seed", r["seed"], 0, 2**31),
        screen=screen,
        starts=starts,
        popsize=_int("popsize", r["popsize"], 2, 10**4),
        grad_cost=_float("grad_cost", r["grad_cost"], 0.0, 1e6),
        tile=_int("tile", r["tile"], 1, 4096),
        min_distance=_float("min_distance", r["min_distance"], 0.0, 1.0, lo_closed=True),
        force_bound=_float("force_bound", r["force_bound"], 0.0, 1e9),
        position_bound=_float("position_bound", r["position_bound"], 0.0, 1e9),
        box=box,
        base=base,
    )


def stage_box(cfg: Any, duration: float) -> Box:
    """The search box at a stage's horizon: change times scaled as the training batch's."""
    box = cfg.minmax.box
    if not cfg["batch"]["scale_change_time"] or "change_time" not in box.names:
        return box
    f = duration / max(cfg["evaluate"]["durations"])
    j = box.names.index("change_time")
    low, high, nom = list(box.low), list(box.high), list(box.nominal)
    low[j], high[j], nom[j] = low[j] * f, high[j] * f, nom[j] * f
    return dataclasses.replace(box, low=tuple(low), high=tuple(high), nominal=tuple(nom))


def noise_key(mm: MinmaxSpec) -> np.ndarray:
    """(2,) uint32: the noise key of every search evaluation and pool plant."""
    return np.asarray(jax.random.PRNGKey(mm.seed), np.uint32)


def search(
    cfg: Any, gains: Any, box: Box, *, n_steps: int, transient: float, round_index: int
) -> tuple[np.ndarray, np.ndarray]:
    """One worst-case search at `gains` (exact model); returns (u (add', d), rho (add',)) of the
    plants to add, worst first (at most ``add``, fewer if the search found fewer distinct)."""
    mm: MinmaxSpec = cfg.minmax
    dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32
    spec = Spec(
        bounds=(("rms_force_error", mm.force_bound), ("rms_position_error", mm.position_bound)),
        horizon=n_steps * cfg["dt"],
    )
    ev = Evaluator(
        box, mm.base, spec, cfg["controller"], gains, noise_key(mm), dt=cfg["dt"],
        transient=transient, n_steps=n_steps, integrator=cfg["integrator"],
        noisy=cfg.plants.may_be_noisy, dtype=dtype, tile=mm.tile, remat="segment",
        grad_mode="forward",
    )  # fmt: skip
    (log,) = run_trials(ev, mm.method, [round_index], mm.search_settings(), mm.budget)
    u = np.concatenate(log.u)
    rho = np.concatenate(log.rho)
    keep: list[int] = []
    for i in np.argsort(rho, kind="stable"):
        if all(np.max(np.abs(u[i] - u[j])) >= mm.min_distance for j in keep):
            keep.append(int(i))
        if len(keep) == mm.add:
            break
    return u[keep], rho[keep]


def push(pool: np.ndarray, new: np.ndarray, capacity: int) -> np.ndarray:
    """The pool (n, d) with `new` appended and the oldest dropped beyond `capacity`."""
    return np.concatenate([pool, new])[-capacity:]


def pool_batch(cfg: Any, pool: np.ndarray, box: Box, train: Any) -> tuple[Scenario, Any, Any]:
    """The union batch: training scenarios + ``pool`` slots (stacked Scenario, (B + P, 2) keys,
    (B + P,) valid mask); empty slots repeat the first training plant and are masked out."""
    mm: MinmaxSpec = cfg.minmax
    n = len(pool)
    dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32
    fixed = {k: np.asarray([d.params["value"]]) for k, d in cfg.plants.dists.items()
             if d.kind == "fixed"}  # fmt: skip
    b = int(np.shape(train.keys)[0])
    if n:
        vals = box.values(pool)
        sc = cfg.plants.build({**{k: np.repeat(v, n) for k, v in fixed.items()}, **vals}, n)
        sc = cast_floats(sc, dtype)
        pad = mm.pool - n
        pool_sc = jax.tree_util.tree_map(
            lambda p, t: jnp.concatenate([jnp.asarray(p, t.dtype), jnp.repeat(t[:1], pad, 0)]),
            sc, train.scenarios,
        )  # fmt: skip
    else:
        pool_sc = jax.tree_util.tree_map(lambda t: jnp.repeat(t[:1], mm.pool, 0), train.scenarios)
    union = jax.tree_util.tree_map(
        lambda t, p: jnp.concatenate([t, p.astype(t.dtype)]), train.scenarios, pool_sc
    )
    keys = jnp.concatenate(
        [train.keys, jnp.broadcast_to(jnp.asarray(noise_key(mm)), (mm.pool, 2))]
    ).astype(jnp.uint32)
    valid = jnp.asarray(np.arange(b + mm.pool) < b + n)
    return union, keys, valid
