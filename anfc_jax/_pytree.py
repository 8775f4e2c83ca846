"""Frozen dataclasses registered as pytrees, and boundary validation helpers.

Every physical field is a JAX array so that `vmap` can batch it. Validation runs in plain
Python on concrete values only (at construction, from the user's side of the boundary); when
JAX rebuilds a dataclass from tracers or placeholders during a transformation, checks are
skipped, so a traced value is never inspected.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

T = TypeVar("T")

_NUMERIC = (int, float, np.ndarray, np.generic, list, tuple)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make `cls` a frozen dataclass registered as a pytree.

    Fields declared with ``dataclasses.field(metadata={"static": True})`` are static metadata;
    all others are data (array leaves).
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    data, meta = [], []
    for f in dataclasses.fields(cls):
        (meta if f.metadata.get("static", False) else data).append(f.name)
    data_t, meta_t = tuple(data), tuple(meta)
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in data_t)

    def flatten_with_keys(obj):
        children = tuple((k, getattr(obj, n)) for k, n in zip(keys, data_t, strict=True))
        return children, tuple(getattr(obj, n) for n in meta_t)

    def flatten(obj):
        return tuple(getattr(obj, n) for n in data_t), tuple(getattr(obj, n) for n in meta_t)

    def unflatten(aux, children):
        # JAX rebuilds nodes from tracers, cotangents or placeholders: bypass __init__ so that
        # user-facing validation in __post_init__ never sees them (a gradient may be negative).
        obj = object.__new__(cls)
        for n, v in zip(data_t, children, strict=True):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta_t, aux, strict=True):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def static_field(default: Any) -> Any:
    """A dataclass field that is static (hashable metadata, part of the jit cache key)."""
    return dataclasses.field(default=default, metadata={"static": True})


def as_array_fields(obj: Any, names: tuple[str, ...] | None = None) -> None:
    """Convert Python numbers / lists / numpy arrays in data fields to JAX arrays, in place.

    Called from ``__post_init__``; leaves tracers and pytree placeholders alone.
    """
    for f in dataclasses.fields(obj):
        if f.metadata.get("static", False) or (names is not None and f.name not in names):
            continue
        v = getattr(obj, f.name)
        if isinstance(v, _NUMERIC) and not isinstance(v, bool):
            object.__setattr__(obj, f.name, jnp.asarray(v, dtype=_float_dtype(v)))


def _float_dtype(v: Any) -> Any:
    a = np.asarray(v)
    if a.dtype.kind in "fc":
        return a.dtype if a.dtype == np.float64 and jax.config.jax_enable_x64 else None
    return None  # ints and bools become the default float


def concrete(v: Any) -> np.ndarray | None:
    """`v` as a float64 numpy array if it is concrete (not a tracer or placeholder), else None."""
    if v is None or isinstance(v, jax.core.Tracer):
        return None
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError, jax.errors.TracerArrayConversionError):
        return None


def check_range(
    owner: str,
    name: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise `ValueError` naming ``owner.name`` and the allowed range if a concrete value is out.

    Works elementwise on batched fields. Non-finite values are always rejected.
    """
    a = concrete(value)
    if a is None:
        return
    lo_ok = True if lo is None else (a > lo if lo_open else a >= lo)
    hi_ok = True if hi is None else (a < hi if hi_open else a <= hi)
    ok = np.isfinite(a) & lo_ok & hi_ok
    if not np.all(ok):
        bad = a[~ok] if a.ndim else a
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        left = "(" if lo_open or lo is None else "["
        right = ")" if hi_open or hi is None else "]"
        rng = f"{left}{lo_s}, {hi_s}{right}"
        raise ValueError(f"{owner}.{name} = {np.ravel(bad)[0]:g} is out of range: allowed {rng}")


def cast_floats(tree: T, dtype: Any) -> T:
    """Cast every floating-point leaf of `tree` to `dtype`."""

    def cast(x: Any) -> Any:
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(cast, tree)


def broadcast_channels(obj: object, owner: str, per_channel: dict[str, int]) -> None:
    """A number in a per-channel field becomes the same value on every channel (in place; from
    `__post_init__`); another shape than (n,) raises ValueError naming the field."""
    for name, n in per_channel.items():
        value = getattr(obj, name)
        if concrete(value) is None:  # a tracer or a placeholder: left alone
            continue
        if jnp.ndim(value) == 0:
            object.__setattr__(obj, name, jnp.broadcast_to(value, (n,)))
        elif jnp.shape(value)[-1] != n:
            raise ValueError(
                f"{owner}.{name} has shape {jnp.shape(value)}: allowed a number or {n} values, "
                "one per channel"
            )


_NOT_NUMBERS = (str, bytes, bool, dict, set, type(None))


def check_number_fields(owner: str, obj: object, models: tuple[str, ...] = ()) -> None:
    """Raise `ValueError` naming ``owner.name`` for a data field that is not a number or an
    array of numbers (a string, None, a bool, a nested model, a list of strings...); the
    fields named in `models` hold nested models (see `check_instance`) and are skipped.

    Called from ``__post_init__`` before `as_array_fields`; tracers and placeholders pass.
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
