"""Running a stacked batch fast: tile by tile on CPU, spread over every local device.

A stacked `Scenario` (a leading batch axis on every field) runs natively batched in
`anfc_jax.loop.rollout`; these helpers decide how much of it runs at once (`default_tile`,
`tiled`) and on which device (`shard_batch`); `map_members` does both for any per-member
function (the tuning gradient's per-plant value-and-grad). None changes any member's result.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from anfc_jax import xla_flags
from anfc_jax.scenario import Scenario

Array = jax.Array


def default_tile() -> int | None:
    """Members per tile of a natively batched rollout on this backend: 512 on CPU, where a
    tile's per-step intermediates (about 4 KB per member) then about fill a 2 MB L2 cache while
    each of the step's ~160 kernels has enough members to amortise its dispatch (measured:
    benchmarks/RESULTS.md; 128 is 0.7x, 1024 the same); None (the whole batch at once) on GPUs
    and TPUs."""
    return 512 if jax.default_backend() == "cpu" else None


def map_tiles(fn: Any, tile: int, batched: Any) -> Any:
    """fn over a batch (every leaf of `batched` with the leading batch axis), `tile` members
    at a time (`lax.map`): padded with copies of its last member to a whole number of tiles,
    then cut back. fn maps a tile (the same tree, `tile` members) to a tree of (tile, ...)."""
    n = jax.tree_util.tree_leaves(batched)[0].shape[0]
    n_tiles = -(-n // tile)

    def split(a: Array) -> Array:
        a = jnp.concatenate([a, jnp.repeat(a[-1:], n_tiles * tile - n, axis=0)])
        return a.reshape(n_tiles, tile, *a.shape[1:])

    out = jax.lax.map(fn, jax.tree_util.tree_map(split, batched))
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:])[:n], out)


def tiled(fn: Any, tile: int, sc: Scenario, gains: Any, key: Array, dt: Array,
           transient: Array) -> tuple[dict[str, Array], dict[str, Array] | None]:  # fmt: skip
    """fn over a stacked batch, tile by tile (`map_tiles`); a (B, 2) key travels with its
    members, a (2,) key is shared."""
    if jnp.ndim(key) == 2:
        return map_tiles(lambda t: fn(t[0], gains, t[1], dt, transient), tile, (sc, key))
    return map_tiles(lambda t: fn(t, gains, key, dt, transient), tile, sc)


def _devices() -> list[Any]:
    """The devices `map_members` spreads a batch over: every local one."""
    return jax.local_devices()


def map_members(fn: Any, batched: Any, *shared: Any, tile: int | None = None) -> Any:
    """``jax.vmap(fn)`` over the members of a batch, spread over every local device and run
    `tile` members at a time on each: each device maps its contiguous slice (`shard_map`, no
    communication; the batch is padded with copies of its last member to a multiple of the
    device count, and cut back), tile by tile (`map_tiles`; None: the whole slice at once).

    fn(member, *shared) -> a tree of arrays: `batched` has the leading batch axis on every leaf
    (a member is one row of each), `shared` (e.g. the gains, or the parameters a gradient is
    taken w.r.t.) is the same for every member. Jit it; differentiate inside fn (a per-member
    `jax.value_and_grad`), not through it: each member's result does not depend on the device
    count or the tile. The tuning gradient (`anfc_jax.tune.loss.per_plant_value_and_grad`)
    runs through it; so can any per-member gradient or sensitivity (a falsifier's, DGSM's).

    On a single CPU device of a process with several cores, a slice of at most `tile` members
    (but more than one) still runs as two tiles. Untiled there, the tuning gradient took
    1.4-1.7x the time of the same plants as two tiles, which ran as fast as the untiled program
    with the process pinned to one core: XLA:CPU's runtime executes independent kernels
    concurrently on its thread pool once their buffers exceed 512 bytes (a fixed threshold of
    its thunk executor, no flag), and for a gradient's many small kernels the hand-offs cost
    more than they gain. Why the loop over tiles escapes it we have not traced. With one device
    per core (the default) the untiled slice is the faster one, so it stays untiled there
    (benchmarks/RESULTS.md).
    """
    n = jax.tree_util.tree_leaves(batched)[0].shape[0]
    per = jax.vmap(fn, in_axes=(0,) + (None,) * len(shared))
    devices = _devices()
    split = len(devices) == 1 and devices[0].platform == "cpu" and xla_flags.cores() > 1

    def local(b: Any, *s: Any) -> Any:
        rows = jax.tree_util.tree_leaves(b)[0].shape[0]
        size = None if tile is None else int(tile)
        if split and size is not None and 1 < rows <= size:
            size = -(-rows // 2)  # at least two tiles: see the docstring
        if size is None or rows <= size:
            return per(b, *s)
        return map_tiles(lambda t: per(t, *s), size, b)

    if len(devices) < 2:
        return local(batched, *shared)
    pad = -n % len(devices)
    if pad:
        batched = jax.tree_util.tree_map(
            lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), batched
        )
    mesh = Mesh(np.array(devices), ("batch",))
    rows, rep = PartitionSpec("batch"), PartitionSpec()
    fn_sharded = jax.shard_map(local, mesh=mesh, in_specs=(rows,) + (rep,) * len(shared),
                               out_specs=rows, check_vma=False)  # fmt: skip
    out = fn_sharded(batched, *shared)
    return jax.tree_util.tree_map(lambda a: a[:n], out) if pad else out


def replicate(tree: Any) -> Any:
    """Put every leaf of `tree` on all local devices (replicated over the mesh `shard_batch`
    and `map_members` use). A jitted function's result over that mesh comes back replicated
    so; putting its inputs the same way first gives every call the same input placement, so
    the next call's inputs (the last call's outputs, updated) reuse the compiled program
    instead of compiling it again for the new placement. A no-op on one device."""
    devices = _devices()
    if len(devices) < 2:
        return tree
    rep = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec())
    return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.asarray(a), rep), tree)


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
