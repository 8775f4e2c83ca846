"""Running a stacked batch fast: tile by tile on CPU, spread over every local device.

A stacked `Scenario` (a leading batch axis on every field) runs natively batched in
`anfc_jax.sim.rollout`; these helpers decide how much of it runs at once (`default_tile`,
`tiled`) and on which device (`shard_batch`). Neither changes any member's result.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from anfc_jax.scenario import Scenario, batch_size

Array = jax.Array


def default_tile() -> int | None:
    """Members per tile of a natively batched rollout on this backend: 256 on CPU, where a
    tile's per-step intermediates (about 4 KB per member) then fit in a core's L2 cache
    (measured: benchmarks/RESULTS.md); None (the whole batch at once) on GPUs and TPUs."""
    return 256 if jax.default_backend() == "cpu" else None


def tiled(fn: Any, tile: int, sc: Scenario, gains: Any, key: Array, dt: Array,
           transient: Array) -> tuple[dict[str, Array], dict[str, Array] | None]:  # fmt: skip
    """fn over a stacked batch, tile by tile: padded with copies of its last member to a whole
    number of tiles, then cut back."""
    n = batch_size(sc)
    n_tiles = -(-n // tile)
    per_member_keys = jnp.ndim(key) == 2

    def split(a: Array) -> Array:
        a = jnp.concatenate([a, jnp.repeat(a[-1:], n_tiles * tile - n, axis=0)])
        return a.reshape(n_tiles, tile, *a.shape[1:])

    tiles = jax.tree_util.tree_map(split, (sc, key) if per_member_keys else sc)

    def one(t: Any) -> Any:
        sc_t, key_t = t if per_member_keys else (t, key)
        return fn(sc_t, gains, key_t, dt, transient)

    out = jax.lax.map(one, tiles)
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:])[:n], out)


def shard_batch(tree: Any) -> Any:
    """Spread a batch (every leaf with the leading batch axis) over all local devices, each
    holding one contiguous slice, padded with copies of the last member to a multiple of the
    device count. The members' results do not depend on it. A no-op on one device."""
    devices = jax.local_devices()
    if len(devices) < 2:
        return tree
    rows = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))

    def put(a: Array) -> Array:
        a = jnp.asarray(a)
        pad = -a.shape[0] % len(devices)
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
        return jax.device_put(a, rows)

    return jax.tree_util.tree_map(put, tree)
