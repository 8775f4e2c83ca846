"""Contact model, Stribeck friction, stiffness estimate and the fuzzy layer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import anfc_jax as anfc
from anfc_jax import surface
from anfc_jax.controllers import fuzzy
from anfc_jax.surface import stribeck_coefficient

SURF = anfc.SurfaceParams()


def test_no_normal_force_out_of_contact():
    x3 = jnp.array([1e-6, 1e-3, 0.5, 0.0])
    for v3 in (-1.0, 0.0, 1.0):
        np.testing.assert_array_equal(surface.normal_force(SURF, x3, jnp.full_like(x3, v3)), 0.0)


def test_normal_force_in_contact_is_spring_plus_damping_and_never_pulls():
    f = surface.normal_force(SURF, jnp.array(-1e-3), jnp.array(0.0))
    np.testing.assert_allclose(f, 10.0, rtol=1e-5)
    f = surface.normal_force(SURF, jnp.array(-1e-3), jnp.array(-0.1))  # moving in: more force
    np.testing.assert_allclose(f, 10.0 + 20.0 * 0.1, rtol=1e-5)
    # leaving fast: damping would pull, the unilateral contact gives zero instead
    assert float(surface.normal_force(SURF, jnp.array(-1e-3), jnp.array(5.0))) == 0.0


def test_stribeck_stiction_above_dynamic_with_negative_slope_at_low_speed():
    mu0 = float(stribeck_coefficient(SURF, jnp.array(0.0)))
    mu_fast = float(stribeck_coefficient(SURF, jnp.array(10.0)))
    np.testing.assert_allclose(mu0, SURF.g0 + SURF.g1, rtol=1e-6)
    np.testing.assert_allclose(mu_fast, SURF.g0 + SURF.g2, rtol=1e-3)
    assert mu0 > mu_fast
    slope = jax.grad(lambda v: stribeck_coefficient(SURF, v))(jnp.array(0.01))
    assert slope < 0  # the Stribeck effect
    assert jax.grad(lambda v: stribeck_coefficient(SURF, v))(jnp.array(3.0)) > 0  # rising again


def test_friction_opposes_motion_and_scales_with_normal_force():
    v1, v2 = jnp.array(0.3), jnp.array(-0.4)
    fs1, fs2 = surface.stribeck_friction(SURF, v1, v2, jnp.array(10.0))
    assert float(fs1 * v1 + fs2 * v2) > 0  # f_s along v, so the force on the tip (-f_s) opposes
    mag = float(jnp.hypot(fs1, fs2))
    np.testing.assert_allclose(
        mag, float(stribeck_coefficient(SURF, jnp.array(0.5))) * 10.0, rtol=1e-3
    )
    g1, g2 = surface.stribeck_friction(SURF, v1, v2, jnp.array(20.0))
    np.testing.assert_allclose([g1, g2], [2 * fs1, 2 * fs2], rtol=1e-5)


def test_stiffness_estimate_guarded():
    kw = dict(min_penetration=2e-4, min_force=1.0, k_min=100.0, k_max=1e7)
    est = surface.stiffness_estimate(jnp.array(5e3), jnp.array(10.0), jnp.array(1e-3), **kw)
    np.testing.assert_allclose(est, 1e4, rtol=1e-5)
    for f, pen in ((10.0, 0.0), (0.0, 1e-3), (0.0, 0.0), (10.0, -1e-3)):
        held = surface.stiffness_estimate(jnp.array(5e3), jnp.array(f), jnp.array(pen), **kw)
        assert float(held) == 5e3
    grad = jax.grad(lambda p: surface.stiffness_estimate(jnp.array(5e3), jnp.array(10.0), p, **kw))(
        0.0
    )
    assert np.isfinite(grad)


def test_firing_strengths_sum_to_one_and_stay_finite_for_extreme_inputs():
    c, w = jnp.array([-1.0, 0.0, 1.0]), jnp.array([0.1, 0.1, 0.1])
    norm_c, norm_w = jnp.array([0.5, 1.0, 1.5]), jnp.array([0.25, 0.25, 0.25])
    for x in (0.0, 0.3, -7.0, 1e4, -1e30, 3e38):
        mu_s = fuzzy.normalised_memberships(jnp.array(x), c, w)
        mu_n = fuzzy.normalised_memberships(jnp.array(abs(x)), norm_c, norm_w)
        eta = fuzzy.grid_firing_strengths(mu_s, mu_n)
        assert eta.shape == (9,)
        assert np.all(np.isfinite(eta))
        np.testing.assert_allclose(float(eta.sum()), 1.0, rtol=1e-6)
    # far out, the nearest set takes the whole weight
    np.testing.assert_allclose(fuzzy.normalised_memberships(jnp.array(1e4), c, w), [0, 0, 1])


def test_grid_inference_equals_explicit_product_rule():
    """eq. (25): sum_j1 sum_j2 mu_j1 mu_j2 y / sum mu_j1 mu_j2, written out directly."""
    rng = np.random.default_rng(1)
    c1, w1 = np.array([0.5, 1.0, 1.5]), np.array([0.3, 0.2, 0.4])
    c2, w2 = np.array([-0.2, 0.0, 0.2]), np.array([0.1, 0.15, 0.1])
    y = rng.normal(size=9)
    for _ in range(5):
        a, b = rng.uniform(0.4, 1.6), rng.uniform(-0.3, 0.3)
        mu_a = np.exp(-0.5 * ((a - c1) / w1) ** 2)
        mu_b = np.exp(-0.5 * ((b - c2) / w2) ** 2)
        num = sum(mu_b[i] * mu_a[j] * y[3 * i + j] for i in range(3) for j in range(3))
        den = sum(mu_b[i] * mu_a[j] for i in range(3) for j in range(3))
        eta = fuzzy.grid_firing_strengths(
            fuzzy.normalised_memberships(jnp.array(b), c2, w2),
            fuzzy.normalised_memberships(jnp.array(a), c1, w1),
        )
        np.testing.assert_allclose(
            float(fuzzy.defuzzify(jnp.asarray(y), eta)), num / den, rtol=1e-4
        )
