"""The sensor-noise key of a run: checked and brought to raw form before anything is traced.

A run takes a raw key (a uint32 array of shape (2,), as `jax.random.PRNGKey` makes) or a
typed key (`jax.random.key`, a scalar of a key dtype), which becomes its raw data. A stacked
run also takes one key per member: raw (B, 2) or typed (B,), e.g. `jax.random.split(key, B)`;
a single key is shared by every member.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.scenario import check_horizon

Array = jax.Array

_RAW_SHAPE = (2,)


def _accepted(n_members: int | None) -> str:
    one = "a raw key (uint32, shape (2,), jax.random.PRNGKey) or a typed key (jax.random.key)"
    if n_members is None:
        return one
    return f"{one}, or one per member: raw ({n_members}, 2) or typed ({n_members},)"


def prepare_key(key: Any, n_members: int | None = None) -> Array:
    """The raw uint32 key of a run (`jax.random.PRNGKey(0)` when `key` is None).

    Args:
      key: None, a raw key or a typed key; for a stack (`n_members` given) also one per member.
      n_members: the number of members of a stacked run, None for one scenario.

    Returns:
      a uint32 array of shape (2,), or (n_members, 2) for per-member keys.

    Raises:
      ValueError naming `key` and the accepted forms, for any other dtype or shape.
    """
    if key is None:
        return jax.random.PRNGKey(0)
    if not hasattr(key, "dtype") or not hasattr(key, "shape"):
        raise ValueError(f"key has type {type(key).__name__}: allowed {_accepted(n_members)}")
    shape = tuple(key.shape)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        typed_ok = shape == () or (n_members is not None and shape == (n_members,))
        data = jax.random.key_data(key)
        if not typed_ok or tuple(data.shape[len(shape) :]) != _RAW_SHAPE:
            raise ValueError(
                f"key is a typed key of shape {shape} and data shape {tuple(data.shape)}: "
                f"allowed {_accepted(n_members)}"
            )
        return data
    if np.dtype(key.dtype) != np.uint32:
        raise ValueError(
            f"key has dtype {np.dtype(key.dtype).name}: allowed {_accepted(n_members)}"
        )
    raw_ok = shape == _RAW_SHAPE or (n_members is not None and shape == (n_members, *_RAW_SHAPE))
    if not raw_ok:
        raise ValueError(f"key has shape {shape}: allowed {_accepted(n_members)}")
    return jnp.asarray(key)


def prepare_run(sc: Any, key: Any, n_steps: int, n_members: int | None = None) -> Array:
    """Check a run's scenario against its horizon (`scenario.check_horizon`) and return its
    raw key (`prepare_key`)."""
    check_horizon(sc, n_steps)
    return prepare_key(key, n_members)
