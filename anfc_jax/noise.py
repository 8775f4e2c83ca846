"""Simulated sensor noise: standard normal samples from explicit keys, cheap on any backend.

`sensor_noise(key, i)` is a pure function of (key, step): a counter-based stream of a 32-bit
integer hash, turned into normals by Box-Muller. It replaces `jax.random.normal(fold_in(key,
i), (4,))` (threefry: three 20-round blocks and four inverse error functions per step) in the
closed loop, where it was about as much arithmetic as the rest of the step.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.trig import sincos

Array = jax.Array


def _mix32(x: Array) -> Array:
    """A 32-bit integer finaliser with full avalanche ("lowbias32", C. Wellons' hash prospector:
    bias 0.17 of an ideal hash's 0.02 scale): x ^= x >> 16; x *= 0x7feb352d; x ^= x >> 15;
    x *= 0x846ca68b; x ^= x >> 16, in uint32 arithmetic."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def sensor_noise(key: Array, i: Array, dtype: Any) -> tuple[Array, ...]:
    """The four standard normal sensor-noise samples (q1, q2, q3, f_e) of step i, from `key`
    ((2,) uint32, shared, or (B, 2), one per scenario): a counter-based stream, u_c =
    mix(k0 ^ mix(k1 + 4 i + c)) for c = 0..3 as uniforms in (0, 1] (24 bits), two Box-Muller
    pairs (so the tails end at 5.8 standard deviations). Explicit keys, a pure function of
    (key, i), elementwise over the batch: about a
    third of the arithmetic of `jax.random.normal(fold_in(key, i), (4,))` (threefry), and not
    meant for anything but simulated sensor noise (not a cryptographic generator)."""
    k = jnp.asarray(key, jnp.uint32)
    k0, k1 = (k[0], k[1]) if k.ndim == 1 else (k[:, 0], k[:, 1])
    base = k1 + jnp.asarray(i, jnp.uint32) * jnp.uint32(4)
    u = [
        ((_mix32(k0 ^ _mix32(base + jnp.uint32(c))) >> 8) + 1).astype(dtype) * (2.0**-24)
        for c in range(4)
    ]
    out = []
    for a, b in ((u[0], u[1]), (u[2], u[3])):
        r = jnp.sqrt(-2.0 * jnp.log(a))
        sin_b, cos_b = sincos(2.0 * np.pi * b)
        out += [r * cos_b, r * sin_b]
    return tuple(out)
