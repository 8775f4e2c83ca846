"""Reading and writing gains as JSON or TOML (what `anfc tune` writes, `anfc paper --gains` reads).

File layout: a table with `controller = NAME` (a registered kind: "anfc", "ctm", ...) and one key
per field of its gains class (a nested table for a nested gains dataclass, such as the ANFC's
`memberships` and `estimator`); missing keys keep the kind's default-preset value, unknown keys
are refused.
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


def gains_to_dict(gains: Any) -> dict[str, Any]:
    """A JSON-ready dict of the gains, with a `controller` key."""
    out: dict[str, Any] = {"controller": registry.kind_of(gains)}
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {
                g.name: np.asarray(getattr(v, g.name)).tolist() for g in dataclasses.fields(v)
            }
        else:
            out[f.name] = np.asarray(v).tolist()
    return out


def gains_from_dict(d: dict[str, Any]) -> Any:
    """Inverse of `gains_to_dict`; raises ValueError naming an unknown key."""
    d = dict(d)
    controller = d.pop("controller", "anfc")
    if not isinstance(controller, str) or controller not in registry.names():
        raise ValueError(
            f"gains.controller = {controller!r} is unknown: allowed {', '.join(registry.names())}"
        )
    base = registry.get(controller).default_gains()
    names = {f.name for f in dataclasses.fields(base)}
    kwargs: dict[str, Any] = {}
    for k, v in d.items():
        if k not in names:
            raise ValueError(
                f"gains.{k} is not a field of {type(base).__name__}: allowed {sorted(names)}"
            )
        if dataclasses.is_dataclass(getattr(base, k)):
            sub = getattr(base, k)
            sub_names = {f.name for f in dataclasses.fields(sub)}
            for kk in v:
                if kk not in sub_names:
                    raise ValueError(f"gains.{k}.{kk} is unknown: allowed {sorted(sub_names)}")
            kwargs[k] = dataclasses.replace(
                sub, **{kk: np.asarray(vv, float) for kk, vv in v.items()}
            )
        else:
            kwargs[k] = np.asarray(v, float)
    return dataclasses.replace(base, **kwargs)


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
