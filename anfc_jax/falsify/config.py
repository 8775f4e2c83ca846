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
    methods = ["portfolio"]        # or one name; any of ALL_METHODS (anfc_jax.falsify.methods,
                                   #   anfc_jax.falsify.rare) [["portfolio"]]
    budget = 300                   # simulation-equivalents per trial (forward rollout = 1)
    trials = 10                    # seeded trials per method
    seed = 0                       # trial t of method m draws from SeedSequence([seed, t, m])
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
    cma = "numpy"                  # ipop, bipop, portfolio: CMA-ES of anfc_jax.falsify.methods,
                                   #   or "pycma" (the optional cma package)
    nominal = { mass_factor = 1.0 }  # the nominal plant (margin; default: Scenario()'s values)
    [margin]                       # `anfc falsify --margin` / robustness_margin
    method = "cmaes"               # the search run at each alpha
    budget = 200                   # per alpha
    alpha_max = 2.0                # the largest scale tried
    iterations = 6                 # bisection steps

`--set KEY=VALUE` overrides work as for sweeps (`anfc_jax.experiment.apply_overrides`):
``falsify.budget=100``, ``space.surface.stiffness.high=5000``.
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
from anfc_jax.falsify.box import Box, box_from_space
from anfc_jax.falsify.objective import OBJECTIVES, Spec
from anfc_jax.gains_io import gains_to_dict
from anfc_jax.scenario import Scenario
from anfc_jax.sim import REMATS
from anfc_jax.sweep.config import SweepConfig
from anfc_jax.sweep.config import load_config as load_sweep_config
from anfc_jax.validate import check_choice, check_float, check_int, check_table

# The first methods, in their seed order (a method's index in ALL_METHODS is part of its seed,
# so new methods go at the end).
METHODS = ("random", "sobol", "cmaes", "gradient", "hybrid")
# The methods for rare and deceptive failures (anfc_jax.falsify.rare).
RARE_METHODS = ("vertex", "ipop", "bipop", "multistart", "cem", "subset", "surrogate", "portfolio")
ALL_METHODS = METHODS + RARE_METHODS
DEFAULT_METHODS = ("portfolio",)
GRAD_MODES = ("forward", "reverse")
_COMMON = ("name", "description", "duration", "dt", "integrator", "dtype", "transient", "tile")
_TOP = (*_COMMON, "controller", "gains", "success", "space", "falsify", "margin")
FALSIFY_DEFAULTS: dict[str, Any] = {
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
    "screen": 32,
    "starts": 4,
    "learning_rate": 0.05,
    "popsize": 16,
    "sigma": 0.3,
    "hybrid_sigma": 0.1,
    "vertices": 64,
    "restart_steps": 10,
    "elite": 0.2,
    "subset_n": 100,
    "subset_p0": 0.1,
    "pool": 1024,
    "kappa": 2.0,
    "cma": "numpy",
    "nominal": {},
}
MARGIN_DEFAULTS: dict[str, Any] = {
    "method": "cmaes",
    "budget": 200,
    "alpha_max": 2.0,
    "iterations": 6,
}


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """The ``[falsify]`` table, validated (see module docstring for units and meaning)."""

    methods: tuple[str, ...]
    budget: int
    trials: int
    seed: int
    noise_seed: int
    objective: str
    cap: float
    grad_cost: float
    grad_mode: str
    remat: str
    batch_trials: int
    screen: int
    starts: int
    learning_rate: float
    popsize: int
    sigma: float
    hybrid_sigma: float
    vertices: int = 64
    restart_steps: int = 10
    elite: float = 0.2
    subset_n: int = 100
    subset_p0: float = 0.1
    pool: int = 1024
    kappa: float = 2.0
    cma: str = "numpy"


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


def _search(f: dict[str, Any]) -> SearchSettings:
    methods = f["methods"]
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise ValueError("config.falsify.methods must be a method name or a non-empty list")
    for m in methods:
        check_choice("config.falsify.methods", m, ALL_METHODS)
    if len(set(methods)) != len(methods):
        raise ValueError("config.falsify.methods: a method is listed twice")
    s = SearchSettings(
        methods=tuple(methods),
        budget=check_int("config.falsify.budget", f["budget"], 1, 10**8),
        trials=check_int("config.falsify.trials", f["trials"], 1, 10**6),
        seed=check_int("config.falsify.seed", f["seed"], 0, 2**31),
        noise_seed=check_int("config.falsify.noise_seed", f["noise_seed"], 0, 2**31),
        objective=check_choice("config.falsify.objective", f["objective"], OBJECTIVES),
        cap=check_float("config.falsify.cap", f["cap"], 1.0, 1e12, lo_open=True),
        grad_cost=check_float("config.falsify.grad_cost", f["grad_cost"], 0.0, 1e6, lo_open=True),
        grad_mode=check_choice("config.falsify.grad_mode", f["grad_mode"], GRAD_MODES),
        remat=check_choice("config.falsify.remat", f["remat"], REMATS),
        batch_trials=check_int("config.falsify.batch_trials", f["batch_trials"], 1, 10**6),
        screen=check_int("config.falsify.screen", f["screen"], 1, 10**8),
        starts=check_int("config.falsify.starts", f["starts"], 1, 10**6),
        learning_rate=check_float(
            "config.falsify.learning_rate", f["learning_rate"], 0.0, 1.0, lo_open=True
        ),
        popsize=check_int("config.falsify.popsize", f["popsize"], 2, 10**6),
        sigma=check_float("config.falsify.sigma", f["sigma"], 0.0, 1.0, lo_open=True),
        hybrid_sigma=check_float(
            "config.falsify.hybrid_sigma", f["hybrid_sigma"], 0.0, 1.0, lo_open=True
        ),
        vertices=check_int("config.falsify.vertices", f["vertices"], 0, 10**6),
        restart_steps=check_int("config.falsify.restart_steps", f["restart_steps"], 1, 10**6),
        elite=check_float("config.falsify.elite", f["elite"], 0.0, 1.0, lo_open=True),
        subset_n=check_int("config.falsify.subset_n", f["subset_n"], 10, 10**7),
        subset_p0=check_float(
            "config.falsify.subset_p0", f["subset_p0"], 0.0, 0.5, lo_open=True
        ),  # fmt: skip
        pool=check_int("config.falsify.pool", f["pool"], 1, 10**7),
        kappa=check_float("config.falsify.kappa", f["kappa"], 0.0, 1e6),
        cma=check_choice("config.falsify.cma", f["cma"], ("numpy", "pycma")),
    )
    chains, length = round(s.subset_n * s.subset_p0), round(1 / s.subset_p0)
    if chains < 1 or chains * length != s.subset_n:
        raise ValueError(
            f"config.falsify.subset_p0 = {s.subset_p0} must be 1 / an integer k that divides "
            f"falsify.subset_n = {s.subset_n} (subset_n / k chains of k states per level)"
        )
    if s.starts > s.screen:
        raise ValueError(
            f"config.falsify.starts = {s.starts} must not exceed falsify.screen = {s.screen} "
            "(the chains start from the best screen points)"
        )
    return s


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

    f = check_table("config.falsify", raw.get("falsify", {}), FALSIFY_DEFAULTS)
    search = _search(f)
    if not isinstance(f["nominal"], Mapping):
        raise ValueError("config.falsify.nominal must be a table of field = value")
    box, base = box_from_space(sweep.space, f["nominal"])
    m = check_table("config.margin", raw.get("margin", {}), MARGIN_DEFAULTS)
    margin = MarginSettings(
        method=check_choice("config.margin.method", m["method"], ALL_METHODS),
        budget=check_int("config.margin.budget", m["budget"], 1, 10**8),
        alpha_max=check_float("config.margin.alpha_max", m["alpha_max"], 0.0, 1e3, lo_open=True),
        iterations=check_int("config.margin.iterations", m["iterations"], 1, 60),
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
        "falsify": {**dataclasses.asdict(search), "methods": list(search.methods)},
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
