"""A user's bad input to the world model ends in one line that names the field, before tracing.

Surfaces, paths, force profiles, sensors, actuators, the control period and the noise key: each
refused value raises ValueError naming the field (and what is allowed) from Python, so these
cases compile nothing. Also: typed keys run as their raw key data, and the sensors' delay line
(a ring buffer) against an independent NumPy delay.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import sensors
from anfc_jax.actuators import ActuatorModel
from anfc_jax.paths import ForceProfile, PathSpec
from anfc_jax.scenario import Scenario, stack_scenarios
from anfc_jax.sensors import SensorModel
from anfc_jax.sim import simulate, simulate_batch
from anfc_jax.surface import SurfaceParams

SHORT = 0.02  # s: 20 steps at the default dt


def _batch() -> Scenario:
    return stack_scenarios([Scenario(), Scenario(noise=0.1)])


# (what is wrong, the call, the field the message must name)
BAD_INPUTS = [
    ("key of rank 3", lambda: simulate_batch(_batch(), duration=SHORT,
                                             key=jnp.zeros((2, 2, 2), jnp.uint32)), "key"),
    ("float key", lambda: simulate_batch(_batch(), duration=SHORT,
                                         key=jnp.full((2, 2), 0.7, jnp.float32)), "key"),
    ("per-member keys for one scenario", lambda: simulate(
        Scenario(), duration=SHORT, key=jnp.zeros((3, 2), jnp.uint32)), "key"),
    ("a Python int as key", lambda: simulate(Scenario(), duration=SHORT, key=3), "key"),
    ("typed keys, wrong count", lambda: simulate_batch(
        _batch(), duration=SHORT, key=jax.random.split(jax.random.key(0), 3)), "key"),
    ("control period beyond the run", lambda: simulate(
        Scenario(actuators=ActuatorModel(control_period_steps=1000)), duration=0.2),
     "control_period_steps"),
    ("sensors as a string", lambda: Scenario(sensors="encoders"), "Scenario.sensors"),
    ("surface None", lambda: Scenario(surface=None), "Scenario.surface"),
    ("arm as a number", lambda: Scenario(arm=3), "Scenario.arm"),
    ("noise as a string", lambda: Scenario(noise="0.1"), "Scenario.noise"),
    ("noise NaN", lambda: Scenario(noise=float("nan")), "Scenario.noise"),
    ("negative radius", lambda: Scenario(radius=-1.0), "Scenario.radius"),
    ("bool factor", lambda: Scenario(mass_factor=True), "Scenario.mass_factor"),
    ("rounded rectangle of zero height", lambda: PathSpec(kind="rounded_rectangle", b=0.0),
     "PathSpec.b"),
    ("zero-length stroke", lambda: PathSpec(kind="strokes", a=0.0), "PathSpec.a"),
    ("all-zero Fourier path", lambda: PathSpec(kind="fourier", fourier_cos=np.zeros((2, 2)),
                                               fourier_sin=np.zeros((2, 2))), "fourier_cos"),
    ("figure-eight of 1 nm", lambda: PathSpec(kind="figure_eight", a=1e-9, b=1e-9),
     re.escape("PathSpec (figure_eight: a, b)")),
    ("NaN exponent", lambda: PathSpec(kind="rounded_rectangle", exponent=float("nan")),
     "PathSpec.exponent"),
    ("unknown path kind", lambda: PathSpec(kind="spiral"), "PathSpec.kind"),
    ("decreasing force times", lambda: ForceProfile(kind="steps", times=(2.0, 1.0),
                                                    levels=(5.0, 5.0)), "ForceProfile.times"),
    ("force level None", lambda: ForceProfile(kind="steps", levels=None), "ForceProfile.levels"),
    ("fractional encoder counts", lambda: SensorModel(encoder_counts=100.5), "encoder_counts"),
    ("float delay", lambda: SensorModel(delay_steps=2.0), "delay_steps"),
    ("delay beyond the maximum", lambda: SensorModel(delay_steps=1001), "delay_steps"),
    ("unknown rate estimator", lambda: SensorModel(rate_estimator="kalman"), "rate_estimator"),
    ("force bias None", lambda: SensorModel(force_bias=None), "SensorModel.force_bias"),
    ("negative torque limit", lambda: ActuatorModel(torque_limit=-1.0), "torque_limit"),
    ("torque limits for two joints", lambda: ActuatorModel(torque_limit=(1.0, 2.0)),
     "torque_limit"),
    ("NaN motor lag", lambda: ActuatorModel(motor_time_constant=float("nan")),
     "motor_time_constant"),
    ("control period 0", lambda: ActuatorModel(control_period_steps=0), "control_period_steps"),
    ("negative sphere radius", lambda: SurfaceParams(kind="sphere", shape_radius=-1.0),
     "shape_radius"),
    ("unknown surface kind", lambda: SurfaceParams(kind="cone"), "SurfaceParams.kind"),
    ("negative friction", lambda: SurfaceParams(g0=-0.1), "SurfaceParams.g0"),
    ("zero stiffness", lambda: SurfaceParams(stiffness=0.0), "stiffness"),
    ("zero velocity width", lambda: SurfaceParams(velocity_width=0.0), "velocity_width"),
    ("a centre of two values", lambda: SurfaceParams(kind="sphere", centre=(0.0, 0.0)),
     "centre"),
    ("concave plane", lambda: SurfaceParams(kind="plane", concave=True), "concave"),
    ("a sphere 49 m below the path", lambda: Scenario(surface=SurfaceParams(
        kind="sphere", centre=(1.0, 0.0, -59.0), shape_radius=10.0)), "Scenario.surface"),
    ("a plane 0.5 m above the path", lambda: Scenario(surface=SurfaceParams(
        kind="plane", offset=0.5)), "Scenario.surface"),
    ("a sphere smaller than the path", lambda: Scenario(surface=SurfaceParams(
        kind="sphere", centre=(1.0, 0.0, -0.5), shape_radius=0.5)),
     re.escape("Scenario.surface (sphere: centre, shape_radius)")),
]  # fmt: skip


@pytest.mark.parametrize("call, field", [c[1:] for c in BAD_INPUTS],
                         ids=[c[0] for c in BAD_INPUTS])  # fmt: skip
def test_bad_input_is_one_line_naming_the_field(call, field):
    with pytest.raises(ValueError, match=field) as info:
        call()
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------- keys


@pytest.fixture(scope="module")
def noisy_run():
    """One noisy scenario's force reading under a key: every call reuses one compiled program."""
    sc = Scenario(noise=0.1)

    def run(key):
        return np.asarray(simulate(sc, duration=SHORT, key=key).f_meas)

    return run


def test_typed_key_runs_as_its_raw_key(noisy_run):
    typed = jax.random.key(7)
    raw = jax.random.key_data(typed)
    np.testing.assert_array_equal(noisy_run(typed), noisy_run(raw))
    assert not np.array_equal(noisy_run(raw), noisy_run(jax.random.PRNGKey(8)))


def test_typed_member_keys_run_as_their_raw_keys():
    typed = jax.random.split(jax.random.key(3), 2)
    runs = [simulate_batch(_batch(), duration=SHORT, key=k, record=False).metrics
            for k in (typed, jax.random.key_data(typed))]  # fmt: skip
    for name in runs[0]:
        np.testing.assert_array_equal(np.asarray(runs[0][name]), np.asarray(runs[1][name]))


# -------------------------------------------------------------------------- delay line


@pytest.mark.parametrize("steps", [0, 1, 3, 7])
def test_delay_line_is_a_numpy_delay(steps):
    # the value pushed `steps` steps ago, the first value before that (filled at rest)
    x = np.random.default_rng(steps).normal(size=(20, 3)).astype(np.float32)

    @jax.jit
    def run(x):
        def step(line, xk):
            out, line = sensors.delay_line(line, (xk[0], xk[1:]))
            return line, jnp.concatenate([out[0][None], out[1]])

        return jax.lax.scan(step, sensors.delay_line_init((x[0, 0], x[0, 1:]), steps), x)[1]

    k = np.arange(len(x))
    expect = x[np.maximum(k - steps, 0)]
    np.testing.assert_array_equal(np.asarray(run(jnp.asarray(x))), expect)
