"""Validation at the boundary: one family of checks, one message format.

Every check raises a `ValueError` whose message names the key (a config key such as
``config.dt``, or a dataclass field such as ``ArmParams.m1``), shows the value and says what is
allowed, in one of these forms::

    KEY = VALUE is out of range: allowed a number in (0, 0.1]
    KEY = VALUE is not an integer: allowed an integer >= 1
    KEY = VALUE is unknown: allowed rk4, semi_implicit_euler
    KEY has type str: allowed a number or an array of numbers

A number is shown in the shortest form that reads back as the same value in its own precision
(``0.1`` for a float32 0.1, ``0`` for 0.0).

- Config values, plain Python values from TOML or ``--set`` (`check_int`, `check_float`,
  `check_choice`, `check_bool`, `check_table`): each returns the value it accepts.
- Dataclass fields, possibly batched arrays (`check_range`, elementwise; `check_number_fields`,
  `check_instance`): run from ``__post_init__`` on concrete values only; a traced value or a
  pytree placeholder is never inspected (see `anfc_jax._pytree`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from anfc_jax._pytree import concrete

__all__ = [
    "check_bool",
    "check_choice",
    "check_float",
    "check_instance",
    "check_int",
    "check_number_fields",
    "check_options",
    "check_range",
    "check_steps",
    "check_table",
    "check_transient",
    "interval",
]


def _num(x: float) -> str:
    """A bound as the message shows it: an int as written, a float in its shortest form."""
    return str(x) if isinstance(x, int) else f"{x:g}"


def _shown(v: Any) -> str:
    """A checked value as the message shows it (see the module docstring)."""
    if isinstance(v, bool | np.bool_) or not isinstance(v, int | float | np.integer | np.floating):
        return repr(v)
    if isinstance(v, int | np.integer):
        return str(int(v))
    s = str(v) if isinstance(v, np.floating) else repr(v)
    return s[:-2] if s.endswith(".0") else s


def interval(
    lo: float | None, hi: float | None, lo_open: bool = False, hi_open: bool = False
) -> str:
    """The allowed interval in words: ``in [lo, hi]``, ``> lo``, ``<= hi`` ... (None:
    unbounded on that side; ``*_open``: that end excluded); "" when both ends are None."""
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f"> {_num(lo)}" if lo_open else f">= {_num(lo)}"
    if lo is None:
        return f"< {_num(hi)}" if hi_open else f"<= {_num(hi)}"
    return f"in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"


def _allowed_number(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    span = interval(lo, hi, lo_open, hi_open)
    return f"allowed a number {span}" if span else "allowed a finite number"


# ------------------------------------------------------------------------ config values


def check_int(key: str, v: Any, lo: int, hi: int | None = None) -> int:
    """`v` if it is an integer in [lo, hi] (hi None: no upper bound), else a ValueError
    naming `key` and the range."""
    allowed = f"allowed an integer {interval(lo, hi)}"
    if not isinstance(v, int) or isinstance(v, bool):
        raise ValueError(f"{key} = {v!r} is not an integer: {allowed}")
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{key} = {_shown(v)} is out of range: {allowed}")
    return v


def check_float(
    key: str,
    v: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """`v` as a float if it is a finite number in the interval, else a ValueError naming
    `key` and the interval (None: unbounded on that side; ``*_open``: that end excluded)."""
    allowed = _allowed_number(lo, hi, lo_open, hi_open)
    if not isinstance(v, int | float | np.integer | np.floating) or isinstance(v, bool):
        raise ValueError(f"{key} = {v!r} is not a number: {allowed}")
    ok = math.isfinite(v)
    ok = ok and (lo is None or (v > lo if lo_open else v >= lo))
    ok = ok and (hi is None or (v < hi if hi_open else v <= hi))
    if not ok:
        raise ValueError(f"{key} = {_shown(v)} is out of range: {allowed}")
    return float(v)


def check_transient(key: str, v: Any, duration: float, of: str = "duration") -> float:
    """`v` as a float if it is a valid start of the metrics window, 0 <= v < `duration` (s),
    else a ValueError naming `key` and that range (`of` names the duration: "duration",
    "stages[0].duration", ...)."""
    allowed = f"allowed 0 <= transient < {of} = {_num(duration)} s (the metrics start there)"
    if not isinstance(v, int | float | np.integer | np.floating) or isinstance(v, bool):
        raise ValueError(f"{key} = {v!r} is not a number: {allowed}")
    if not (math.isfinite(v) and 0 <= v < duration):
        raise ValueError(f"{key} = {_shown(v)} is out of range: {allowed}")
    return float(v)


def check_choice(key: str, v: Any, allowed: Sequence[str]) -> str:
    """`v` if it is one of `allowed`, else a ValueError listing them."""
    if not isinstance(v, str) or v not in allowed:
        raise ValueError(f"{key} = {v!r} is unknown: allowed {', '.join(allowed)}")
    return v


def check_bool(key: str, v: Any) -> bool:
    """`v` if it is true or false, else a ValueError naming `key`."""
    if not isinstance(v, bool):
        raise ValueError(f"{key} = {v!r} must be true or false")
    return v


def check_table(key: str, v: Any, defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The table `v` over a copy of `defaults`; a ValueError naming the first unknown key (or
    `key` itself, if `v` is not a table) and the allowed ones."""
    if not isinstance(v, Mapping):
        raise ValueError(f"{key} = {v!r} must be a table: allowed keys {', '.join(defaults)}")
    for k in v:
        if k not in defaults:
            raise ValueError(f"{key}.{k} is unknown: allowed {', '.join(defaults)}")
    return {**copy.deepcopy(dict(defaults)), **v}


# --------------------------------------------------------------------- dataclass fields


def check_range(
    owner: str,
    name: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    off: bool = False,
) -> None:
    """Raise `ValueError` naming ``owner.name`` and the allowed range if a concrete value is out.

    Works elementwise on batched fields (the message shows the first value out of range).
    Non-finite values are rejected, but with `off` +inf is allowed (an option's "off" value,
    e.g. no torque limit); a traced value is not inspected.
    """
    a = concrete(value)
    if a is None:
        return
    lo_ok = True if lo is None else (a > lo if lo_open else a >= lo)
    hi_ok = True if hi is None else (a < hi if hi_open else a <= hi)
    ok = np.isfinite(a) & lo_ok & hi_ok
    if off:
        ok |= np.isposinf(a)
    if not np.all(ok):
        own = np.asarray(value)  # the value in its own precision, for the message
        first = np.ravel(own[~ok] if own.ndim else own)[0]
        allowed = _allowed_number(lo, hi, lo_open, hi_open) + (" or inf (off)" if off else "")
        raise ValueError(f"{owner}.{name} = {_shown(first)} is out of range: {allowed}")


_NOT_NUMBERS = (str, bytes, bool, dict, set, type(None))


def check_steps(owner: str, name: str, value: Any, lo: int, hi: int) -> None:
    """Raise `ValueError` naming ``owner.name`` unless `value` is a whole number of steps (a
    Python int: a static field, part of the compiled program) in [lo, hi]."""
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool) and lo <= value <= hi
    if not ok:
        raise ValueError(
            f"{owner}.{name} = {value!r} is out of range: allowed a whole number of steps "
            f"(a Python int) {interval(lo, hi)}"
        )


def check_options(owner: str, enable: Any, allowed: Sequence[str]) -> tuple[str, ...]:
    """`enable` (a name or names of optional features) as a sorted tuple, each one of
    `allowed`, else a ValueError naming ``owner.enable`` and the allowed names."""
    names = (enable,) if isinstance(enable, str) else tuple(enable)
    for n in names:
        if n not in allowed:
            raise ValueError(f"{owner}.enable: {n!r} is unknown: allowed {', '.join(allowed)}")
    return tuple(sorted(set(names)))


def check_number_fields(owner: str, obj: object, models: tuple[str, ...] = ()) -> None:
    """Raise `ValueError` naming ``owner.name`` for a data field that is not a number or an
    array of numbers (a string, None, a bool, a nested model, a list of strings...); the
    fields named in `models` hold nested models (see `check_instance`) and are skipped.

    Called from ``__post_init__`` before `anfc_jax._pytree.as_array_fields`; tracers and
    placeholders pass.
    """
    for f in dataclasses.fields(obj):
        if f.metadata.get("static", False) or not f.init or f.name in models:
            continue
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) or isinstance(v, _NOT_NUMBERS):
            bad = type(v).__name__
        elif isinstance(v, list | tuple | np.ndarray | np.generic | jax.Array) and not isinstance(
            v, jax.core.Tracer
        ):
            try:
                kind = np.asarray(v).dtype.kind
            except (TypeError, ValueError):
                kind = "O"
            if kind in "iuf":
                continue
            bad = f"{type(v).__name__} of {'bools' if kind == 'b' else 'non-numbers'}"
        else:
            continue
        raise ValueError(
            f"{owner}.{f.name} has type {bad}: allowed a number or an array of numbers"
        )


def check_instance(owner: str, name: str, value: Any, cls: type) -> None:
    """Raise `ValueError` naming ``owner.name`` unless `value` is a `cls` (a nested model)."""
    if not isinstance(value, cls):
        raise ValueError(
            f"{owner}.{name} has type {type(value).__name__}: allowed {cls.__name__}(...), "
            f"e.g. {cls.__name__}()"
        )
