"""`anfc_jax.trig.sincos` against NumPy's float64 sine and cosine, and its derivative."""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.trig import sincos

# (dtype, the span of angles over which the module promises 2 ulps of 1)
SPANS = [(np.float32, 1e4), (np.float64, 1e6)]


def _x64(dtype):
    """64-bit mode for a float64 case (`jax.enable_x64`), as it is for a float32 one."""
    return jax.enable_x64(True) if dtype == np.float64 else contextlib.nullcontext()


@pytest.mark.parametrize("dtype,span", SPANS)
def test_sincos_within_two_ulps_of_numpy_float64(dtype, span):
    rng = np.random.default_rng(7)
    eps = np.finfo(dtype).eps
    pieces = [rng.uniform(-s, s, 50_000) for s in (np.pi, 30.0, span)]
    # the quadrant boundaries k pi/2 and their neighbours, where the reduction switches branch
    k = np.arange(-40, 41)
    edges = (k * np.pi / 2)[:, None] + np.array([-1e-6, -1e-12, 0.0, 1e-12, 1e-6])
    x = np.concatenate(pieces + [edges.ravel()]).astype(dtype)
    with _x64(dtype):
        s, c = jax.jit(sincos)(jnp.asarray(x))
        s, c = np.asarray(s, np.float64), np.asarray(c, np.float64)
    assert s.dtype == c.dtype == np.float64  # cast above; the kernel ran in `dtype`
    xs = x.astype(np.float64)  # the exact value of each input
    assert np.max(np.abs(s - np.sin(xs))) <= 2 * eps
    assert np.max(np.abs(c - np.cos(xs))) <= 2 * eps
    assert np.max(np.abs(s * s + c * c - 1.0)) <= 4 * eps


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_sincos_keeps_dtype_shape_and_nan(dtype):
    with _x64(dtype):
        x = jnp.asarray([[np.nan, np.inf], [-np.inf, 0.0]], dtype)
        s, c = sincos(x)
        assert s.dtype == c.dtype == dtype and s.shape == c.shape == (2, 2)
        assert np.isnan(np.asarray(s)[[0, 0, 1], [0, 1, 0]]).all()
        assert np.isnan(np.asarray(c)[[0, 0, 1], [0, 1, 0]]).all()
        assert float(s[1, 1]) == 0.0 and float(c[1, 1]) == 1.0


@pytest.mark.parametrize("dtype,top", [(np.float32, 30), (np.float64, 300)])
def test_sincos_stays_bounded_and_finite_for_huge_angles(dtype, top):
    """Beyond the promised span the values are no longer the sine and cosine, but a finite
    angle never gives a non-finite or out-of-range value (a runaway angle stays harmless)."""
    mags = np.logspace(4, top, 3000)
    x = np.concatenate([mags, -mags, [np.finfo(dtype).max, -np.finfo(dtype).max]]).astype(dtype)
    with _x64(dtype):
        s, c = (np.asarray(v) for v in jax.jit(sincos)(jnp.asarray(x)))
    assert np.isfinite(s).all() and np.isfinite(c).all()
    assert np.abs(s).max() <= 1 + 4 * np.finfo(dtype).eps
    assert np.abs(c).max() <= 1 + 4 * np.finfo(dtype).eps


def test_sincos_other_dtypes_fall_back_to_jnp():
    x = jnp.asarray([0.3, 2.0, -5.0], jnp.bfloat16)
    s, c = sincos(x)
    assert s.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(s), np.asarray(jnp.sin(x)))
    np.testing.assert_array_equal(np.asarray(c), np.asarray(jnp.cos(x)))


def test_sincos_derivatives_are_cos_and_minus_sin():
    with jax.enable_x64(True):
        xs = np.linspace(-7.0, 7.0, 29)
        ds = jax.vmap(jax.grad(lambda x: sincos(x)[0]))(jnp.asarray(xs))
        dc = jax.vmap(jax.grad(lambda x: sincos(x)[1]))(jnp.asarray(xs))
        d2s = jax.vmap(jax.grad(jax.grad(lambda x: sincos(x)[0])))(jnp.asarray(xs))
        np.testing.assert_allclose(np.asarray(ds), np.cos(xs), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(dc), -np.sin(xs), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(d2s), -np.sin(xs), rtol=0, atol=1e-15)
        # and against central differences of the function itself
        h = 1e-6
        fd = (
            np.asarray(sincos(jnp.asarray(xs + h))[0]) - np.asarray(sincos(jnp.asarray(xs - h))[0])
        ) / (2 * h)
        np.testing.assert_allclose(np.asarray(ds), fd, rtol=0, atol=1e-8)
