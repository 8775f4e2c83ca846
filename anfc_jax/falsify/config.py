"""Falsification configs: a TOML file (or a dict), validated before anything is traced.

The common keys are a sweep's, validated by `anfc_jax.sweep.config.load_config` (so they mean
the same and fail the same way); ``[space]`` is read as a box (`anfc_jax.falsify.box`)::

    name = "falsify_working"       # free text [the file's stem]
    description = "..."            # free text [""]
    controller = "anfc"            # or "ctm"
    gains = "working"              # a preset (anfc: working, paper; ctm: default) or a gains
                                   #   file (JSON/TOML, relative to the config file, then to
                                   #   the cwd)
    duration = 3.0                 # horizon, s [3.0]
    dt = 1e-3                      # s [1e-3]
    integrator = "semi_implicit_euler"   # or "rk4"
    dtype = "float32"              # or "float64" (needs jax_enable_x64)
    transient = 0.5                # start of the metrics window, s [0.5]
    tile = 64                      # rows per device per vectorised call [64]
    [success]                      # the spec: not diverged and metric < bound for each
    rms_force_error = 1.0          #   N
    rms_position_error = 0.01      #   m
    [space]                        # the box: each entry's low/high (see anfc_jax.sweep.space)
    [falsify]
    methods = ["portfolio"]        # or one name; any registered method (the package's are in
                                   #   anfc_jax.falsify.methods) [["portfolio"]]
    budget = 300                   # simulation-equivalents per trial (forward rollout = 1)
    trials = 10                    # seeded trials per method
    seed = 0                       # trial t of method m draws from
                                   #   SeedSequence([seed, t, seed id of m])
    noise_seed = 0                 # the sensor-noise key PRNGKey(noise_seed), shared by all
    objective = "log_margin"       # or "margin" (see anfc_jax.falsify.objective)
    cap = 1000.0                   # clip of the normalised metrics
    grad_cost = 5.0                # simulation-equivalents of one value-and-grad (measured)
    grad_mode = "forward"          # "forward" (jacfwd) or "reverse" gradients
    remat = "none"                 # reverse mode: "none", "step" or "segment"
    batch_trials = 10              # trials run in lockstep in one call (the resume unit)
    screen = 32                    # gradient, hybrid: size of the quasi-random screen
    starts = 4                     # gradient: ascent chains from the best screen points
    learning_rate = 0.05           # gradient: Adam step in unit-cube coordinates
    popsize = 16                   # cmaes, hybrid: candidates per generation
    sigma = 0.3                    # cmaes: initial step size (unit cube)
    hybrid_sigma = 0.1             # hybrid: CMA-ES step size around the screen's best point
    vertices = 64                  # vertex, portfolio: at most this many box corners first
    restart_steps = 10             # multistart: Adam steps per chain before a fresh screen
    elite = 0.2                    # cem: fraction of each generation that updates the law
    subset_n = 100                 # subset: samples per level
    subset_p0 = 0.1                # subset: conditional probability of each level
    pool = 1024                    # surrogate, portfolio: candidate points per acquisition
    kappa = 2.0                    # surrogate, portfolio: exploration weight of the acquisition
    cma = "numpy"                  # ipop, bipop, portfolio: CMA-ES of anfc_jax.falsify.methods
                                   #   .cmaes, or "pycma" (the optional cma package)
    nominal = { mass_factor = 1.0 }  # the nominal plant (margin; default: Scenario()'s values)
    [falsify.cmaes]                # one method's own settings, over the keys above for it alone
    sigma = 0.2                    #   (the fields of its settings class, anfc_jax.falsify.methods)
    [margin]                       # `anfc falsify --margin` / robustness_margin
    method = "cmaes"               # the search run at each alpha
    budget = 200                   # per alpha
    alpha_max = 2.0                # the largest scale tried
    iterations = 6                 # bisection steps

The keys from ``screen`` to ``cma`` are those several methods read
(`anfc_jax.falsify.registry.SHARED`); each method's settings are checked whether it is listed or
not, as is an estimate of its memory when it is (``pool`` of surrogate and portfolio: refused
above `anfc_jax.falsify.registry.memory_limit`, half the machine's memory).

`--set KEY=VALUE` overrides work as for sweeps (`anfc_jax.experiment.apply_overrides`):
``falsify.budget=100``, ``space.surface.stiffness.high=5000``, ``falsify.cmaes.sigma=0.2``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from anfc_jax.experiment import (
    apply_overrides,
    default_preset,
    read_source,
    resolve_controller,
    resolve_gains,
)
from anfc_jax.falsify import registry
from anfc_jax.falsify.box import Box, box_from_space
from anfc_jax.falsify.methods import DEFAULT_METHODS
from anfc_jax.falsify.objective import OBJECTIVES, Spec
from anfc_jax.falsify.search import SearchSettings
from anfc_jax.gains_io import gains_to_dict
from anfc_jax.loop import REMATS
from anfc_jax.scenario import Scenario
from anfc_jax.sweep.config import SweepConfig
from anfc_jax.sweep.config import load_config as load_sweep_config
from anfc_jax.validate import check_choice, check_float, check_int, check_table

GRAD_MODES = ("forward", "reverse")
_COMMON = ("name", "description", "duration", "dt", "integrator", "dtype", "transient", "tile")
_TOP = (*_COMMON, "controller", "gains", "success", "space", "falsify", "margin")
# The [falsify] keys of the search as a whole; the methods' keys are registry.SHARED.
SEARCH_DEFAULTS: dict[str, Any] = {
    "methods": list(DEFAULT_METHODS),
    "budget": 300,
    "trials": 10,
    "seed": 0,
    "noise_seed": 0,
    "objective": "log_margin",
    "cap": 1000.0,
    "grad_cost": 5.0,
    "grad_mode": "forward",
    "remat": "none",
    "batch_trials": 10,
}
FALSIFY_DEFAULTS: dict[str, Any] = {
    **SEARCH_DEFAULTS,
    **{k: v.default for k, v in registry.SHARED.items()},
    "nominal": {},
}
MARGIN_DEFAULTS: dict[str, Any] = {
    "method": "cmaes",
    "budget": 200,
    "alpha_max": 2.0,
    "iterations": 6,
}


@dataclasses.dataclass(frozen=True)
class MarginSettings:
    """The ``[margin]`` table: the search at each alpha, the bracket and the bisection steps."""

    method: str
    budget: int
    alpha_max: float
    iterations: int


@dataclasses.dataclass(frozen=True)
class FalsifyConfig:
    """A validated falsification config; `canonical` is what gets hashed."""

    name: str
    controller: str
    gains: Any
    gains_label: str
    sweep: SweepConfig
    box: Box
    base: Scenario
    spec: Spec
    search: SearchSettings
    margin: MarginSettings
    overrides: tuple[str, ...]
    canonical: dict[str, Any]

    @property
    def hash(self) -> str:
        """sha256 of the canonical config (gains included by value)."""
        text = json.dumps(self.canonical, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def n_steps(self) -> int:
        """Steps per rollout: floor(duration / dt)."""
        return self.sweep.n_steps

    @property
    def jax_dtype(self) -> Any:
        """The float type of the rollouts (`dtype` as a JAX type)."""
        return self.sweep.jax_dtype

    @property
    def noise_key(self) -> np.ndarray:
        """The (2,) uint32 sensor-noise key every evaluation shares: PRNGKey(noise_seed)."""
        return np.asarray(jax.random.PRNGKey(self.search.noise_seed), np.uint32)


def _method_tables(f: Mapping[str, Any], where: str) -> dict[str, Mapping[str, Any]]:
    """The methods' own tables in a [falsify] table (keys naming a registered method)."""
    names = registry.names()
    tables = {}
    for k, v in f.items():
        if k in FALSIFY_DEFAULTS:
            continue
        if k not in names:
            raise ValueError(
                f"{where}.{k} is unknown: allowed {', '.join(FALSIFY_DEFAULTS)}, or a method's "
                f"own table ({', '.join(names)})"
            )
        if not isinstance(v, Mapping):
            raise ValueError(f"{where}.{k} = {v!r} must be a table of the method's settings")
        tables[k] = v
    return tables


def search_settings(f: Mapping[str, Any], where: str = "config.falsify") -> SearchSettings:
    """Validate a ``[falsify]`` table (defaults filled in; ``nominal`` is not read here): the
    search's keys, the shared method keys and every registered method's settings.

    Raises:
      ValueError: naming the key, for an unknown key or method, or a value out of range.
    """
    if not isinstance(f, Mapping):
        raise ValueError(f"{where} = {f!r} must be a table: allowed keys "
                         f"{', '.join(FALSIFY_DEFAULTS)}")  # fmt: skip
    tables = _method_tables(f, where)
    f = {**FALSIFY_DEFAULTS, **{k: v for k, v in f.items() if k not in tables}}
    methods = f["methods"]
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise ValueError(f"{where}.methods must be a method name or a non-empty list")
    for m in methods:
        check_choice(f"{where}.methods", m, registry.names())
    if len(set(methods)) != len(methods):
        raise ValueError(f"{where}.methods: a method is listed twice")
    shared = {k: spec.check(f"{where}.{k}", f[k]) for k, spec in registry.SHARED.items()}
    per_method = tuple(
        (n, registry.parse_settings(registry.get(n), shared, tables.get(n), where))
        for n in registry.names()
    )
    return SearchSettings(
        methods=tuple(methods),
        budget=check_int(f"{where}.budget", f["budget"], 1, 10**8),
        trials=check_int(f"{where}.trials", f["trials"], 1, 10**6),
        seed=check_int(f"{where}.seed", f["seed"], 0, 2**31),
        noise_seed=check_int(f"{where}.noise_seed", f["noise_seed"], 0, 2**31),
        objective=check_choice(f"{where}.objective", f["objective"], OBJECTIVES),
        cap=check_float(f"{where}.cap", f["cap"], 1.0, 1e12, lo_open=True),
        grad_cost=check_float(f"{where}.grad_cost", f["grad_cost"], 0.0, 1e6, lo_open=True),
        grad_mode=check_choice(f"{where}.grad_mode", f["grad_mode"], GRAD_MODES),
        remat=check_choice(f"{where}.remat", f["remat"], REMATS),
        batch_trials=check_int(f"{where}.batch_trials", f["batch_trials"], 1, 10**6),
        shared=tuple(shared.items()),
        per_method=per_method,
    )


def canonical_search(s: SearchSettings, f: Mapping[str, Any], margin_method: str
                     ) -> dict[str, Any]:  # fmt: skip
    """What of the settings a config's hash covers: the search's keys, every shared key, and
    the settings of each method it runs (listed, or the margin's) that were given its own table
    or has settings beyond the shared keys."""
    out: dict[str, Any] = {k: getattr(s, k) for k in SEARCH_DEFAULTS}
    out["methods"] = list(s.methods)
    out.update(dict(s.shared))
    tables = _method_tables(f, "config.falsify")
    for n in dict.fromkeys((*s.methods, margin_method)):
        own = [sh is None for _, _, sh in registry.fields(registry.get(n).settings)]
        if n in tables or any(own):
            out[n] = dataclasses.asdict(s.of(n))
    return out


def check_memory(s: SearchSettings, runs: Iterable[tuple[str, int]], dim: int) -> None:
    """Refuse a method whose memory estimate at its budget (`runs`: (method, budget) pairs)
    exceeds `anfc_jax.falsify.registry.memory_limit`, with the figures."""
    limit = registry.memory_limit()
    for name, budget in runs:
        m = registry.get(name)
        if m.memory is None:
            continue
        need, what = m.memory(s.of(name), budget, dim)
        if need > limit:
            raise ValueError(
                f"config.falsify: method {name} would need about {need / 1e9:.3g} GB for {what} "
                f"in {dim} dimensions, over the limit of {limit / 1e9:.3g} GB (half this "
                "machine's memory): lower falsify.pool or the budget"
            )


def load_config(
    source: str | Path | Mapping[str, Any], overrides: Iterable[str] = ()
) -> FalsifyConfig:
    """Read, override and validate a falsification config.

    Args:
      source: a TOML path, or the config as a dict (gains paths relative to the cwd).
      overrides: ``KEY=VALUE`` strings (as for sweeps), recorded in the manifest.

    Raises:
      ValueError: naming the key, for any unknown key or out-of-range value.
    """
    overrides = tuple(overrides)
    raw, root, stem = read_source(source, "falsify")
    raw = apply_overrides(raw, overrides)
    check_table("config", raw, dict.fromkeys(_TOP))
    controller = resolve_controller("config.controller", raw.get("controller", "anfc"))
    gains_label = raw.get("gains", default_preset(controller))
    gains, gains_file = resolve_gains("config.gains", controller, gains_label, root)
    sweep_raw: dict[str, Any] = {k: raw[k] for k in _COMMON if k in raw}
    sweep_raw.setdefault("name", stem)
    sweep_raw.setdefault("duration", 3.0)
    sweep_raw.setdefault("transient", 0.5)
    sweep_raw.setdefault("tile", 64)
    ctrl: dict[str, Any] = {"controller": controller}
    if gains_file is not None:
        ctrl["gains"] = gains_file
    sweep_raw.update(n=1, report=False, controllers={controller: ctrl}, space=raw.get("space", {}))
    if "success" in raw:
        sweep_raw["success"] = raw["success"]
    sweep = load_sweep_config(sweep_raw)

    f_raw = raw.get("falsify", {})
    search = search_settings(f_raw)
    nominal = f_raw.get("nominal", {})
    if not isinstance(nominal, Mapping):
        raise ValueError("config.falsify.nominal must be a table of field = value")
    box, base = box_from_space(sweep.space, nominal)
    m = check_table("config.margin", raw.get("margin", {}), MARGIN_DEFAULTS)
    margin = MarginSettings(
        method=check_choice("config.margin.method", m["method"], registry.names()),
        budget=check_int("config.margin.budget", m["budget"], 1, 10**8),
        alpha_max=check_float("config.margin.alpha_max", m["alpha_max"], 0.0, 1e3, lo_open=True),
        iterations=check_int("config.margin.iterations", m["iterations"], 1, 60),
    )
    check_memory(
        search,
        [(n, search.budget) for n in search.methods] + [(margin.method, margin.budget)],
        box.dim,
    )
    spec = Spec(
        bounds=tuple(sweep.success.items()),
        objective=search.objective,
        cap=search.cap,
        horizon=sweep.n_steps * sweep.dt,
    )
    canonical = {
        "name": sweep.name,
        "controller": controller,
        "gains_label": gains_label,
        "gains": gains_to_dict(gains),
        "sweep": {k: sweep.canonical[k] for k in (*_COMMON, "success", "space")},
        "box": box.to_dict(),
        "falsify": canonical_search(search, f_raw, margin.method),
        "margin": dataclasses.asdict(margin),
    }
    return FalsifyConfig(
        name=sweep.name,
        controller=controller,
        gains=gains,
        gains_label=gains_label,
        sweep=sweep,
        box=box,
        base=base,
        spec=spec,
        search=search,
        margin=margin,
        overrides=overrides,
        canonical=canonical,
    )
