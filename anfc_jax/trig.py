"""Sine and cosine together, vectorised: `sincos(x) -> (sin x, cos x)`.

XLA:CPU computes `jnp.sin` and `jnp.cos` element by element through a scalar routine: about
3-5 ns per element on the Xeon of benchmarks/RESULTS.md, five to ten times an `exp` or a
`log` (which it vectorises). The closed loop takes the sine and cosine of every joint angle,
of the reference's phase and, with noise, of the noisy angles and of Box-Muller's angle: this
was a third of a step. `sincos` is the textbook vectorisable form, pure elementwise
arithmetic that XLA fuses into the step's kernels:

- Cody-Waite reduction, r = x - k pi/2 with k = round(2x / pi) and pi/2 split in three parts, so
  that r lies in [-pi/4, pi/4] to within rounding (exact products for |k| < 2^16 in float32,
  2^26 in float64);
- the minimax polynomials of Cephes (S. Moshier) on [-pi/4, pi/4]: degree 7 (sine) and 8 (cosine)
  in float32, 13 and 14 in float64;
- the quadrant k mod 4 picks (s, c), (c, -s), (-s, -c) or (-c, s).

Accuracy, tested against NumPy in float64 (tests/test_trig.py): within 2 units in the last
place of the dtype's 1 for |x| <= 1e4 rad in float32, 1e6 rad in float64; the error grows
beyond as the fixed three-part reduction does (the closed loop's angles are a few radians;
a runaway arm is frozen long before), and from about 1e6 rad in float32 the values are only
bounded, no longer the sine and cosine (|sin|, |cos| <= 1 to rounding for every finite x up to
1e30). NaN and +-inf give NaN, as `jnp.sin` does.

`sin_cos(x, xp)` is the same for code written against either NumPy or `jax.numpy` (`xp`):
NumPy's own functions for NumPy.

Its derivative is defined (`jax.custom_jvp`) as d(sin, cos) = (cos, -sin) dx from the same
values, not the polynomials' own derivatives: exact to the same rounding, and reverse mode
stores nothing beyond the pair. Other dtypes (float16, bfloat16) use `jnp.sin` and `jnp.cos`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# pi/2 = P1 + P2 + P3: P1 and P2 with few significant bits, so k * P1 and k * P2 are exact.
_PIO2 = {
    np.dtype(np.float32): (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8),
    np.dtype(np.float64): (
        1.57079625129699707031e0,
        7.54978941586159635335e-8,
        5.39030285815811905290e-15,
    ),  # fmt: skip
}
# sin r = r + r^3 P(r^2), cos r = 1 - r^2 / 2 + r^4 Q(r^2) on [-pi/4, pi/4] (Cephes sinf/cosf,
# sin/cos), highest power first
_SIN = {
    np.dtype(np.float32): (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
    np.dtype(np.float64): (
        1.58962301576546568060e-10,
        -2.50507477628578072866e-8,
        2.75573136213857245213e-6,
        -1.98412698295895385996e-4,
        8.33333333332211858878e-3,
        -1.66666666666666307295e-1,
    ),  # fmt: skip
}
_COS = {
    np.dtype(np.float32): (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2),
    np.dtype(np.float64): (
        -1.13585365213876817300e-11,
        2.08757008419747316778e-9,
        -2.75573141792967388112e-7,
        2.48015872888517045348e-5,
        -1.38888888888730564116e-3,
        4.16666666666665929218e-2,
    ),  # fmt: skip
}


def _horner(z: Array, coefs: tuple[float, ...]) -> Array:
    acc = jnp.full_like(z, coefs[0])
    for c in coefs[1:]:
        acc = acc * z + c
    return acc


def _sincos(x: Array) -> tuple[Array, Array]:
    dtype = np.dtype(x.dtype)
    if dtype not in _PIO2:
        return jnp.sin(x), jnp.cos(x)
    p1, p2, p3 = _PIO2[dtype]
    k = jnp.round(x * (2.0 / np.pi))
    # |r| <= pi/4 up to the rounding of k (6e-4 rad at 1e4 rad in float32); the clip keeps sin
    # and cos bounded where the three-part reduction has lost all precision (|x| beyond ~1e6
    # in float32)
    r = jnp.clip(((x - k * p1) - k * p2) - k * p3, -0.8, 0.8)
    z = r * r
    s = r + r * z * _horner(z, _SIN[dtype])
    c = 1.0 - 0.5 * z + z * z * _horner(z, _COS[dtype])
    m = k - 4.0 * jnp.floor(k * 0.25)  # the quadrant, 0..3 (exact as a float)
    odd = (m == 1.0) | (m == 3.0)
    sin_x, cos_x = jnp.where(odd, c, s), jnp.where(odd, s, c)
    sin_x = jnp.where(m >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((m == 1.0) | (m == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """(sin x, cos x) of an array of angles (rad), elementwise, in its dtype (module docstring)."""
    return _sincos(jnp.asarray(x))


@sincos.defjvp
def _sincos_jvp(primals: tuple[Array], tangents: tuple[Array]) -> tuple:
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin_cos(x: Any, xp: Any = jnp) -> tuple[Any, Any]:
    """(sin x, cos x): `sincos` under `jax.numpy`, NumPy's own functions for `xp` = NumPy."""
    if xp is np:
        return np.sin(x), np.cos(x)
    return sincos(x)
