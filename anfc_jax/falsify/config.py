"""Falsification configs: a TOML file (or a dict), validated before anything is traced.

The common keys are a sweep's, validated by `anfc_jax.sweep.config.load_config` (so they mean
the same and fail the same way); ``[space]`` is read as a box (`anfc_jax.falsify.box`)::

    name = "falsify_working"       # free text [the file's stem]
    description = "..."            # free text [""]
    controller = "anfc"            # or "ctm"
    gains = "working"              # a preset (anfc: working, paper; ctm: default) or a gains
                                   #   file (JSON/TOML, relative to the config file)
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
    methods = ["random", "sobol", "cmaes", "gradient", "hybrid"]   # or one name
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
    nominal = { mass_factor = 1.0 }  # the nominal plant (margin; default: Scenario()'s values)
    [margin]                       # `anfc falsify --margin` / robustness_margin
    method = "cmaes"               # the search run at each alpha
    budget = 200                   # per alpha
    alpha_max = 2.0                # the largest scale tried
    iterations = 6                 # bisection steps

`--set KEY=VALUE` overrides work as for sweeps (``falsify.budget=100``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from anfc_jax.controllers import registry
from anfc_jax.falsify.box import Box, box_from_space
from anfc_jax.falsify.objective import OBJECTIVES, Spec
from anfc_jax.gains_io import gains_to_dict
from anfc_jax.scenario import Scenario
from anfc_jax.sim import REMATS
from anfc_jax.sweep.config import SweepConfig, apply_overrides, read_source
from anfc_jax.sweep.config import load_config as load_sweep_config

METHODS = ("random", "sobol", "cmaes", "gradient", "hybrid")
GRAD_MODES = ("forward", "reverse")
_COMMON = ("name", "description", "duration", "dt", "integrator", "dtype", "transient", "tile")
_TOP = (*_COMMON, "controller", "gains", "success", "space", "falsify", "margin")
FALSIFY_DEFAULTS: dict[str, Any] = {
    "methods": list(METHODS),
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


def _int(key: str, v: Any, lo: int, hi: int = 2**31) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"config.{key} = {v!r} must be an integer in [{lo}, {hi}]")
    return v


def _float(key: str, v: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    ok = ok and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        raise ValueError(
            f"config.{key} = {v!r} is out of range: allowed a number in "
            f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        )
    return float(v)


def _choice(key: str, v: Any, allowed: tuple[str, ...]) -> str:
    if v not in allowed:
        raise ValueError(f"config.{key} = {v!r} is unknown: allowed {', '.join(allowed)}")
    return v


def _table(key: str, v: Any, defaults: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise ValueError(f"config.{key} must be a table")
    for k in v:
        if k not in defaults:
            raise ValueError(f"config.{key}.{k} is unknown: allowed {', '.join(defaults)}")
    return {**copy.deepcopy(defaults), **v}


def _search(f: dict[str, Any]) -> SearchSettings:
    methods = f["methods"]
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise ValueError("config.falsify.methods must be a method name or a non-empty list")
    for m in methods:
        _choice("falsify.methods", m, METHODS)
    if len(set(methods)) != len(methods):
        raise ValueError("config.falsify.methods: a method is listed twice")
    s = SearchSettings(
        methods=tuple(methods),
        budget=_int("falsify.budget", f["budget"], 1, 10**8),
        trials=_int("falsify.trials", f["trials"], 1, 10**6),
        seed=_int("falsify.seed", f["seed"], 0),
        noise_seed=_int("falsify.noise_seed", f["noise_seed"], 0),
        objective=_choice("falsify.objective", f["objective"], OBJECTIVES),
        cap=_float("falsify.cap", f["cap"], 1.0, 1e12, lo_open=True),
        grad_cost=_float("falsify.grad_cost", f["grad_cost"], 0.0, 1e6, lo_open=True),
        grad_mode=_choice("falsify.grad_mode", f["grad_mode"], GRAD_MODES),
        remat=_choice("falsify.remat", f["remat"], REMATS),
        batch_trials=_int("falsify.batch_trials", f["batch_trials"], 1, 10**6),
        screen=_int("falsify.screen", f["screen"], 1, 10**8),
        starts=_int("falsify.starts", f["starts"], 1, 10**6),
        learning_rate=_float("falsify.learning_rate", f["learning_rate"], 0.0, 1.0, lo_open=True),
        popsize=_int("falsify.popsize", f["popsize"], 2, 10**6),
        sigma=_float("falsify.sigma", f["sigma"], 0.0, 1.0, lo_open=True),
        hybrid_sigma=_float("falsify.hybrid_sigma", f["hybrid_sigma"], 0.0, 1.0, lo_open=True),
    )
    if s.starts > s.screen:
        raise ValueError(
            f"config.falsify.starts = {s.starts} must not exceed falsify.screen = {s.screen} "
            "(the chains start from the best screen points)"
        )
    return s


def _gains(controller: str, label: Any, root: Path) -> tuple[Any, str | None]:
    """(gains, file path or None) of a preset name or a gains file."""
    if not isinstance(label, str):
        raise ValueError("config.gains must be a preset name or a gains file path")
    presets = registry.get(controller).presets
    if label in presets:
        return presets[label](), None
    p = Path(label) if Path(label).is_absolute() else root / label
    if not p.is_file():
        raise ValueError(
            f"config.gains = {label!r} is neither a preset of {controller!r} "
            f"({', '.join(presets)}) nor a file ({str(p)!r} does not exist)"
        )
    return None, str(p.resolve())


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
    for k in raw:
        if k not in _TOP:
            raise ValueError(f"config.{k} is unknown: allowed {', '.join(_TOP)}")
    controller = _choice("controller", raw.get("controller", "anfc"), registry.names())
    default_preset = registry.get(controller).default_preset
    gains, gains_file = _gains(controller, raw.get("gains", default_preset), root)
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
    if gains is None:
        gains = sweep.controllers[0].gains

    f = _table("falsify", raw.get("falsify", {}), FALSIFY_DEFAULTS)
    search = _search(f)
    if not isinstance(f["nominal"], Mapping):
        raise ValueError("config.falsify.nominal must be a table of field = value")
    box, base = box_from_space(sweep.space, f["nominal"])
    m = _table("margin", raw.get("margin", {}), MARGIN_DEFAULTS)
    margin = MarginSettings(
        method=_choice("margin.method", m["method"], METHODS),
        budget=_int("margin.budget", m["budget"], 1, 10**8),
        alpha_max=_float("margin.alpha_max", m["alpha_max"], 0.0, 1e3, lo_open=True),
        iterations=_int("margin.iterations", m["iterations"], 1, 60),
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
        "gains_label": raw.get("gains", default_preset),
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
        gains_label=str(raw.get("gains", default_preset)),
        sweep=sweep,
        box=box,
        base=base,
        spec=spec,
        search=search,
        margin=margin,
        overrides=overrides,
        canonical=canonical,
    )
