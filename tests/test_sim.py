"""The closed loop: batching, divergence containment, bad input, gradients, recorded signals."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc
from anfc_jax.controllers import fuzzy

SHORT = dict(duration=0.6, transient=0.2)


@pytest.fixture(scope="module")
def varied():
    """Three scenarios that differ in several numeric fields (nested ones included)."""
    base = anfc.paper_scenario("nominal")
    return [
        base,
        dataclasses.replace(
            base, radius=0.9, arm=anfc.ArmParams(m2=1.5), change_time=0.3, mass_factor=1.5
        ),
        dataclasses.replace(
            base,
            force=15.0,
            surface=anfc.SurfaceParams(stiffness=5e3, g0=0.3),
            noise=0.1,
            change_time=0.2,
            surface_friction_factor=2.0,
        ),
    ]


def test_batch_equals_loop_of_single_runs(varied):
    key = jax.random.PRNGKey(3)
    rb = anfc.simulate_batch(anfc.stack_scenarios(varied), key=key, **SHORT)
    for i, sc in enumerate(varied):
        r = anfc.simulate(sc, key=key, **SHORT)
        # a batched and a single program: float32 rounding apart, 1 um and 0.1 mN floors
        np.testing.assert_allclose(rb.x[i], r.x, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(rb.f_e[i], r.f_e, rtol=1e-4, atol=1e-4)
        w_b, w = rb.extras["w"][i], r.extras["w"]
        np.testing.assert_allclose(w_b, w, rtol=1e-4, atol=1e-4)  # weights are O(1)
        for name in ("rms_position_error", "rms_force_error"):
            # 0.6 s: the transient's rounding has not settled, hence 2e-3 above the floors
            assert_metrics_close(rb.metrics[name][i], r.metrics[name], name, rtol=2e-3)
    # and the members really differ
    assert float(jnp.abs(rb.f_e[2] - rb.f_e[0]).max()) > 1.0


def test_output_shapes_and_true_vs_measured_signals(varied):
    r = anfc.simulate(varied[2], key=jax.random.PRNGKey(0), **SHORT)
    T = 600
    assert r.t.shape == (T,) and r.x.shape == (T, 3) and r.x_des.shape == (T, 3)
    assert r.f_e.shape == (T,) and r.f_des.shape == (T,) and r.tau.shape == (T, 3)
    assert r.extras["w"].shape == (T, 3, 9) and r.extras["theta"].shape == (T, 2, 7)
    # the noisy case: measurements differ from the true signals by the documented noise
    f_noise = np.asarray(r.f_meas - r.f_e)
    np.testing.assert_allclose(f_noise.std(), 0.1 * 15.0, rtol=0.15)
    x_noise = np.asarray(r.x_meas - r.x)
    assert 0 < np.abs(x_noise).max() < 1e-3


def test_noise_depends_only_on_the_key(varied):
    sc = varied[2]
    a = anfc.simulate(sc, key=jax.random.PRNGKey(1), **SHORT)
    b = anfc.simulate(sc, key=jax.random.PRNGKey(1), **SHORT)
    c = anfc.simulate(sc, key=jax.random.PRNGKey(2), **SHORT)
    np.testing.assert_array_equal(a.f_meas, b.f_meas)
    assert not np.allclose(a.f_meas, c.f_meas)


def test_diverging_member_is_flagged_and_contained(varied):
    """A diverging scenario (explicitly unstable: a 1e9 N/m surface at dt = 1 ms) is flagged,
    its NaNs stay in its own row, and its neighbours are bitwise what they are without it."""
    bad = dataclasses.replace(varied[0], surface=anfc.SurfaceParams(stiffness=1e9))
    with_bad = anfc.stack_scenarios([varied[1], bad, varied[2]])
    without = anfc.stack_scenarios([varied[1], varied[0], varied[2]])
    key = jax.random.PRNGKey(3)
    rb = anfc.simulate_batch(with_bad, key=key, **SHORT)
    rg = anfc.simulate_batch(without, key=key, **SHORT)
    m = rb.metrics
    assert bool(m["diverged"][1]) and not bool(m["diverged"][0]) and not bool(m["diverged"][2])
    assert 0 < float(m["divergence_time"][1]) < 0.6
    assert np.isinf(float(m["rms_position_error"][1]))
    assert np.all(np.isfinite(np.asarray(rb.x[0]))) and np.all(np.isfinite(np.asarray(rb.x[2])))
    for i in (0, 2):
        np.testing.assert_array_equal(rb.x[i], rg.x[i])
        np.testing.assert_array_equal(rb.tau[i], rg.tau[i])
        for k in anfc.METRIC_NAMES:
            np.testing.assert_array_equal(m[k][i], rg.metrics[k][i])


def test_in_scan_metrics_agree_with_recorded_trajectory(paper_runs):
    for label, r in paper_runs.items():
        t = np.asarray(r.t)
        win = t >= 2.0
        x, xd = np.asarray(r.x), np.asarray(r.x_des)
        err = np.hypot(x[..., 0] - xd[..., 0], x[..., 1] - xd[..., 1])[:, win]
        ferr = (np.asarray(r.f_e) - np.asarray(r.f_des))[:, win]
        ok = ~np.asarray(r.metrics["diverged"])
        np.testing.assert_allclose(
            np.asarray(r.metrics["rms_position_error"])[ok],
            np.sqrt((err**2).mean(1))[ok],
            rtol=1e-3,
            err_msg=label,
        )
        np.testing.assert_allclose(
            np.asarray(r.metrics["max_force_error"])[ok],
            np.abs(ferr).max(1)[ok],
            rtol=1e-4,
            err_msg=label,
        )
        np.testing.assert_allclose(
            np.asarray(r.metrics["peak_torque"])[ok],
            np.abs(np.asarray(r.tau)).max((1, 2))[ok],
            rtol=1e-5,
        )


def test_lyapunov_terms(paper_runs):
    """V_s = 1/2 s^T M_x s (checked against the matrix API, before and after the mass change:
    the recorded V_s must use the plant of its time), and the recorded -s^T K s is the working
    preset's K applied to the recorded s (not, say, the paper's K = 30)."""
    r = paper_runs["anfc"].extras
    x = paper_runs["anfc"].x
    i = anfc.PAPER_CASES.index("mass")
    sc = dataclasses.replace(anfc.paper_scenario("mass"))
    for k in (3000, 7000):  # t = 3 s and 7 s, either side of the mass change at 5 s
        arm_t, _ = sc.plant_at(jnp.array(k * 1e-3))
        q = anfc.arm.inverse_kinematics(arm_t, jnp.asarray(x[i, k]))
        s = np.asarray(r["s"][i, k]) * np.array([1.0, 1.0, -1.0])  # hybrid -> Cartesian
        V = 0.5 * s @ np.asarray(anfc.arm.cartesian_mass_matrix(arm_t, q)) @ s
        # M_x from float32 q recovered by inverse kinematics: 2e-3 relative, 1 uJ the floor
        np.testing.assert_allclose(float(r["V_s"][i, k]), V, rtol=2e-3, atol=1e-6, err_msg=k)
    s_all = np.asarray(r["s"], np.float64)
    sKs = -np.sum(np.asarray(anfc.AnfcGains.working().K, np.float64) * s_all**2, axis=-1)
    # float32 products of s ~ 1e-3 m/s: relative rounding, 1e-9 W is zero for this plant
    # the in-scan sKs and the recorded s are two float32 computations of the same s: fusion
    # off rounds them apart by up to 3e-5 relative (measured); a wrong formula is off by far more
    np.testing.assert_allclose(np.asarray(r["sKs"]), sKs, rtol=1e-4, atol=1e-9)
    assert float(np.abs(sKs[i]).max()) > 1e-6  # it really moves (after the mass change)
    np.testing.assert_allclose(
        np.asarray(r["V_s_dot"][i, 1:-1]),
        (np.asarray(r["V_s"][i, 2:]) - np.asarray(r["V_s"][i, :-2])) / 2e-3,
        rtol=1e-4,
        atol=1e-6,
    )


def test_adaptation_follows_eq_46_with_the_exact_plant():
    """No change, no noise, no leakage: w(t+dt) - w(t) = dt Gamma s eta, rule by rule."""
    g = dataclasses.replace(anfc.AnfcGains.working(), leak_w=jnp.zeros(3), leak_theta=jnp.zeros(2))
    r = anfc.simulate(anfc.paper_scenario("nominal"), gains=g, **SHORT)
    dt = 1e-3
    dw = np.asarray(r.extras["w"][1:] - r.extras["w"][:-1])
    mf = g.memberships
    x = np.asarray(r.x_meas)[:-1]
    s = np.asarray(r.extras["s"])[:-1]
    norm_sets = fuzzy.normalised_memberships(
        jnp.linalg.norm(x, axis=-1), mf.norm_centres, mf.norm_widths
    )
    s_sets = fuzzy.normalised_memberships(jnp.asarray(s), mf.s_centres, mf.s_widths)  # (T, 3, 3)
    eta = np.asarray(fuzzy.grid_firing_strengths(s_sets, norm_sets[:, None, :]))  # (T, 3, 9)
    expected = dt * np.asarray(g.Gamma)[None, :, None] * s[:, :, None] * eta
    np.testing.assert_allclose(dw, expected, rtol=2e-2, atol=2e-6)
    # the weights move with the sign of s_i (eq. 46) wherever they move noticeably
    big = np.abs(expected) > 1e-4
    assert big.sum() > 100
    assert np.all(np.sign(dw[big]) == np.sign(expected[big]))


def test_gradient_with_respect_to_gains():
    from anfc_jax.loop import Checkpoint, LoopSpec, rollout

    sc = anfc.paper_scenario("mass")

    def loss(g, remat="none"):
        # 4 checkpointed segments of 64 steps and a 44-step remainder
        spec = LoopSpec("anfc", 300, checkpoint=Checkpoint(remat, segment_steps=64))
        m, _ = rollout(sc, g, jax.random.PRNGKey(0), 1e-3, 0.1, spec)
        return m["rms_position_error"] ** 2 + 1e-4 * m["rms_force_error"] ** 2

    vg = jax.jit(jax.value_and_grad(loss))
    value, grads = vg(anfc.AnfcGains.working())
    # checkpointed segments (of checkpointed steps, "nested") recompute the same forward
    # pass: same value, same gradient
    for remat in ("segment", "nested"):
        value_seg, grads_seg = jax.jit(jax.value_and_grad(lambda g, r=remat: loss(g, r)))(
            anfc.AnfcGains.working()
        )
        assert float(value_seg) == pytest.approx(float(value), rel=1e-6)
        leaves_seg = jax.tree_util.tree_leaves(grads_seg)
        for a, b in zip(leaves_seg, jax.tree_util.tree_leaves(grads), strict=True):
            b = np.asarray(b)  # float32 rounding: relative to each leaf's largest entry
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-3, atol=1e-4 * np.abs(b).max())
    assert isinstance(grads, anfc.AnfcGains)
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in leaves)
    assert float(jnp.abs(grads.Lambda).max()) > 0
    # and the gradient points downhill: a small step against it lowers the loss
    step = jax.tree_util.tree_map(
        lambda p, d: p - 1e-2 * p * jnp.sign(d), anfc.AnfcGains.working(), grads
    )
    working = anfc.AnfcGains.working()
    step = dataclasses.replace(step, w0=working.w0, theta0=working.theta0)
    assert float(vg(step)[0]) < float(value)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: anfc.ArmParams(m2=-1.0), "ArmParams.m2"),
        (lambda: anfc.ArmParams(l3=0.0), "ArmParams.l3"),
        (lambda: anfc.ArmParams(joint_viscous=(2.0, -1.0, 2.0)), "ArmParams.joint_viscous"),
        (lambda: anfc.SurfaceParams(stiffness=0.0), "SurfaceParams.stiffness"),
        (lambda: anfc.SurfaceParams(g1=-0.1), "SurfaceParams.g1"),
        (lambda: anfc.Scenario(noise=-0.1), "Scenario.noise"),
        (lambda: anfc.Scenario(radius=1.2), "Scenario.radius"),
        (lambda: anfc.Scenario(radius=0.1), "Scenario.radius"),
        (lambda: anfc.Scenario(mass_factor=0.0), "Scenario.mass_factor"),
        (lambda: anfc.Scenario(force=float("nan")), "Scenario.force"),
        (lambda: anfc.AnfcGains(K=(1.0, -1.0, 1.0)), "AnfcGains.K"),
        (lambda: anfc.paper_scenario("bogus"), "scenario name"),
        (lambda: anfc.simulate(anfc.Scenario(), controller="pid"), "controller"),
        (lambda: anfc.simulate(anfc.Scenario(), dt=0.0), "dt"),
        (lambda: anfc.simulate(anfc.Scenario(), dt=1e-3, duration=1e-4), "duration"),
        (lambda: anfc.simulate(anfc.Scenario(), integrator="euler"), "integrator"),
        (lambda: anfc.simulate(anfc.Scenario(), controller="ctm", gains=anfc.AnfcGains()), "gains"),
    ],
)
def test_bad_input_raises_value_error_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as err:
        make()
    assert "allowed" in str(err.value) or "must be" in str(err.value)


def test_a_registered_controller_runs_through_the_generic_path():
    """A kind whose step is not marked elementwise (here the ANFC's own) runs one member at a
    time through `vmap`; it agrees with the natively batched run of the built-in."""
    from anfc_jax.controllers import ANFC, ControllerKind
    from anfc_jax.loop import LoopSpec, rollout

    plain = ControllerKind(name="anfc_plain", gains_cls=anfc.AnfcGains,
                           presets={"d": anfc.AnfcGains}, controller=ANFC.controller)  # fmt: skip
    assert not plain.elementwise and ANFC.elementwise
    batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in ("nominal", "mass")])
    batch = dataclasses.replace(batch, change_time=jnp.asarray([0.1, 0.1]))

    def run(controller):
        m, rec = jax.jit(
            lambda sc: rollout(sc, anfc.AnfcGains.working(), jax.random.PRNGKey(0), 1e-3, 0.05,
                               LoopSpec(controller, 250, record=True))
        )(batch)  # fmt: skip
        return m, rec

    m_plain, rec_plain = run(plain)
    m_fast, rec_fast = run("anfc")
    assert rec_plain["tau"].shape == rec_fast["tau"].shape == (2, 250, 3)
    assert not bool(jnp.any(m_plain["diverged"]))
    np.testing.assert_allclose(rec_plain["tau"], rec_fast["tau"], rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(rec_plain["w"], rec_fast["w"], rtol=2e-3, atol=1e-4)
    for k in ("rms_position_error", "rms_force_error"):
        assert_metrics_close(m_plain[k], m_fast[k], k, rtol=1e-3)  # two programs' rounding


def test_sensor_noise_is_standard_normal_and_independent():
    from scipy import stats

    from anfc_jax.noise import sensor_noise

    keys = jax.random.split(jax.random.PRNGKey(11), 64)  # one stream per scenario
    steps = jnp.arange(2000)
    draw = jax.jit(jax.vmap(lambda i: jnp.stack(sensor_noise(keys, i, jnp.float32))))
    n = np.asarray(draw(steps), np.float64)  # (steps, 4, scenarios)
    flat = n.reshape(-1)
    assert abs(flat.mean()) < 0.01 and abs(flat.std() - 1.0) < 0.01
    assert stats.kstest(flat[::7], "norm").pvalue > 1e-3
    # no correlation between the four channels, consecutive steps or neighbouring scenarios
    c = np.corrcoef(n.transpose(1, 0, 2).reshape(4, -1))
    assert np.abs(c - np.eye(4)).max() < 0.02
    assert abs(np.corrcoef(n[1:, 0].ravel(), n[:-1, 0].ravel())[0, 1]) < 0.02
    assert abs(np.corrcoef(n[:, 0, 1:].ravel(), n[:, 0, :-1].ravel())[0, 1]) < 0.02
    # a pure function of (key, step): a shared key gives one scenario's stream (to 2 float32
    # ulps at 4: two programs, and one may contract the sine polynomial into FMAs where the
    # other rounds every product)
    one = np.asarray(jnp.stack(sensor_noise(keys[3], jnp.int32(5), jnp.float32)))
    np.testing.assert_allclose(one, n[5, :, 3], rtol=0, atol=1e-6)
