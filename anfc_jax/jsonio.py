"""Strict JSON: every JSON file the tools write parses in any JSON reader.

Python's `json` writes ``NaN``, ``Infinity`` and ``-Infinity`` for non-finite floats; they are
not JSON (RFC 8259), and browsers, ``jq`` and most languages' parsers refuse the file. Here a
non-finite float is written as ``null``, and a writer whose value is undefined for a reason
says so beside it: a ``note`` (or, in a table keyed by factor names, ``_note``) string, e.g. a
Sobol' index of a constant output, or a quantile interval open at one end (see
`anfc_jax.sweep.intervals.quantile_interval`). NumPy and JAX scalars and arrays become Python
numbers and lists.

    to_strict(obj)          the object with NaN / inf -> None, arrays -> lists
    dumps(obj)              strict JSON text (``allow_nan=False``: a stray NaN is a bug)
    dump_json(path, obj)    strict JSON written atomically (temp file, fsync, rename)
    loads(text)             parse, refusing NaN / Infinity tokens with the token in the error
    nan_for_null(obj)       None -> NaN, to read a numeric document back into arithmetic
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.atomic import atomic_file

__all__ = ["dump_json", "dumps", "loads", "nan_for_null", "to_strict"]


def to_strict(obj: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """`obj` as plain JSON data: non-finite floats -> None, NumPy/JAX values -> Python ones.

    Args:
      obj: dicts, lists, tuples, numbers, strings, None, NumPy or JAX scalars and arrays.
      default: called on any other object; its result is converted in turn (None: such an
        object is left for `json` to refuse).
    """
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {_key(k): to_strict(v, default) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_strict(v, default) for v in obj]
    if isinstance(obj, np.generic):
        return to_strict(obj.item(), default)
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
        a = np.asarray(obj)
        return to_strict(a.item() if a.ndim == 0 else a.tolist(), default)
    if default is not None:
        return to_strict(default(obj), default)
    return obj


def _key(k: Any) -> Any:
    return k.item() if isinstance(k, np.generic) else k


def dumps(
    obj: Any,
    *,
    indent: int | None = 2,
    sort_keys: bool = False,
    default: Callable[[Any], Any] | None = None,
) -> str:
    """Strict JSON text of `obj` (see `to_strict`)."""
    return json.dumps(to_strict(obj, default), indent=indent, sort_keys=sort_keys, allow_nan=False)


def dump_json(
    path: str | Path,
    obj: Any,
    *,
    indent: int | None = 2,
    sort_keys: bool = False,
    default: Callable[[Any], Any] | None = None,
) -> None:
    """Write `obj` as strict JSON (and a final newline) to `path` atomically."""
    text = dumps(obj, indent=indent, sort_keys=sort_keys, default=default) + "\n"
    with atomic_file(Path(path)) as f:
        f.write(text.encode())


def _refuse(token: str) -> Any:
    raise ValueError(f"{token} is not JSON (a strict parser refuses it); write null instead")


def loads(text: str) -> Any:
    """Parse JSON text as a strict parser does: ``NaN``, ``Infinity``, ``-Infinity`` refused."""
    return json.loads(text, parse_constant=_refuse)


def nan_for_null(obj: Any) -> Any:
    """`obj` with every None (recursively, in dicts and lists) replaced by NaN."""
    if obj is None:
        return math.nan
    if isinstance(obj, dict):
        return {k: nan_for_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [nan_for_null(v) for v in obj]
    return obj
