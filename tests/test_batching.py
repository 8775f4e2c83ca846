"""`batching.map_members`: when a device's slice is split into tiles, and that splitting never
changes a member's result. Tiny elementwise functions: nothing of the closed loop compiles here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import batching, xla_flags


def member_fn(member, scale):
    """A per-member function with a per-member gradient, as the tuning loss has."""
    x, y = member
    value, grad = jax.value_and_grad(lambda s: jnp.sum(jnp.sin(s * x) * y))(scale)
    return value, grad


@pytest.fixture
def members():
    rng = np.random.default_rng(0)
    return (jnp.asarray(rng.normal(size=(6, 3)), jnp.float32),
            jnp.asarray(rng.normal(size=(6, 3)), jnp.float32))  # fmt: skip


def tiled(fn, *args) -> bool:
    """Whether the traced program loops over tiles (`lax.map` is a scan)."""
    return "scan" in str(jax.make_jaxpr(fn)(*args))


@pytest.mark.parametrize("cores, split", [(2, True), (1, False)])
def test_one_cpu_device_with_spare_cores_runs_two_tiles(monkeypatch, members, cores, split):
    """White-box: `batching._devices` is stubbed to one device, a one-device process's layout,
    which this (multi-device) test process does not otherwise have."""
    monkeypatch.setattr(batching, "_devices", lambda: jax.local_devices()[:1])
    monkeypatch.setattr(xla_flags, "cores", lambda: cores)
    scale = jnp.float32(0.7)

    def fn(m, s):
        return batching.map_members(member_fn, m, s, tile=8)  # 6 rows: one tile's worth

    assert tiled(fn, members, scale) == split
    got = jax.jit(fn)(members, scale)
    want = jax.vmap(member_fn, in_axes=(0, None))(members, scale)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-6)


def test_untiled_slices_stay_untiled_and_larger_ones_tile(monkeypatch, members):
    """White-box: `batching._devices` is stubbed to one device, a one-device process's layout,
    which this (multi-device) test process does not otherwise have."""
    monkeypatch.setattr(batching, "_devices", lambda: jax.local_devices()[:1])
    monkeypatch.setattr(xla_flags, "cores", lambda: 1)
    scale = jnp.float32(0.7)
    assert not tiled(lambda m, s: batching.map_members(member_fn, m, s, tile=None), members, scale)
    assert tiled(lambda m, s: batching.map_members(member_fn, m, s, tile=4), members, scale)


@pytest.mark.skipif(len(jax.local_devices()) < 2, reason="needs two host devices")
def test_one_device_per_core_keeps_small_slices_whole(monkeypatch, members):
    monkeypatch.setattr(xla_flags, "cores", lambda: 2)
    scale = jnp.float32(0.7)

    def fn(m, s):
        return batching.map_members(member_fn, m, s, tile=8)  # 3 rows per device

    assert not tiled(fn, members, scale)
    got = jax.jit(fn)(members, scale)
    want = jax.vmap(member_fn, in_axes=(0, None))(members, scale)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-6)
