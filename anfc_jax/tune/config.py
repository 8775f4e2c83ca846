"""Tuning configs (`sweeps/tune_*.toml`): read, override with ``--set``, validate, hash.

Top-level keys: ``controller`` ("anfc" or "ctm"), ``start`` ("paper", "working", "default" or a
gains file), ``dt`` (s), ``integrator``, ``dtype``. Tables: ``[params]`` (see
`anfc_jax.tune.params`), ``[space]`` (plant variations, `anfc_jax.sweep.space.ParameterSpace`),
``[batch]``, ``[loss]`` (`LossSpec`), ``[grad]`` (`GradSpec`), ``[optimizer]``, ``[loop]``,
``[[stages]]`` (the horizon curriculum), ``[evaluate]`` and, with ``loss.objective =
"worst_case"``, ``[minmax]`` (`anfc_jax.tune.minmax.MinmaxSpec`). Every key is checked before
anything runs; an unknown key or a value out of range raises ValueError naming it.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Any

from anfc_jax.controllers import registry
from anfc_jax.gains_io import load_gains
from anfc_jax.sim import DTYPES, INTEGRATORS
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.tune.loss import GradSpec, LossSpec
from anfc_jax.tune.minmax import MINMAX_DEFAULTS, MinmaxSpec, minmax_spec
from anfc_jax.tune.params import ParamSpace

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
        if self.minmax is None:
            train.pop("minmax", None)
        text = json.dumps(train, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


def _num(
    where: str, v: Any, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False
) -> Any:
    kind = int if integer else (int, float)
    ok = isinstance(v, kind) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        what = "an integer" if integer else "a number"
        raise ValueError(
            f"{where} = {v!r} is out of range: allowed {what} in "
            f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        )
    return v


def _merge(where: str, defaults: dict[str, Any], given: Any) -> dict[str, Any]:
    if not isinstance(given, dict):
        raise ValueError(f"{where} must be a table")
    unknown = set(given) - set(defaults)
    if unknown:
        raise ValueError(f"{where}.{sorted(unknown)[0]} is unknown: allowed {', '.join(defaults)}")
    return {**defaults, **given}


def apply_overrides(d: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` overrides: dotted keys (``stages.0.steps``), TOML values."""
    d = copy.deepcopy(d)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare string
        parts = key.split(".")
        node: Any = d
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
        if isinstance(node, list):
            node[int(parts[-1])] = value
        else:
            node[parts[-1]] = value
    return d


def _start_gains(controller: str, start: str, base_dir: Path) -> Any:
    presets = registry.get(controller).presets
    if start in presets:
        return presets[start]()
    path = Path(start) if Path(start).exists() else base_dir / start
    if not path.exists():
        raise ValueError(f"start = {start!r} is neither a preset ({', '.join(presets)}) nor a file")
    gains = load_gains(path)
    if registry.kind_of(gains) != controller:
        raise ValueError(
            f"start = {start!r} holds {registry.kind_of(gains)} gains, not {controller} gains"
        )
    return gains


def build_config(d: dict[str, Any], base_dir: Path = Path(".")) -> TuneConfig:
    """Validate a config dict (defaults filled in); raises ValueError naming the bad key."""
    unknown = set(d) - set(DEFAULTS)
    if unknown:
        raise ValueError(
            f"config key {sorted(unknown)[0]!r} is unknown: allowed {', '.join(DEFAULTS)}"
        )
    raw: dict[str, Any] = {}
    for k, v in DEFAULTS.items():
        raw[k] = (
            _merge(k, v, d.get(k, {}))
            if isinstance(v, dict) and k not in ("params", "space")
            else copy.deepcopy(d.get(k, v))
        )
    if raw["controller"] not in registry.names():
        raise ValueError(
            f"controller = {raw['controller']!r}: allowed {', '.join(registry.names())}"
        )
    if raw["integrator"] not in INTEGRATORS:
        raise ValueError(f"integrator = {raw['integrator']!r}: allowed {', '.join(INTEGRATORS)}")
    if raw["dtype"] not in DTYPES:
        raise ValueError(f"dtype = {raw['dtype']!r}: allowed {', '.join(DTYPES)}")
    dt = _num("dt", raw["dt"], 0.0, 0.1, lo_open=True)
    start = _start_gains(raw["controller"], str(raw["start"]), base_dir)
    space = ParamSpace.build(raw["params"], start)
    plants = ParameterSpace.from_dict(raw["space"])

    b = raw["batch"]
    for k in ("train", "validation", "heldout"):
        _num(f"batch.{k}", b[k], 1, 1e7, integer=True)
        _num(f"batch.{k}_seed", b[f"{k}_seed"], 0, 2**31, integer=True)
    if not isinstance(b["scale_change_time"], bool):
        raise ValueError("batch.scale_change_time must be true or false")
    loss = LossSpec(**raw["loss"])
    grad = GradSpec(**raw["grad"])

    o = raw["optimizer"]
    if o["name"] not in OPTIMIZERS:
        raise ValueError(f"optimizer.name = {o['name']!r}: allowed {', '.join(OPTIMIZERS)}")
    if o["schedule"] not in SCHEDULES:
        raise ValueError(f"optimizer.schedule = {o['schedule']!r}: allowed {', '.join(SCHEDULES)}")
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
        s = _merge(where, _STAGE_KEYS, s)
        dur = _num(f"{where}.duration", s["duration"], dt, 1e5)
        _num(f"{where}.steps", s["steps"], 1, 1e7, integer=True)
        _num(f"{where}.transient", s["transient"], 0.0, dur * (1 - 1e-9))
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
    _num("evaluate.transient", e["transient"], 0.0, min(durs) * (1 - 1e-9))
    _num("evaluate.seed", e["seed"], 0, 2**31, integer=True)
    if not isinstance(e["paper_cases"], bool):
        raise ValueError("evaluate.paper_cases must be true or false")
    minmax = None
    if loss.kind == "worst_case" or "minmax" in d:  # checked if given; used by worst_case only
        minmax = minmax_spec(raw["minmax"], plants)
    if loss.kind != "worst_case":
        minmax = None
    return TuneConfig(raw, start, space, plants, loss, grad, tuple(stages), minmax)


def load_config(path: str | Path, overrides: list[str] | None = None) -> TuneConfig:
    """Read a tuning TOML, apply ``--set`` overrides and validate it."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    return build_config(apply_overrides(d, overrides or []), path.parent)
