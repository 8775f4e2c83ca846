"""Real sensors (`anfc_jax.sensors`), actuators and control timing (`anfc_jax.actuators`),
against analytic responses and in recorded closed-loop runs."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc
from anfc_jax import actuators as act
from anfc_jax import sensors as sens
from anfc_jax.actuators import ActuatorModel
from anfc_jax.catalogue import SENSING_CASES, sensing_scenario
from anfc_jax.sensors import SensorModel

DT = 1e-3


# ------------------------------------------------------------------ sensors, open loop


@jax.jit
def _estimate(model: SensorModel, q: jax.Array, qd: jax.Array) -> jax.Array:
    """The rate estimate of `model` along the sampled angles q (T, 3) (true rates qd)."""

    def step(est, k):
        q_m, _ = sens.digitize(model, tuple(q[k]), 0.0)
        est = jax.tree_util.tree_map(
            lambda a, b: jnp.where(k == 0, a, b), sens.rate_init(model, q_m), est
        )
        v, est = sens.rate_step(model, est, q_m, tuple(qd[k]), DT)
        return est, jnp.stack(v)

    est0 = sens.rate_init(model, (jnp.zeros(()),) * 3)
    return jax.lax.scan(step, est0, jnp.arange(q.shape[0]))[1]


def _smooth_motion(n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """q_j = 0.4 + 0.5 sin(w t + j) (rad) and its analytic rate, w = 2 pi rad/s (1 Hz)."""
    w = 2.0 * np.pi
    t = np.arange(n) * DT
    ph = np.arange(3)[None, :]
    q = 0.4 + 0.5 * np.sin(w * t[:, None] + ph)
    return q.astype(np.float32), (0.5 * w * np.cos(w * t[:, None] + ph)).astype(np.float32), w


def _response(model: SensorModel, w: float) -> complex:
    """The estimator's exact discrete frequency response from q to the rate estimate at w
    (rad/s), relative to the true rate j w q: an independent (NumPy) linear-systems form."""
    z = np.exp(1j * w * DT)
    if model.rate_estimator == "finite_difference":
        g = 1 - np.exp(-DT / float(model.rate_time_constant))
        rate = (1 - 1 / z) / DT * g / (1 - (1 - g) / z)
    else:  # alpha-beta: x_k = A x_{k-1} + B q_k, v_k = [0, 1] x_k
        a, b = float(model.alpha), float(model.beta)
        big_a = np.array([[1 - a, (1 - a) * DT], [-b / DT, 1 - b]])
        big_b = np.array([a, b / DT])
        rate = (np.linalg.solve(np.eye(2) - big_a / z, big_b))[1]
    return rate / (1j * w)


@pytest.mark.parametrize("kind", ["finite_difference", "alpha_beta"])
def test_estimated_rate_converges_to_the_analytic_rate(kind):
    # on exact angles both estimators are linear filters: after the start-up transient the
    # error is |1 - H(w)| times the rate amplitude, H the exact discrete response; it shrinks
    # as the filter gets faster (T -> 0, alpha and beta up), so the estimate converges
    q, qd, w = _smooth_motion(3000)
    fast = {"finite_difference": {"rate_time_constant": 1e-3}, "alpha_beta": {"alpha": 0.6,
            "beta": 2 - 0.6 - 2 * np.sqrt(0.4)}}[kind]  # fmt: skip
    amps = []
    for model in (SensorModel(rate_estimator=kind), SensorModel(rate_estimator=kind, **fast)):
        err = np.asarray(_estimate(model, q, qd)) - qd
        amp = np.sqrt(2.0) * np.sqrt(np.mean(err[1000:] ** 2, axis=0))  # 2 whole periods
        np.testing.assert_allclose(amp, abs(1 - _response(model, w)) * 0.5 * w, rtol=1e-2)
        amps.append(amp.max())
    assert amps[0] < 0.1 * 0.5 * w and amps[1] < 0.5 * amps[0], amps  # 10% at 1 Hz


def test_encoder_ripple_of_the_rate_estimate_is_unbiased_and_shrinks_with_resolution():
    # the rate estimate from quantised angles minus the one from exact angles: zero mean on
    # the smooth motion, smaller at a finer resolution
    q, qd, _ = _smooth_motion(3000)
    for kind in ("finite_difference", "alpha_beta"):
        exact = np.asarray(_estimate(SensorModel(rate_estimator=kind), q, qd))[1000:]
        rms = []
        for counts in (4096.0, 65536.0):
            model = SensorModel(rate_estimator=kind, encoder_counts=counts)
            ripple = np.asarray(_estimate(model, q, qd))[1000:] - exact
            rms.append(float(np.sqrt(np.mean(ripple**2))))
            assert np.abs(ripple.mean(axis=0)).max() < 0.01, kind  # rad/s, of a pi rad/s rate
        assert rms[1] < 0.25 * rms[0], (kind, rms)


def test_encoders_quantise_to_whole_counts():
    q = jnp.asarray([0.0, 0.1, -1.234, 3.0])
    out = np.asarray(sens.quantize(q, 4096.0))
    counts = out / (2 * np.pi / 4096)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-3)
    assert np.abs(out - np.asarray(q)).max() <= np.pi / 4096 * 1.0001
    np.testing.assert_array_equal(np.asarray(sens.quantize(q, math.inf)), np.asarray(q))


def test_force_sensor_low_pass_delay_and_bias_against_the_analytic_step():
    # a force step of 10 N at step k0: the reading is bias + 10 (1 - exp(-(k - d - k0 + 1) dt
    # / T)) from step k0 + d on (the exact first-order step), the bias before
    t_c, d, bias, k0, n = 5e-3, 3, 0.2, 10, 60
    model = SensorModel(force_time_constant=t_c, force_delay_steps=2, delay_steps=1,
                        force_bias=bias)  # fmt: skip
    f = np.where(np.arange(n) >= k0, 10.0, 0.0).astype(np.float32)
    z3 = (jnp.zeros(()),) * 3

    @jax.jit
    def run(f):
        def step(state, fk):
            (_, _, fr), state = sens.physics_read(model, state, z3, z3, fk, DT)
            return state, sens.digitize(model, z3, fr)[1]

        return jax.lax.scan(step, sens.init_state(model, z3, z3, f[0]), f)[1]

    out = np.asarray(run(jnp.asarray(f)))
    k = np.arange(n)
    expect = bias + np.where(k >= k0 + d, 10.0 * (1 - np.exp(-(k - d - k0 + 1) * DT / t_c)), 0.0)
    np.testing.assert_allclose(out, expect, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- actuators, open loop


def test_motor_lag_step_response_is_one_minus_exp():
    t_c = 4e-3
    model = ActuatorModel(motor_time_constant=t_c)
    state = {"motor": (jnp.zeros(()),) * 3}
    ys = []
    for _ in range(30):
        tau, state = act.actuate(model, state, (1.0, 2.0, -1.0), DT)
        ys.append(np.asarray(tau))
    t = np.arange(1, 31) * DT
    np.testing.assert_allclose(np.stack(ys), (1 - np.exp(-t / t_c))[:, None] * [1, 2, -1],
                               rtol=2e-6, atol=1e-7)  # fmt: skip


def test_torque_limit_gradient_reaches_the_limit():
    model = ActuatorModel(torque_limit=(5.0, 5.0, 5.0))

    def applied(limit):
        m = dataclasses.replace(model, torque_limit=limit)
        return act.actuate(m, {}, (7.0, 3.0, -9.0), DT)[0]

    jac = np.asarray(jax.jacobian(lambda lim: jnp.stack(applied(lim)))(jnp.full(3, 5.0)))
    np.testing.assert_array_equal(jac, np.diag([1.0, 0.0, -1.0]))  # saturated: d/dL = sign


# ----------------------------------------------------------------- closed loop, recorded


@pytest.fixture(scope="module")
def limited_runs() -> anfc.Trajectory:
    """Two noisy nominal scenarios (10% noise) with binding torque and rate limits and a motor
    lag, recorded, 1 s, computed torque: one compiled batch."""
    members = [
        dataclasses.replace(
            anfc.paper_scenario("noise"),
            actuators=ActuatorModel(
                torque_limit=lim, torque_rate_limit=rate, motor_time_constant=2e-3
            ),
        )  # fmt: skip
        for lim, rate in (((6.0, 3.0, 4.0), (50.0, 50.0, 50.0)), (4.0, 200.0))
    ]
    return anfc.simulate_batch(anfc.stack_scenarios(members), "ctm", duration=1.0)


def test_saturation_and_rate_limits_are_never_exceeded_and_bind(limited_runs):
    tau = np.asarray(limited_runs.tau, np.float64)  # what the plant receives (B, T, 3)
    limits = np.array([[6.0, 3.0, 4.0], [4.0, 4.0, 4.0]])
    rates = np.array([50.0, 200.0])
    peak = np.abs(tau).max(axis=1)
    assert np.all(peak <= limits * (1 + 1e-6))
    slew = np.abs(np.diff(tau, axis=1)).max(axis=1) / DT
    assert np.all(slew <= rates[:, None] * (1 + 1e-3) + 1e-3)
    # they bind: the limited torque reaches the limit and the slew the rate on some joint
    assert np.all((peak >= 0.99 * limits).any(axis=1))
    assert np.all(slew.max(axis=1) >= 0.9 * rates)
    peak_metric = np.asarray(limited_runs.metrics["peak_torque"])
    assert np.all(peak_metric <= limits.max(axis=1) * (1 + 1e-6))


def test_a_control_period_of_n_steps_holds_the_torque_for_n_steps():
    n = 4
    sc = dataclasses.replace(anfc.paper_scenario("noise"),
                             actuators=ActuatorModel(control_period_steps=n))  # fmt: skip
    tau = np.asarray(anfc.simulate(sc, "ctm", duration=0.4).tau)  # (T, 3)
    blocks = tau.reshape(-1, n, 3)
    np.testing.assert_array_equal(blocks, np.repeat(blocks[:, :1], n, axis=1))
    assert np.all(np.abs(np.diff(blocks[:, 0], axis=0)).max(axis=1) > 0)  # it does update


# ----------------------------------------------------------------- defaults and fields


def test_explicit_defaults_are_bit_identical_and_forced_options_agree():
    base = anfc.paper_scenario("noise")
    explicit = dataclasses.replace(
        base,
        sensors=SensorModel(encoder_counts=math.inf, rate_estimator="true", force_bias=0.0,
                            force_time_constant=0.0, force_delay_steps=0, delay_steps=0),
        actuators=ActuatorModel(torque_limit=(math.inf,) * 3, torque_rate_limit=math.inf,
                                motor_time_constant=0.0, control_period_steps=1),
    )  # fmt: skip
    assert explicit.sensors.ideal and explicit.actuators.ideal
    forced = dataclasses.replace(
        base,
        sensors=SensorModel(enable=sens.SENSOR_OPTIONS),
        actuators=ActuatorModel(enable=act.ACTUATOR_OPTIONS),
    )
    runs = [anfc.simulate(s, "anfc", duration=1.0, record=False) for s in (base, explicit, forced)]
    for k, v in runs[0].metrics.items():
        np.testing.assert_array_equal(np.asarray(runs[1].metrics[k]), np.asarray(v), err_msg=k)
        # every option on at its "off" value: the same run to float rounding (y + 1 (u - y))
        assert_metrics_close(runs[2].metrics[k], v, k, rtol=1e-3)


@pytest.mark.parametrize(
    ("build", "field", "allowed"),
    [
        (lambda: SensorModel(encoder_counts=8.0), "SensorModel.encoder_counts",
         ">= 16 or inf (off)"),
        (lambda: SensorModel(rate_estimator="kalman"), "SensorModel.rate_estimator", "alpha_beta"),
        (lambda: SensorModel(rate_time_constant=-1e-3), "SensorModel.rate_time_constant", "[0, 1]"),
        (lambda: SensorModel(alpha=0.0), "SensorModel.alpha", "(0, 1]"),
        (lambda: SensorModel(beta=2.5), "SensorModel.beta", "(0, 2)"),
        (lambda: SensorModel(force_time_constant=-1.0), "SensorModel.force_time_constant",
         "[0, 10]"),
        (lambda: SensorModel(force_bias=math.nan), "SensorModel.force_bias", "[-10000, 10000]"),
        (lambda: SensorModel(delay_steps=2.5), "SensorModel.delay_steps", "[0, 1000]"),
        (lambda: SensorModel(force_delay_steps=-1), "SensorModel.force_delay_steps", "[0, 1000]"),
        (lambda: SensorModel(enable=("gps",)), "SensorModel.enable", "encoders"),
        (lambda: ActuatorModel(torque_limit=0.0), "ActuatorModel.torque_limit", "> 0 or inf"),
        (lambda: ActuatorModel(torque_limit=(1.0, 2.0)), "ActuatorModel.torque_limit", "(3,)"),
        (lambda: ActuatorModel(torque_rate_limit=-5.0), "ActuatorModel.torque_rate_limit", "> 0"),
        (lambda: ActuatorModel(motor_time_constant=-1.0), "ActuatorModel.motor_time_constant",
         "[0, 10]"),
        (lambda: ActuatorModel(control_period_steps=0), "ActuatorModel.control_period_steps",
         "[1, 1000]"),
        (lambda: ActuatorModel(control_period_steps=True), "ActuatorModel.control_period_steps",
         "[1, 1000]"),
    ],
)  # fmt: skip
def test_bad_fields_raise_naming_the_field_and_range(build, field, allowed):
    with pytest.raises(ValueError, match="allowed") as info:
        build()
    assert field in str(info.value) and allowed in str(info.value), str(info.value)


def test_options_are_derived_from_the_values_and_stack():
    assert SensorModel().ideal and ActuatorModel().ideal and anfc.Scenario().sensors.ideal
    assert ActuatorModel(torque_limit=(math.inf, 5.0, math.inf)).active == ("torque_limit",)
    assert SensorModel(force_bias=0.1).active == ("force_bias",)
    assert not SensorModel(delay_steps=1).ideal
    a = dataclasses.replace(anfc.Scenario(), actuators=ActuatorModel(torque_limit=5.0))
    b = dataclasses.replace(anfc.Scenario(), actuators=ActuatorModel(motor_time_constant=1e-3))
    stacked = anfc.stack_scenarios([a, b, anfc.Scenario()])
    assert stacked.actuators.active == ("motor_lag", "torque_limit")
    for name in SENSING_CASES:
        sc = sensing_scenario(name)
        assert not (sc.sensors.ideal and sc.actuators.ideal), name
    with pytest.raises(ValueError, match="unknown"):
        sensing_scenario("lidar")
    with pytest.raises(ValueError, match="Scenario.sensors.rate_estimator differs"):
        anfc.stack_scenarios([sensing_scenario("encoders"), anfc.Scenario()])


def test_sweep_and_falsify_spaces_vary_the_continuous_fields():
    from anfc_jax.experiment import set_fields
    from anfc_jax.falsify.box import box_from_space
    from anfc_jax.sweep.space import ParameterSpace, allowed_names

    names = allowed_names()
    assert "actuators.torque_limit" in names and "sensors.encoder_counts" in names
    assert "actuators.control_period_steps" not in names  # static: not sampled
    space = ParameterSpace.from_dict({
        "actuators.torque_limit": {"dist": "uniform", "low": 5.0, "high": 20.0},
        "sensors.force_time_constant": {"dist": "uniform", "low": 0.0, "high": 0.01},
    })  # fmt: skip
    sc, values = space.sample(0, np.arange(8))
    np.testing.assert_allclose(np.asarray(sc.actuators.torque_limit)[:, 1],
                               values["actuators.torque_limit"], rtol=1e-6)  # fmt: skip
    assert "torque_limit" in sc.actuators.active and "force_filter" in sc.sensors.active
    box, base = box_from_space(space)
    assert "torque_limit" in base.actuators.active  # the searched option is compiled in
    one = set_fields(base, {"actuators.torque_limit": jnp.asarray(7.0)})
    np.testing.assert_array_equal(np.asarray(one.actuators.torque_limit), [7.0, 7.0, 7.0])
    with pytest.raises(ValueError, match="actuators.torque_limit"):
        ParameterSpace.from_dict(
            {"actuators.torque_limit": {"dist": "uniform", "low": -1.0, "high": 20.0}}
        )
