"""Sweep configs: a TOML file (read with `tomllib`) or a dict, validated before anything runs.

Keys (defaults in brackets; every unknown key is refused, naming it)::

    name = "robustness"            # free text [the file's stem]
    description = "..."            # free text [""]
    n = 100000                     # number of scenarios (>= 1)
    seed = 0                       # scenario i is sampled from fold_in(PRNGKey(seed), i) [0]
    chunk_size = 2048              # scenarios per stored chunk (the resume unit) [1024]
    tile = 256                     # rows per device per vectorised call (see below) [256]
    duration = 10.0                # simulated time per scenario, s [10.0]
    dt = 1e-3                      # time step, s, in (0, 0.1] [1e-3]
    integrator = "semi_implicit_euler"   # or "rk4"
    dtype = "float32"              # or "float64" (needs jax_enable_x64)
    transient = 2.0                # start of the metrics window, s, in [0, duration) [2.0]
    format = "parquet"             # chunk/result files: "parquet" (pyarrow) or "npz"
    worst_k = 0                    # keep the time series of the k worst scenarios per controller
    worst_by = "rms_force_error"   # the metric that ranks them (diverged rows rank first)
    report = true                  # write the report at the end of the sweep
    controllers = ["anfc", "ctm"]  # or a table: [controllers.NAME] controller = "anfc",
                                   #   gains = a preset name or a gains file (relative to
                                   #   the config file, then to the cwd)
    [success]                      # a row succeeds if not diverged and metric < bound for each
    rms_force_error = 1.0          #   N   [defaults: these two]
    rms_position_error = 0.01      #   m
    [space]                        # see anfc_jax.sweep.space
    design = "random"              # or sobol, halton, lhs, saltelli, importance (a table with
                                   #   options: see anfc_jax.sweep.design) ["random"]
    "surface.stiffness" = { dist = "uniform", low = 2000.0, high = 20000.0 }

`tile`: the compiled per-device computation always has `tile` rows, so each row's floating-
point result depends only on its scenario, `tile` and dtype, never on chunk size, device or
process count (XLA may generate different code for different batch shapes).

`--set KEY=VALUE` overrides (`anfc_jax.experiment.apply_overrides`, as for tuning and
falsification configs) use dotted keys into this table, with VALUE parsed as a TOML value (else
taken as a string), e.g. ``n=1000``, ``space.noise.high=0.3``,
``controllers.anfc.gains=tuned.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import registry
from anfc_jax.experiment import apply_overrides, read_source, resolve_controller, resolve_gains
from anfc_jax.gains_io import gains_from_dict, gains_to_dict
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.sweep.design import check_size
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.validate import (
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_table,
    check_transient,
)

INTEGRATORS = ("semi_implicit_euler", "rk4")
DTYPES = ("float32", "float64")
FORMATS = ("parquet", "npz")
_FLOAT_METRICS = tuple(m for m in METRIC_NAMES if m != "diverged")
DEFAULTS: dict[str, Any] = {
    "name": None,
    "description": "",
    "n": None,
    "seed": 0,
    "chunk_size": 1024,
    "tile": 256,
    "duration": 10.0,
    "dt": 1e-3,
    "integrator": "semi_implicit_euler",
    "dtype": "float32",
    "transient": 2.0,
    "format": "parquet",
    "worst_k": 0,
    "worst_by": "rms_force_error",
    "report": True,
    "controllers": ["anfc", "ctm"],
    "success": {"rms_force_error": 1.0, "rms_position_error": 0.01},
    "space": {},
}


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """One compared controller: its label, kind ("anfc"/"ctm"), gains file and gains."""

    label: str
    kind: str
    gains_path: str | None
    gains: Any

    def gains_in(self, dtype: Any) -> Any:
        """The gains (the kind's default preset if none were given), cast to `dtype`."""
        g = self.gains
        if g is None:
            g = registry.resolve(self.kind).default_gains()
        return cast_floats(g, dtype)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A validated sweep config (see module docstring); `canonical` is what gets hashed."""

    name: str
    description: str
    n: int
    seed: int
    chunk_size: int
    tile: int
    duration: float
    dt: float
    integrator: str
    dtype: str
    transient: float
    format: str
    worst_k: int
    worst_by: str
    report: bool
    controllers: tuple[ControllerSpec, ...]
    success: dict[str, float]
    space: ParameterSpace
    overrides: tuple[str, ...]
    canonical: dict[str, Any]

    @property
    def n_steps(self) -> int:
        """Time steps per rollout: floor(duration / dt)."""
        return int(math.floor(self.duration / self.dt + 1e-9))

    @property
    def jax_dtype(self) -> Any:
        """The float dtype of the rollouts (`dtype` as a JAX type)."""
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def n_chunks(self) -> int:
        """Number of stored chunks, ceil(n / chunk_size)."""
        return -(-self.n // self.chunk_size)

    @property
    def hash(self) -> str:
        """sha256 of the canonical config (gains included by value)."""
        return config_hash(self.canonical)


def config_hash(canonical: Mapping[str, Any]) -> str:
    """sha256 hex digest of a canonical config dict."""
    text = json.dumps(canonical, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _controllers(v: Any, root: Path) -> tuple[ControllerSpec, ...]:
    if isinstance(v, list):
        items = {}
        for c in v:
            if not isinstance(c, str):
                raise ValueError(f"config.controllers: {c!r} must be a controller name")
            items[c] = {}
    elif isinstance(v, Mapping):
        items = {k: (dict(t) if isinstance(t, Mapping) else t) for k, t in v.items()}
    else:
        raise ValueError("config.controllers must be a list of names or a table")
    if not items:
        raise ValueError("config.controllers must name at least one controller")
    specs = []
    for label, t in items.items():
        where = f"config.controllers.{label}"
        t = check_table(where, t, {"controller": label, "gains": None})
        kind = resolve_controller(f"{where}.controller", t["controller"])
        gains, path = (None, None)
        if t["gains"] is not None:
            gains, path = resolve_gains(f"{where}.gains", kind, t["gains"], root)
        specs.append(ControllerSpec(label, kind, path, gains))
    return tuple(specs)


def load_config(
    source: str | Path | Mapping[str, Any], overrides: Iterable[str] = ()
) -> SweepConfig:
    """Read, override and validate a sweep config.

    Args:
      source: a TOML file path, or the config as a dict (gains paths relative to the cwd).
      overrides: ``KEY=VALUE`` strings (see `apply_overrides`), recorded in the manifest.

    Raises:
      ValueError: naming the key, for any unknown key or out-of-range value.
    """
    overrides = tuple(overrides)
    raw, root, stem = read_source(source, "sweep")
    raw = apply_overrides(raw, overrides)
    c = check_table("config", raw, DEFAULTS)
    if c["n"] is None:
        raise ValueError("config.n (the number of scenarios) is required")
    n = check_int("config.n", c["n"], 1, 2**32 - 1)
    seed = check_int("config.seed", c["seed"], 0, 2**32 - 1)
    chunk_size = check_int("config.chunk_size", c["chunk_size"], 1)
    tile = check_int("config.tile", c["tile"], 1)
    dt = check_float("config.dt", c["dt"], 0.0, 0.1, lo_open=True)
    duration = check_float("config.duration", c["duration"], dt, 1e5)
    transient = check_transient("config.transient", c["transient"], duration, "config.duration")
    integrator = check_choice("config.integrator", c["integrator"], INTEGRATORS)
    dtype = check_choice("config.dtype", c["dtype"], DTYPES)
    fmt = check_choice("config.format", c["format"], FORMATS)
    worst_k = check_int("config.worst_k", c["worst_k"], 0)
    worst_by = check_choice("config.worst_by", c["worst_by"], _FLOAT_METRICS)
    check_bool("config.report", c["report"])
    for k in ("name", "description"):
        if c[k] is not None and not isinstance(c[k], str):
            raise ValueError(f"config.{k} = {c[k]!r} must be a string")
    name = c["name"] or stem
    if not isinstance(c["success"], Mapping):
        raise ValueError("config.success must be a table of metric = upper bound")
    success = {}
    for k, v in c["success"].items():
        check_choice(f"config.success.{k}", k, _FLOAT_METRICS)
        success[k] = check_float(f"config.success.{k}", v, 0.0, lo_open=True)
    controllers = _controllers(c["controllers"], root)
    labels = [s.label for s in controllers]
    if len(set(labels)) != len(labels):  # pragma: no cover - dict keys are unique
        raise ValueError("config.controllers: labels must be unique")
    if not isinstance(c["space"], Mapping):
        raise ValueError("config.space must be a table")
    try:
        space = ParameterSpace.from_dict(c["space"], n=n)
    except ValueError as e:
        raise ValueError(f"config.{e}") from None
    check_size(space.design, n, len(space.random_names))
    canonical = {
        "name": name,
        "description": c["description"],
        "n": n,
        "seed": seed,
        "chunk_size": chunk_size,
        "tile": tile,
        "duration": duration,
        "dt": dt,
        "integrator": integrator,
        "dtype": dtype,
        "transient": transient,
        "format": fmt,
        "worst_k": worst_k,
        "worst_by": worst_by,
        "report": c["report"],
        "controllers": {
            s.label: {
                "controller": s.kind,
                "gains_file": s.gains_path,
                "gains": None if s.gains is None else gains_to_dict(s.gains),
            }
            for s in controllers
        },
        "success": success,
        "space": space.to_dict(),
    }
    return SweepConfig(
        name=name,
        description=c["description"],
        n=n,
        seed=seed,
        chunk_size=chunk_size,
        tile=tile,
        duration=duration,
        dt=dt,
        integrator=integrator,
        dtype=dtype,
        transient=transient,
        format=fmt,
        worst_k=worst_k,
        worst_by=worst_by,
        report=c["report"],
        controllers=controllers,
        success=success,
        space=space,
        overrides=overrides,
        canonical=canonical,
    )


def config_from_manifest(manifest: Mapping[str, Any]) -> SweepConfig:
    """The `SweepConfig` a sweep directory's manifest records (its canonical ``config``), with
    the gains by value, so that no gains file is needed."""
    raw = dict(manifest["config"])
    ctrls = raw.pop("controllers")
    raw["controllers"] = {k: {"controller": v["controller"]} for k, v in ctrls.items()}
    cfg = load_config(raw)
    specs = tuple(
        dataclasses.replace(
            s,
            gains_path=ctrls[s.label]["gains_file"],
            gains=None
            if ctrls[s.label]["gains"] is None
            else gains_from_dict(ctrls[s.label]["gains"]),
        )
        for s in cfg.controllers
    )
    return dataclasses.replace(cfg, controllers=specs)


def diff_keys(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two canonical configs."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += diff_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out
