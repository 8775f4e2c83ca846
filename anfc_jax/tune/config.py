"""Tuning configs (`sweeps/tune_*.toml`): read, override with ``--set``, validate, hash.

Top-level keys: ``controller`` (a registered controller), ``start`` (a preset, e.g. "paper",
"working", "default", or a gains file: relative to the config file, then to the cwd), ``dt`` (s),
``integrator``, ``dtype``. Tables: ``[params]`` (see `anfc_jax.tune.params`), ``[space]`` (plant
variations, `anfc_jax.sweep.space.ParameterSpace`), ``[batch]``, ``[loss]`` (`LossSpec`),
``[grad]`` (`GradSpec`), ``[optimizer]``, ``[loop]``, ``[[stages]]`` (the horizon curriculum),
``[evaluate]`` and, with ``loss.objective = "worst_case"``, ``[minmax]``
(`anfc_jax.tune.minmax.MinmaxSpec`). Every key is checked before anything runs; an unknown key or a
value out of range raises ValueError naming it.
In ``[optimizer]``, ``clip_norm`` bounds the norm of each step's gradient
(`anfc_jax.tune.loop.clip_by_safe_global_norm`) and ``max_consecutive_errors`` is how many
steps in a row of one stage may be skipped (a non-finite gradient: the gains stay) before the
run stops with `anfc_jax.tune.loop.SkippedStepsError`.
``--set KEY=VALUE`` overrides work as for sweeps (`anfc_jax.experiment.apply_overrides`):
``stages.0.steps=5``, ``space.surface.stiffness.high=5000``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from anfc_jax.experiment import apply_overrides, read_source, resolve_controller, resolve_gains
from anfc_jax.plant import INTEGRATORS
from anfc_jax.sim import DTYPES
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.tune.loss import GradSpec, LossSpec
from anfc_jax.tune.minmax import MINMAX_DEFAULTS, MinmaxSpec, minmax_spec
from anfc_jax.tune.params import ParamSpace
from anfc_jax.validate import (
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_table,
    check_transient,
)

OPTIMIZERS = ("adam", "sgd")
SCHEDULES = ("constant", "cosine", "warmup_cosine")

DEFAULTS: dict[str, Any] = {
    "controller": "anfc",
    "start": "paper",
    "dt": 1e-3,
    "integrator": "semi_implicit_euler",
    "dtype": "float32",
    "params": {},
    "space": {},
    "batch": {
        "train": 64,
        "train_seed": 1,
        "validation": 32,
        "validation_seed": 2,
        "heldout": 128,
        "heldout_seed": 3,
        "scale_change_time": True,
    },
    "loss": {f.name: f.default for f in dataclasses.fields(LossSpec)},
    "grad": {f.name: f.default for f in dataclasses.fields(GradSpec)},
    "optimizer": {
        "name": "adam",
        "learning_rate": 0.05,
        "schedule": "constant",
        "warmup_steps": 0,
        "clip_norm": 1.0,
        "max_consecutive_errors": 5,
    },
    "loop": {"checkpoint_every": 10, "validate_every": 5, "patience": 4, "min_delta": 0.0},
    "stages": [],
    "evaluate": {"durations": [10.0], "transient": 2.0, "paper_cases": True, "seed": 0},
    "minmax": dict(MINMAX_DEFAULTS),
}
_STAGE_KEYS = {"duration": None, "steps": None, "transient": 0.0, "learning_rate": None}


@dataclasses.dataclass(frozen=True)
class Stage:
    """One curriculum stage: horizon (s), optimiser steps, metrics window start (s), rate."""

    duration: float
    steps: int
    transient: float = 0.0
    learning_rate: float | None = None


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tuning config; `raw` is the resolved dict (defaults and overrides applied)."""

    raw: dict[str, Any]
    start_gains: Any
    space: ParamSpace
    plants: ParameterSpace
    loss: LossSpec
    grad: GradSpec
    stages: tuple[Stage, ...]
    minmax: MinmaxSpec | None = None

    def __getitem__(self, key: str) -> Any:
        return self.raw[key]

    @property
    def hash(self) -> str:
        """sha256 of everything that shapes the training (all but ``[evaluate]``): a resumed run
        must have the same, and a finished run can be resumed to re-evaluate it differently."""
        train = {k: v for k, v in self.raw.items() if k != "evaluate"}
        # keys added with min-max tuning leave the hash of every earlier config unchanged
        if train["loss"].get("objective") is None:
            train["loss"] = {k: v for k, v in train["loss"].items() if k != "objective"}
        if train["loss"].get("divergence") == "mask":  # likewise the divergence surrogate's
            train["loss"] = {k: v for k, v in train["loss"].items() if k != "divergence"}
        if self.minmax is None:
            train.pop("minmax", None)
        text = json.dumps(train, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


def _num(
    where: str, v: Any, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False
) -> Any:
    if integer:
        return check_int(where, v, int(lo), int(hi))
    check_float(where, v, lo, hi, lo_open=lo_open)
    return v


def build_config(d: Mapping[str, Any], base_dir: Path = Path(".")) -> TuneConfig:
    """Validate a config dict (defaults filled in); raises ValueError naming the bad key.

    `base_dir` is where a relative ``start`` gains file is looked for first (then the cwd).
    """
    check_table("config", d, DEFAULTS)
    raw: dict[str, Any] = {}
    for k, v in DEFAULTS.items():
        raw[k] = (
            check_table(k, d.get(k, {}), v)
            if isinstance(v, dict) and k not in ("params", "space")
            else copy.deepcopy(d.get(k, v))
        )
    resolve_controller("controller", raw["controller"])
    check_choice("integrator", raw["integrator"], INTEGRATORS)
    check_choice("dtype", raw["dtype"], DTYPES)
    dt = _num("dt", raw["dt"], 0.0, 0.1, lo_open=True)
    start, _ = resolve_gains("start", raw["controller"], raw["start"], base_dir)
    space = ParamSpace.build(raw["params"], start)
    plants = ParameterSpace.from_dict(raw["space"])

    b = raw["batch"]
    for k in ("train", "validation", "heldout"):
        _num(f"batch.{k}", b[k], 1, 1e7, integer=True)
        _num(f"batch.{k}_seed", b[f"{k}_seed"], 0, 2**31, integer=True)
    check_bool("batch.scale_change_time", b["scale_change_time"])
    loss = LossSpec(**raw["loss"])
    grad = GradSpec(**raw["grad"])

    o = raw["optimizer"]
    check_choice("optimizer.name", o["name"], OPTIMIZERS)
    check_choice("optimizer.schedule", o["schedule"], SCHEDULES)
    _num("optimizer.learning_rate", o["learning_rate"], 0.0, 1e3, lo_open=True)
    _num("optimizer.warmup_steps", o["warmup_steps"], 0, 1e7, integer=True)
    _num("optimizer.clip_norm", o["clip_norm"], 0.0, 1e30, lo_open=True)
    _num("optimizer.max_consecutive_errors", o["max_consecutive_errors"], 1, 1e7, integer=True)
    lp = raw["loop"]
    for k in ("checkpoint_every", "validate_every", "patience"):
        _num(f"loop.{k}", lp[k], 1, 1e9, integer=True)
    _num("loop.min_delta", lp["min_delta"], 0.0, 1.0)

    if not isinstance(raw["stages"], list) or not raw["stages"]:
        raise ValueError("stages: at least one [[stages]] table (duration, steps) is required")
    stages = []
    for i, s in enumerate(raw["stages"]):
        where = f"stages[{i}]"
        s = check_table(where, s, _STAGE_KEYS)
        dur = _num(f"{where}.duration", s["duration"], dt, 1e5)
        _num(f"{where}.steps", s["steps"], 1, 1e7, integer=True)
        check_transient(f"{where}.transient", s["transient"], dur, f"{where}.duration")
        if s["learning_rate"] is not None:
            _num(f"{where}.learning_rate", s["learning_rate"], 0.0, 1e3, lo_open=True)
        raw["stages"][i] = s
        stages.append(Stage(float(dur), int(s["steps"]), float(s["transient"]), s["learning_rate"]))

    e = raw["evaluate"]
    durs = e["durations"]
    if not isinstance(durs, list) or not durs:
        raise ValueError("evaluate.durations must be a non-empty list of horizons (s)")
    for j, v in enumerate(durs):
        _num(f"evaluate.durations[{j}]", v, dt, 1e5)
    check_transient("evaluate.transient", e["transient"], min(durs), "min(evaluate.durations)")
    _num("evaluate.seed", e["seed"], 0, 2**31, integer=True)
    check_bool("evaluate.paper_cases", e["paper_cases"])
    minmax = None
    if loss.kind == "worst_case" or "minmax" in d:  # checked if given; used by worst_case only
        minmax = minmax_spec(raw["minmax"], plants)
    if loss.kind != "worst_case":
        minmax = None
    return TuneConfig(raw, start, space, plants, loss, grad, tuple(stages), minmax)


def load_config(
    source: str | Path | Mapping[str, Any], overrides: Iterable[str] | None = None
) -> TuneConfig:
    """Read a tuning TOML (or a dict: gains paths relative to the cwd), apply ``--set``
    overrides (`anfc_jax.experiment.apply_overrides`) and validate it."""
    d, root, _ = read_source(source, "tune")
    return build_config(apply_overrides(d, overrides or ()), root)
