"""Curved and tilted surfaces, and the controller's nominal surface frame."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc
from anfc_jax import plant
from anfc_jax.arm import inverse_kinematics, jacobian_inverse_apply, kinematics, tip_velocity
from anfc_jax.catalogue import SURFACE_CASES, surface_scenario
from anfc_jax.scenario import stack_scenarios
from anfc_jax.surface import (
    SurfaceContact,
    contact_tip_force,
    depth_and_normal,
    stribeck_coefficient,
    surface_height,
)

DEG = np.pi / 180.0
ARM = anfc.ArmParams()


# --------------------------------------------------------------- the shapes, by hand (NumPy)


def _shape(kind: str) -> tuple[anfc.SurfaceParams, np.ndarray, np.ndarray]:
    """A surface, a point p on it near the workspace and its unit outward normal, computed here
    independently of `anfc_jax.surface`."""
    if kind == "plane":
        s = anfc.SurfaceParams(kind="plane", tilt=0.2, azimuth=0.7, offset=0.05)
        n = np.array([np.sin(0.2) * np.cos(0.7), np.sin(0.2) * np.sin(0.7), np.cos(0.2)])
        x1, x2 = 0.9, 0.3
        # n . (p - (0, 0, offset)) = 0
        p = np.array([x1, x2, 0.05 - (n[0] * x1 + n[1] * x2) / n[2]])
        return s, p, n
    if kind in ("sphere", "sphere_concave"):
        concave = kind == "sphere_concave"
        c = np.array([0.8, 0.2, 2.0 if concave else -2.0])
        s = anfc.SurfaceParams(kind="sphere", concave=concave, centre=tuple(c), shape_radius=2.1)
        u = np.array([0.1, 0.05, -1.0 if concave else 1.0])
        u /= np.linalg.norm(u)
        p = c + 2.1 * u
        return s, p, (-u if concave else u)
    if kind in ("cylinder", "cylinder_concave"):
        concave = kind == "cylinder_concave"
        c = np.array([0.0, 0.1, 3.0 if concave else -3.0])
        az = 0.4
        s = anfc.SurfaceParams(kind="cylinder", concave=concave, centre=tuple(c),
                               shape_radius=3.05, azimuth=az)  # fmt: skip
        axis = np.array([np.cos(az), np.sin(az), 0.0])
        perp = np.array([-np.sin(az), np.cos(az), 0.0])  # horizontal, normal to the axis
        u = 0.1 * perp + np.array([0.0, 0.0, -1.0 if concave else 1.0])
        u /= np.linalg.norm(u)
        p = c + 0.9 * axis + 3.05 * u  # a point 0.9 m along the axis
        return s, p, (-u if concave else u)
    assert kind == "wavy"
    a, k, az = 0.01, 10.0, 0.3
    s = anfc.SurfaceParams(kind="wavy", amplitude=a, wavenumber=k, azimuth=az, offset=0.02)
    x1, x2 = 0.95, 0.2
    u = np.cos(az) * x1 + np.sin(az) * x2
    g = a * k * np.cos(k * u) * np.array([np.cos(az), np.sin(az)])  # grad h
    n = np.array([-g[0], -g[1], 1.0]) / np.sqrt(1.0 + g @ g)
    return s, np.array([x1, x2, 0.02 + a * np.sin(k * u)]), n


KINDS = ("plane", "sphere", "sphere_concave", "cylinder", "cylinder_concave", "wavy")


def _tip_state(x: np.ndarray, v: np.ndarray) -> tuple[tuple, tuple]:
    """Joint angles and rates that put the tip at x (m) with velocity v (m/s)."""
    q = inverse_kinematics(ARM, jnp.asarray(x, jnp.float32))
    q = (q[0], q[1], q[2])
    qd = jacobian_inverse_apply(ARM, kinematics(ARM, *q), *map(jnp.float32, v))
    return q, qd


@pytest.mark.parametrize("kind", KINDS)
def test_static_press_gives_k_depth_along_the_true_normal(kind):
    """The tip pressed a known depth d into the surface along its normal, at rest: the contact
    force on the tip is k d along the normal (eq. 8), and there is no friction."""
    surface, p, n = _shape(kind)
    d = 1.0e-3
    q, qd = _tip_state(p - d * n, np.zeros(3))
    c = plant.contact(ARM, surface, q, qd)
    x, f_e, con = c.x, c.f_e, c.local
    assert isinstance(con, SurfaceContact)
    np.testing.assert_allclose(np.asarray(x), p - d * n, atol=2e-6)
    np.testing.assert_allclose(float(con.depth), d, rtol=3e-3)
    # the height field's normal is taken at the tip's (x1, x2), d n1 away from p's: a first-order
    # error of curvature * d * n1 ~ 1e-4
    tol = 2e-4 if kind == "wavy" else 1e-5
    np.testing.assert_allclose(np.asarray(con.normal), n, atol=tol)
    np.testing.assert_allclose(float(f_e), float(surface.stiffness) * d, rtol=3e-3)
    force = np.asarray(contact_tip_force(f_e, con))
    np.testing.assert_allclose(force, float(f_e) * n, atol=10 * tol)
    # off the surface: no force
    q_out, _ = _tip_state(p + 2e-3 * n, np.zeros(3))
    assert float(plant.contact(ARM, surface, q_out, qd).f_e) == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_friction_lies_in_the_tangent_plane_against_the_sliding_velocity(kind):
    """Sliding at 0.2 m/s in the tangent plane: the force on the tip is f_e n minus eq. (9)'s
    friction, which is tangent to the surface, opposite the velocity, of the Stribeck size."""
    surface, p, n = _shape(kind)
    d = 1.0e-3
    w = np.cross(n, [0.3, -1.0, 0.2])
    v = 0.2 * w / np.linalg.norm(w)  # tangential
    q, qd = _tip_state(p - d * n, v)
    c = plant.contact(ARM, surface, q, qd)
    v_tip, f_e, con = c.v, c.f_e, c.local
    np.testing.assert_allclose(np.asarray(v_tip), v, atol=1e-5)
    friction = np.asarray(contact_tip_force(f_e, con)) - float(f_e) * np.asarray(con.normal)
    assert abs(friction @ n) < 1e-4 * np.linalg.norm(friction)  # in the tangent plane
    cos = friction @ v / (np.linalg.norm(friction) * np.linalg.norm(v))
    assert cos < -0.9999  # opposite the sliding velocity
    speed = 0.2
    mag = float(stribeck_coefficient(surface, speed)) * float(f_e)
    mag *= speed / np.sqrt(speed**2 + float(surface.velocity_width) ** 2)
    np.testing.assert_allclose(np.linalg.norm(friction), mag, rtol=1e-3)
    # f_e stays k d: the sliding is tangential, the damping term sees no normal velocity
    np.testing.assert_allclose(float(f_e), float(surface.stiffness) * d, rtol=3e-3)


def test_the_initial_state_is_pressed_onto_the_true_surface_along_its_normal():
    for name in ("tilted_5deg", "sphere_concave", "cylinder_convex", "wavy"):
        sc = surface_scenario(name)
        st = plant.initial_state(sc)
        kin = kinematics(sc.arm, *st.q)
        c = plant.contact(sc.arm, sc.surface, st.q, st.qd)
        x, f_e = c.x, c.f_e
        np.testing.assert_allclose(float(f_e), float(sc.force), rtol=5e-3, err_msg=name)
        np.testing.assert_allclose([float(x[0]), float(x[1])], [1.0, 0.0], atol=2e-4)
        assert float(jnp.abs(jnp.stack(tip_velocity(sc.arm, kin, *st.qd))).max()) == 0.0


# ------------------------------------------------------------- closed loop on tilted planes

PLANES = [(0.0, 0.0), (3.0, 0.0), (3.0, 0.05), (3.0, 0.1), (1.0, 0.0)]  # (tilt, error), deg
SHORT = dict(duration=3.0, transient=1.0)


@pytest.fixture(scope="module")
def plane_runs():
    batch = stack_scenarios([
        anfc.Scenario(surface=anfc.SurfaceParams(kind="plane", tilt=t * DEG), tilt_error=e * DEG)
        for t, e in PLANES
    ])  # fmt: skip
    key = jax.random.PRNGKey(0)
    return {c: anfc.simulate_batch(batch, c, key=key, **SHORT) for c in ("anfc", "ctm")}, batch


def _m(runs, c, i, name):
    return float(np.asarray(runs[c].metrics[name])[i])


def test_a_plane_with_zero_tilt_equals_the_flat_default(plane_runs):
    runs, _ = plane_runs
    flat = anfc.simulate(anfc.Scenario(), "anfc", key=jax.random.PRNGKey(0), **SHORT)
    r = runs["anfc"]
    np.testing.assert_allclose(np.asarray(r.x[0]), np.asarray(flat.x), atol=2e-6)
    np.testing.assert_allclose(np.asarray(r.f_e[0]), np.asarray(flat.f_e), atol=2e-3)
    np.testing.assert_allclose(np.asarray(r.x_des[0]), np.asarray(flat.x_des), atol=1e-7)
    for name in ("rms_position_error", "rms_force_error"):
        # batched against single, plane against flat code: float32 rounding above the floors
        assert_metrics_close(_m(runs, "anfc", 0, name), float(flat.metrics[name]), name,
                             rtol=1e-3)  # fmt: skip


def test_both_controllers_track_a_tilted_plane_with_the_exact_model(plane_runs):
    """The paper's thresholds (tests/test_paper_claims.py) on a 3 deg plane for the ANFC; the
    computed-torque baseline holds the position threshold on 1 deg, and its force error grows
    with the tilt (it has no friction compensation, and on a tilted plane the friction along the
    path has a component in the arm's vertical plane, coupled into the normal channel)."""
    runs, _ = plane_runs
    for i in (1, 4):
        assert not bool(_m(runs, "anfc", i, "diverged"))
        assert _m(runs, "anfc", i, "rms_position_error") < 5e-3
        assert _m(runs, "anfc", i, "rms_force_error") < 0.5
        assert _m(runs, "anfc", i, "contact_loss_fraction") == 0.0
    assert _m(runs, "ctm", 4, "rms_position_error") < 5e-3
    f = [_m(runs, "ctm", i, "rms_force_error") for i in (0, 4, 1)]  # 0, 1, 3 deg
    assert f[0] < f[1] < f[2]


def test_the_force_error_grows_with_the_tilt_error(plane_runs):
    runs, _ = plane_runs
    f = [_m(runs, "anfc", i, "rms_force_error") for i in (1, 2, 3)]  # errors 0, 0.05, 0.1 deg
    assert f[0] < f[1] < f[2]
    assert f[2] > 2 * f[0]


def test_recorded_desired_point_is_on_the_true_surface_at_the_force_depth(plane_runs):
    runs, batch = plane_runs
    r = runs["anfc"]
    i = 3  # tilt 3 deg, model 0.1 deg wrong: x_des follows the true surface, not the model
    surface = jax.tree_util.tree_map(lambda a: a[i], batch.surface)
    xd = np.asarray(r.x_des[i, ::100])
    depth, n = depth_and_normal(surface, tuple(jnp.asarray(xd[:, j]) for j in range(3)))
    np.testing.assert_allclose(np.asarray(depth), 10.0 / 1e4, rtol=1e-3)
    # and the tip stays near it: the recorded error is tangential, the normal gap is ~ f_e / k
    x = np.asarray(r.x[i, ::100])
    e = xd - x
    n = np.stack([np.asarray(c) for c in n], axis=-1)
    tangential = np.linalg.norm(e - (e * n).sum(-1, keepdims=True) * n, axis=-1)
    assert tangential[20:].max() < 5e-3


# ---------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: anfc.SurfaceParams(kind="torus"), "SurfaceParams.kind"),
        (lambda: anfc.SurfaceParams(kind="plane", tilt=1.5), "SurfaceParams.tilt"),
        (lambda: anfc.SurfaceParams(kind="sphere", shape_radius=0.0), "SurfaceParams.shape_radius"),
        (lambda: anfc.SurfaceParams(kind="plane", concave=True), "SurfaceParams.concave"),
        (lambda: anfc.SurfaceParams(kind="wavy", amplitude=0.2), "SurfaceParams.amplitude"),
        (lambda: anfc.SurfaceParams(kind="wavy", amplitude=0.05, wavenumber=20.0),
         "SurfaceParams.amplitude \\* wavenumber"),
        (lambda: anfc.SurfaceParams(offset=float("nan")), "SurfaceParams.offset"),
        (lambda: anfc.Scenario(tilt_error=0.8), "Scenario.tilt_error"),
        (lambda: anfc.Scenario(radius_error=0.1), "Scenario.radius_error"),
        (lambda: anfc.Scenario(offset_error=0.5), "Scenario.offset_error"),
        (lambda: anfc.Scenario(surface=anfc.SurfaceParams(kind="wavy"), tilt_error=0.01),
         "Scenario.tilt_error"),
        (lambda: anfc.Scenario(surface=anfc.SurfaceParams(kind="sphere", shape_radius=1.0),
                               radius_error=-0.99), "Scenario.radius_error"),
        (lambda: surface_scenario("moon"), "scenario name"),
    ],
)  # fmt: skip
def test_bad_surface_fields_raise_value_error_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as err:
        make()
    assert "allowed" in str(err.value)


def test_a_controller_without_a_surface_frame_is_refused_before_tracing():
    from anfc_jax.controllers import ANFC, ControllerKind

    user = ControllerKind(name="user_anfc", gains_cls=anfc.AnfcGains, presets={"d": anfc.AnfcGains},
                          controller=ANFC.controller)  # fmt: skip
    with pytest.raises(ValueError, match="does not support a non-flat surface") as err:
        anfc.simulate(surface_scenario("wavy"), user, gains=anfc.AnfcGains(), duration=0.01)
    assert "allowed" in str(err.value) and "anfc" in str(err.value)


def test_surface_kinds_do_not_stack_and_flat_with_a_tilt_is_a_plane():
    with pytest.raises(ValueError, match="surface.kind"):
        stack_scenarios([anfc.Scenario(), surface_scenario("wavy")])
    assert anfc.SurfaceParams(tilt=0.1).kind == "plane"
    assert anfc.Scenario(tilt_error=0.01).surface.kind == "plane"
    assert anfc.Scenario().surface.kind == "flat"
    for name in SURFACE_CASES:  # every named case builds, its model anchored at the start
        sc = surface_scenario(name)
        nom = sc.nominal_surface()
        p = (1.0, 0.0, surface_height(sc.surface, 1.0, 0.0))  # the true surface at the start
        assert float(depth_and_normal(sc.surface, p)[0]) == pytest.approx(0.0, abs=1e-6)
        assert float(depth_and_normal(nom, p)[0]) == pytest.approx(0.0, abs=1e-6), name
    sc = dataclasses.replace(surface_scenario("tilted_5deg"), tilt_error=0.02)
    assert float(sc.nominal_surface().tilt) == pytest.approx(5 * DEG + 0.02)
