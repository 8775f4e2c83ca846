"""Vectorisable elementary functions and an XLA fusion fence for the closed loop's hot path.

XLA on CPU lowers `jnp.sin` and `jnp.cos` to scalar libm calls (8 calls per AVX vector) and, since
it counts them as cheap, copies them into every kernel that uses them. `sincos` computes both
with one range reduction and two short polynomials in plain arithmetic, which XLA vectorises:
Cody-Waite reduction by pi/2 and the minimax kernels of Cephes (float32) and fdlibm (float64), to
within a few ulp of the correctly rounded result for |x| < 1e5 rad in float64 and |x| < 1e4 rad in
float32 (the accuracy of the float32 reduction degrades slowly beyond).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# pi/2 split so that k * part is exact for the k that occur (Cody-Waite)
_PIO2_F32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_PIO2_F64 = (1.57079632673412561417e00, 6.07710050650619224932e-11, 2.02226624879595063154e-21)
# sin(r) = r + r^3 S(r^2), cos(r) = 1 - r^2 / 2 + r^4 C(r^2) on |r| <= pi/4
_SIN_F32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS_F32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
_SIN_F64 = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS_F64 = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def select(c: Array, x: Any, y: Any) -> Array:
    """`jnp.where(c, x, y)` for the hot path: a bare `lax.select` when the shapes and dtypes
    already agree (no nested jit, which costs tracing time per call), else `jnp.where`."""
    if isinstance(x, jax.Array | np.ndarray) and isinstance(y, jax.Array | np.ndarray):
        c = jnp.asarray(c)
        if x.dtype == y.dtype and x.shape == y.shape == c.shape and c.dtype == jnp.bool_:
            return jax.lax.select(c, x, y)
    return jnp.where(c, x, y)


def fast_max(a: Array, b: Array) -> Array:
    """max(a, b) as compare-and-select: two instructions where XLA's NaN-propagating maximum
    takes several (a NaN in `a` yields `b`; the hot path only compares finite logits)."""
    return select(a > b, a, b)


def tree_reduce(fn: Callable[[Array, Array], Array], xs: list[Array] | tuple[Array, ...]) -> Array:
    """fn-reduce a list pairwise (depth log2 n instead of n: shorter dependency chains)."""
    xs = list(xs)
    while len(xs) > 1:
        xs = [fn(xs[i], xs[i + 1]) if i + 1 < len(xs) else xs[i] for i in range(0, len(xs), 2)]
    return xs[0]


def clip(x: Array, lo: Any, hi: Any) -> Array:
    """`jnp.clip` as max then min (NaN stays NaN), without a nested jit."""
    return jnp.minimum(jnp.maximum(x, lo), hi)


def _horner(z: Array, coeffs: tuple[float, ...]) -> Array:
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = acc * z + c
    return acc


def sincos(x: Array) -> tuple[Array, Array]:
    """(sin x, cos x) for a floating-point array x (rad), in elementwise arithmetic only."""
    return sincos_reduced(*reduce_pio2(x))


def reduce_pio2(x: Array) -> tuple[Array, Array]:
    """x = r + q pi/2 + 2 pi m with |r| <= pi/4, q in {0, 1, 2, 3} (as floats): (r, q)."""
    x = jnp.asarray(x)
    pio2 = _PIO2_F64 if x.dtype == jnp.float64 else _PIO2_F32
    k = jax.lax.round(x * (2.0 / np.pi), jax.lax.RoundingMethod.TO_NEAREST_EVEN)
    r = ((x - k * pio2[0]) - k * pio2[1]) - k * pio2[2]
    return r, k - 4.0 * jnp.floor(k * 0.25)


def sincos_reduced(r: Array, q: Array) -> tuple[Array, Array]:
    """(sin x, cos x) from `reduce_pio2`'s (r, q)."""
    f64 = r.dtype == jnp.float64
    z = r * r
    s = r + r * z * _horner(z, _SIN_F64 if f64 else _SIN_F32)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _COS_F64 if f64 else _COS_F32)
    # quadrant q: (sin, cos) = (s, c), (c, -s), (-s, -c), (-c, s)
    swap = (q == 1.0) | (q == 3.0)
    sin_x = select(swap, c, s)
    cos_x = select(swap, s, c)
    sin_x = select(q >= 2.0, -sin_x, sin_x)
    cos_x = select((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


def fence(on: Array, fn: Callable[..., Any], *args: Any) -> Any:
    """fn(*args), computed once per step: its outputs are materialised for every consumer.

    XLA on CPU has no multi-output fusion: every value used by several kernels of the step is
    either stored once or, when XLA counts it as cheap, recomputed inside each of them (for the
    closed loop's sliding vector or memberships, dozens of times per step). A conditional is a
    fusion boundary, so `fence` runs fn inside `lax.cond(on, ...)`. `on` must be true at run time
    (e.g. `dt > 0`) and not batched; when it is batched the cond becomes a select: same result.
    """
    # trace fn once; the branch replays its jaxpr (primitives only, far cheaper to re-trace
    # than fn's numpy-level code), and the false branch needs only the output shapes
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    out_tree = jax.tree_util.tree_structure(out_shape)
    replay = jax_core.jaxpr_as_fun(closed)

    def true_branch(*a: Any) -> Any:
        return jax.tree_util.tree_unflatten(out_tree, replay(*jax.tree_util.tree_leaves(a)))

    def zeros(*_: Any) -> Any:
        return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)

    return jax.lax.cond(on, true_branch, zeros, *args)


def unfenced(fn: Callable[..., Any], *args: Any) -> Any:
    """fn(*args): the no-op `fencer`."""
    return fn(*args)


def fencer(on: Array | None) -> Callable[..., Any]:
    """`fz(fn, *args)` that fences with predicate `on`, or just calls fn when `on` is None."""
    if on is None:
        return unfenced
    return lambda fn, *args: fence(on, fn, *args)
