"""Reading and writing gains as JSON or TOML (what `anfc tune` writes, `anfc paper --gains` reads).

File layout: a table with `controller = NAME` (a name `controllers.resolve` accepts: "anfc",
"ctm", ...) and one key per field of its gains class (a nested table for a nested gains
dataclass, such as the ANFC's `memberships` and `estimator`); missing keys keep the kind's
default-preset value, unknown keys are refused.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.controllers import registry
from anfc_jax.jsonio import dump_json


def _plain(v: Any) -> Any:
    """A gains value as JSON-ready lists of numbers; a non-finite number as the string "inf",
    "-inf" or "nan" (strict JSON has none, and reading parses the strings back)."""

    def one(x: Any) -> Any:
        if isinstance(x, list):
            return [one(y) for y in x]
        return x if np.isfinite(x) else str(float(x))

    return one(np.asarray(v, float).tolist())


def gains_to_dict(gains: Any) -> dict[str, Any]:
    """A JSON-ready dict of the gains, with a `controller` key."""
    out: dict[str, Any] = {"controller": registry.kind_of(gains)}
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {g.name: _plain(getattr(v, g.name)) for g in dataclasses.fields(v)}
        else:
            out[f.name] = _plain(v)
    return out


def gains_from_dict(d: dict[str, Any]) -> Any:
    """Inverse of `gains_to_dict`; raises ValueError naming an unknown key. The `controller`
    key goes through `controllers.resolve` (a name, an import string or an entry point)."""
    d = dict(d)
    controller = d.pop("controller", "anfc")
    if not isinstance(controller, str):
        raise ValueError(f"gains.controller = {controller!r}: allowed a controller name")
    try:
        kind = registry.resolve(controller)
    except ValueError as e:
        raise ValueError(f"gains.controller = {controller!r} is unknown: {e}") from e
    return kind.gains_from_fields(d)


def save_gains(gains: Any, path: str | Path) -> None:
    """Write gains as JSON."""
    dump_json(path, gains_to_dict(gains))


def load_gains(path: str | Path) -> Any:
    """Read gains from a .json or .toml file."""
    path = Path(path)
    try:
        text = path.read_text()
        d = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        if not isinstance(d, dict):
            raise ValueError(f"a table of gains is expected, got {type(d).__name__}")
        return gains_from_dict(d)
    except (OSError, ValueError, TypeError) as e:  # JSON and TOML decode errors are ValueErrors
        raise ValueError(f"gains file {path}: {e}") from e
