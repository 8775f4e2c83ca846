"""Frozen dataclasses registered as pytrees, their array fields, and float casts.

Every physical field is a JAX array so that `vmap` can batch it. Validation
(`anfc_jax.validate`) runs in plain Python on concrete values only (at construction, from the
user's side of the boundary); when JAX rebuilds a dataclass from tracers or placeholders during
a transformation, ``__init__`` is bypassed, so a traced value is never inspected (`concrete`
tells the two apart).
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
