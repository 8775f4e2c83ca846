"""Paths, desired-force profiles and the singularity-robust Jacobian inverse."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anfc_jax as anfc
from anfc_jax import arm as arm_mod
from anfc_jax import paths, plant
from anfc_jax.catalogue import PATH_CASES, path_scenario
from anfc_jax.paths import ForceProfile, PathSpec
from anfc_jax.reference import circle_reference

SHAPES = {
    "figure_eight": PathSpec(kind="figure_eight", a=0.2, b=0.3, angle=0.4),
    "rounded_rectangle": PathSpec(kind="rounded_rectangle", a=0.15, b=0.25, exponent=4.0),
    "superellipse_2.5": PathSpec(kind="rounded_rectangle", a=0.2, b=0.1, exponent=2.5),
    "strokes": PathSpec(kind="strokes", a=0.2, angle=1.2, blend=0.3),
    "fourier": PathSpec(
        kind="fourier",
        fourier_cos=((0.1, 0.02), (0.03, -0.01), (0.0, 0.01)),
        fourier_sin=((0.0, 0.12), (-0.02, 0.0), (0.01, 0.0)),
    ),
}


@pytest.mark.parametrize("name", list(SHAPES))
def test_path_time_derivatives_agree_with_jvp(name):
    """xd_d and xdd_d of `paths.reference` against forward-mode derivatives of x_d and xd_d in t,
    through the ramp-in (t < 1 s) and after it."""
    sc = anfc.Scenario(path=SHAPES[name], angular_speed=1.3, ramp_time=1.0)

    def x_d(t):
        return jnp.stack(paths.reference(sc, t).x_d)

    def xd_d(t):
        return jnp.stack(paths.reference(sc, t).xd_d)

    @jax.jit
    def check(t):
        ref = paths.reference(sc, t)
        _, dx = jax.jvp(x_d, (t,), (jnp.ones_like(t),))
        _, ddx = jax.jvp(xd_d, (t,), (jnp.ones_like(t),))
        return jnp.stack(ref.xd_d), dx, jnp.stack(ref.xdd_d), ddx

    # phases off the strokes' turnarounds (multiples of pi), where floor() has no derivative
    for t in (0.3, 0.77, 1.6, 3.1, 5.9):
        v, v_ad, a, a_ad = (np.asarray(z) for z in check(jnp.float32(t)))
        np.testing.assert_allclose(v, v_ad, rtol=1e-4, atol=1e-5, err_msg=f"{name} t={t}")
        np.testing.assert_allclose(a, a_ad, rtol=1e-3, atol=1e-4, err_msg=f"{name} t={t}")


def test_phase_derivatives_agree_with_finite_differences():
    """c'(phi) and c''(phi) of every shape against central differences of c (NumPy, float64),
    over a whole lap, including the strokes' turnarounds (velocity and acceleration continuous
    and zero there)."""
    h = 1e-5
    phi = np.linspace(0.05, 2 * np.pi - 0.05, 200)
    for name, spec in SHAPES.items():
        p, terms = paths.shape_params(spec, lead=False)
        p = {k: np.asarray(v, np.float64) for k, v in p.items()}
        terms = [tuple(np.asarray(c, np.float64) for c in t) for t in terms]

        def c(x, spec=spec, p=p, terms=terms):
            return np.stack(paths.shape_point(spec.kind, p, terms, x, np)[0])

        _, d1, d2 = (np.stack(z) for z in paths.shape_point(spec.kind, p, terms, phi, np))
        fd1 = (c(phi + h) - c(phi - h)) / (2 * h)
        fd2 = (c(phi + h) - 2 * c(phi) + c(phi - h)) / h**2
        np.testing.assert_allclose(d1, fd1, atol=1e-8, err_msg=name)
        np.testing.assert_allclose(d2, fd2, atol=1e-4, err_msg=name)
    spec = SHAPES["strokes"]
    p, terms = paths.shape_params(spec, lead=False)
    turn = np.array([np.pi, 2 * np.pi])
    for side in (-1e-9, 1e-9):
        _, d1, d2 = paths.shape_point("strokes", p, terms, turn + side, np)
        np.testing.assert_allclose(np.stack(d1 + d2), 0.0, atol=1e-6)


def test_default_path_is_the_circle_reference_and_starts_at_r_0():
    sc = anfc.Scenario()
    t = jnp.linspace(0.0, 10.0, 101)
    a = paths.reference(sc, t)
    b = circle_reference(t, sc.radius, sc.angular_speed, sc.ramp_time, sc.force)
    for u, w in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(w))
    x1, x2 = paths.start_point(sc)
    assert float(x1) == float(sc.radius) and float(x2) == 0.0


def test_every_named_scenario_starts_at_rest_on_its_path():
    for name in PATH_CASES:
        sc = path_scenario(name)
        state = plant.initial_state(sc)
        x = np.asarray(arm_mod.forward_kinematics(sc.arm, jnp.stack(state.q)))
        x0 = np.asarray(paths.reference(sc, jnp.float32(0.0)).x_d)
        np.testing.assert_allclose(x[:2], x0, atol=2e-6, err_msg=name)
        np.testing.assert_allclose(x[2], -float(sc.force) / float(sc.surface.stiffness), atol=2e-6)
        assert np.all(np.asarray(state.qd) == 0.0)
        np.testing.assert_allclose(np.asarray(paths.reference(sc, jnp.float32(0.0)).xd_d), 0.0)


def test_force_profiles_are_what_they_say():
    t = np.linspace(0.0, 10.0, 2001)  # 5 ms apart
    force = 10.0
    steps = ForceProfile(kind="steps", times=(4.0, 7.0), levels=(15.0, 7.0))
    f = np.asarray(paths.desired_force(steps, force, jnp.asarray(t)))
    want = np.where(t < 4.0, 10.0, np.where(t < 7.0, 15.0, 7.0))
    np.testing.assert_array_equal(f, want.astype(np.float32))
    smooth = dataclasses.replace(steps, rise_time=0.5)
    f = np.asarray(paths.desired_force(smooth, force, jnp.asarray(t)), np.float64)
    np.testing.assert_allclose(f[(t <= 4.0)], 10.0)
    np.testing.assert_allclose(f[(t >= 4.5) & (t <= 7.0)], 15.0, rtol=1e-6)
    np.testing.assert_allclose(f[t >= 7.5], 7.0, rtol=1e-6)
    np.testing.assert_allclose(f[np.isclose(t, 4.25)], 12.5, rtol=1e-6)  # half way up
    slope = np.abs(np.diff(f)) / np.diff(t)
    assert slope.max() <= 1.5 * 8.0 / 0.5 * 1.001  # 1.5 |jump| / rise_time, the larger jump
    ramp = ForceProfile(kind="ramp", times=(3.0, 5.0, 8.0), levels=(10.0, 20.0, 12.0))
    f = np.asarray(paths.desired_force(ramp, force, jnp.asarray(t)))
    want = np.interp(t, [0.0, 3.0, 5.0, 8.0], [10.0, 10.0, 20.0, 12.0])
    np.testing.assert_allclose(f, want, rtol=1e-6)
    # in a scenario: the reference carries it, f_d(0) is Scenario.force
    sc = anfc.Scenario(force=force, force_profile=ramp)
    assert float(paths.reference(sc, jnp.float32(0.0)).f_d) == force
    np.testing.assert_allclose(float(paths.reference(sc, jnp.float32(4.0)).f_d), 15.0, rtol=1e-6)


def test_reach_check_refuses_a_path_outside_the_annulus_naming_the_field():
    far = PathSpec(kind="figure_eight", center_x=0.9, a=0.2, b=0.1)  # u up to 1.1 m
    with pytest.raises(ValueError, match=r"Scenario\.path \(figure_eight\).*out of reach"):
        anfc.Scenario(path=far)
    near = PathSpec(kind="strokes", center_x=0.25, a=0.2)  # inside |l2 - l3| = 0.5 m
    with pytest.raises(ValueError, match=r"Scenario\.path \(strokes\) spans 0.05"):
        anfc.Scenario(path=near)
    with pytest.raises(ValueError, match=r"Scenario\.radius"):
        anfc.Scenario(radius=1.09)
    # near the boundary when asked for explicitly
    anfc.Scenario(radius=1.09, path=PathSpec(reach_margin=0.005))
    edge = PathSpec(kind="strokes", center_x=0.9499, a=0.1499, reach_margin=1e-4)
    anfc.Scenario(path=edge)
    with pytest.raises(ValueError, match=r"PathSpec.reach_margin = 0.0001"):
        anfc.Scenario(path=dataclasses.replace(edge, a=0.1501))
    # a Fourier circle of radius 0.2 about (0.8, 0): 0.6 to 1.0 m (independent of the grid)
    lo, hi = paths.path_radius_range(PathSpec(kind="fourier"))
    np.testing.assert_allclose([lo, hi], [0.6, 1.0], rtol=1e-6)
    # a stack built field by field (as a sweep does), one member out of reach
    base = anfc.Scenario(path=PathSpec(kind="rounded_rectangle", a=0.2, b=0.2))
    stacked = jax.tree_util.tree_map(lambda a: np.stack([a, a]), base)
    with pytest.raises(ValueError, match=r"Scenario\.path \(rounded_rectangle\)"):
        dataclasses.replace(
            stacked, path=dataclasses.replace(stacked.path, center_x=np.array([0.8, 0.95]))
        )


def test_waypoint_fit_interpolates_and_is_smooth():
    ang = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    pts = np.stack([0.8 + 0.2 * np.cos(ang) + 0.03 * np.cos(3 * ang), 0.2 * np.sin(ang)], 1)
    spec = paths.fourier_from_waypoints(pts, 3)  # N = 2K + 1: exact interpolation
    chords = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    phi = 2 * np.pi * np.concatenate([[0.0], np.cumsum(chords)[:-1]]) / chords.sum()
    p, terms = paths.shape_params(spec, lead=False)
    x = np.stack(paths.shape_point("fourier", p, terms, phi, np)[0], 1)
    np.testing.assert_allclose(x, pts, atol=1e-6)
    with pytest.raises(ValueError, match="n_harmonics"):
        paths.fourier_from_waypoints(pts, 4)


def test_dls_inverse_is_exact_away_from_singularities_and_bounded_near_them():
    arm = anfc.ArmParams()
    rng = np.random.default_rng(3)
    v = rng.normal(size=3).astype(np.float32)
    # away: |s3| >= 0.1 and rho >= 0.11 m: the exact inverse (np.linalg.solve, float64)
    for q in ([0.3, 0.2, -1.0], [-2.0, -0.4, -0.3], [1.0, 0.5, -2.5]):
        k = arm_mod.kinematics(arm, *jnp.asarray(q, jnp.float32))
        got = np.asarray(arm_mod.jacobian_inverse_apply(arm, k, *v))
        want = np.linalg.solve(np.asarray(arm_mod.jacobian(arm, jnp.asarray(q)), np.float64), v)
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)
    # near: the elbow within 0.006 deg of straight, the tip 0.1 mm from the waist axis
    lam = arm_mod.DLS_DAMPING
    for q3 in (-1e-4, 0.0):
        k = arm_mod.kinematics(arm, *jnp.asarray([0.3, 0.2, q3], jnp.float32))
        dls = np.asarray(arm_mod.jacobian_inverse_apply(arm, k, *v))
        exact = np.asarray(arm_mod.jacobian_inverse_apply(arm, k, *v, damping=0.0))
        assert np.all(np.isfinite(dls))
        # |qd1| = rho |v_t| / rho^2 (waist, undamped here) and the planar block <= |v| / (2 lam)
        assert np.linalg.norm(dls[1:]) <= np.linalg.norm(v) / (2 * lam) * 1.001
        assert not np.all(np.isfinite(exact)) or np.linalg.norm(exact[1:]) > 1e3
    shoulder = anfc.ArmParams(l2=0.55, l3=0.55)
    q = arm_mod.inverse_kinematics(shoulder, jnp.asarray([1e-4, 0.0, 0.3]))  # 0.1 mm off the axis
    k = arm_mod.kinematics(shoulder, *q)
    assert float(k.rho) < 1e-3
    dls = np.asarray(arm_mod.jacobian_inverse_apply(shoulder, k, *v))
    exact = np.asarray(arm_mod.jacobian_inverse_apply(shoulder, k, *v, damping=0.0))
    assert abs(dls[0]) <= np.linalg.norm(v[:2]) / (2 * lam) * 1.001
    assert abs(exact[0]) > 1e3
    # the damped inverse is J^T (J J^T + Lambda)^{-1}, per block (NumPy, float64)
    q = np.array([0.3, 0.2, -0.05])
    k = arm_mod.kinematics(arm, *jnp.asarray(q, jnp.float32))
    got = np.asarray(arm_mod.jacobian_inverse_apply(arm, k, *v))
    lam_e = lam**2 * (1 - (abs(np.sin(q[2])) / arm_mod.DLS_THRESHOLD) ** 2)
    J = np.asarray(arm_mod.jacobian(arm, jnp.asarray(q)), np.float64)
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    R = np.array([[c1, -s1, 0], [s1, c1, 0], [0, 0, 1]])  # (rho, t, z) -> (x1, x2, x3)
    B = R.T @ J  # blockdiag(rho, J2) in cylindrical coordinates, columns (q1 | q2, q3)
    lam_mat = np.diag([0.0, 0.0, 0.0])
    lam_mat[0, 0] = lam_mat[2, 2] = lam_e  # the (rho, z) rows: the planar block
    want = B.T @ np.linalg.solve(B @ B.T + lam_mat, R.T @ v)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def figure_eight_runs():
    sc = path_scenario("figure_eight")
    frictionless = dataclasses.replace(
        sc, surface=dataclasses.replace(sc.surface, g0=0.0, g1=0.0, g2=0.0)
    )
    anfc_run = anfc.simulate(sc, "anfc", duration=3.0)
    ctm_runs = anfc.simulate_batch(anfc.stack_scenarios([sc, frictionless]), "ctm",
                                   duration=3.0, record=False)  # fmt: skip
    return sc, anfc_run, ctm_runs


def test_anfc_tracks_a_figure_eight_on_the_nominal_plant(figure_eight_runs):
    sc, run, _ = figure_eight_runs
    m = run.metrics
    assert not bool(m["diverged"])
    assert float(m["rms_position_error"]) < 5e-3
    assert float(m["rms_force_error"]) < 0.5
    assert float(m["contact_loss_fraction"]) == 0.0
    # the recorded desired path is the figure-eight's
    ref = paths.reference(sc, run.t)
    np.testing.assert_allclose(np.asarray(run.x_des[:, :2]), np.stack(ref.x_d, 1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(run.f_des), float(sc.force))


def test_computed_torque_feed_forward_tracks_a_figure_eight_without_surface_friction(
    figure_eight_runs,
):
    """With the nominal friction, computed torque loses the figure-eight (its uncompensated
    surface friction along radial motion couples into the force channel, reported); without it,
    its model-exact feed-forward of xdd_d follows the path to a fraction of a millimetre."""
    _, _, runs = figure_eight_runs
    pos = np.asarray(runs.metrics["rms_position_error"])
    assert not np.any(np.asarray(runs.metrics["diverged"]))
    assert pos[1] < 1e-3
    assert float(runs.metrics["rms_force_error"][1]) < 0.5


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: PathSpec(kind="spiral"), "PathSpec.kind"),
        (lambda: PathSpec(reach_margin=0.5), "PathSpec.reach_margin"),
        (lambda: PathSpec(a=0.0), "PathSpec.a"),
        (lambda: PathSpec(exponent=1.5), "PathSpec.exponent"),
        (lambda: PathSpec(blend=0.6), "PathSpec.blend"),
        (lambda: PathSpec(center_x=float("nan")), "PathSpec.center_x"),
        (lambda: PathSpec(fourier_cos=((0.1, 0.0, 0.0),)), "PathSpec.fourier_cos"),
        (lambda: PathSpec(fourier_sin=((0.1, 0.0), (0.0, 0.1))), "PathSpec.fourier_sin"),
        (lambda: ForceProfile(kind="sine"), "ForceProfile.kind"),
        (lambda: ForceProfile(times=(5.0, 4.0), levels=(1.0, 2.0)), "ForceProfile.times"),
        (lambda: ForceProfile(times=(0.0,)), "ForceProfile.times"),
        (lambda: ForceProfile(levels=(-1.0,)), "ForceProfile.levels"),
        (lambda: ForceProfile(levels=(1.0, 2.0)), "ForceProfile.levels"),
        (lambda: ForceProfile(rise_time=-1.0), "ForceProfile.rise_time"),
        (lambda: anfc.CtmGains(dls_threshold=0.0), "CtmGains.dls_threshold"),
        (lambda: anfc.CtmGains(dls_damping=2.0), "CtmGains.dls_damping"),
        (lambda: paths.fourier_from_waypoints(np.zeros((4, 3)), 1), "waypoints"),
        (lambda: path_scenario("spiral"), "scenario name"),
    ],
)
def test_bad_fields_raise_naming_the_field_and_range(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as e:
        make()
    assert "allowed" in str(e.value) or "two consecutive" in str(e.value)


def test_stacking_members_of_different_path_kinds_is_refused():
    with pytest.raises(ValueError, match=r"stack_scenarios: path\.kind.*'circle', 'strokes'"):
        anfc.stack_scenarios([path_scenario("strokes"), anfc.Scenario()])
    with pytest.raises(ValueError, match=r"stack_scenarios: force_profile\.kind"):
        anfc.stack_scenarios([path_scenario("force_steps"), anfc.Scenario()])
