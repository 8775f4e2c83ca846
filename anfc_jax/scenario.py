"""Scenarios: the plant, the surface, the change event, sensor noise and the reference (sec. 6).

Every numeric field is an array, so a stack of scenarios (`stack_scenarios`) batches any of
them. A change multiplies a parameter by its factor from `change_time` on (a step change):
`stiffness_factor` scales k_e; `mass_factor` scales m1, m2, m3 and the extra waist inertia;
`joint_friction_factor` scales the viscous and Coulomb joint friction; `surface_friction_factor`
scales g0, g1, g2 of eq. (9). "+100%" is a factor of 2.

Noise ("10% measurement noise in position and force sensors"): `noise` is a fraction; the force
sensor reads f_e + noise * force * N(0, 1) (10% -> 1 N standard deviation against f_d = 10 N);
each joint-angle sensor reads q + noise * angle_noise_scale * N(0, 1), with angle_noise_scale
= 1 mrad per unit noise by default... i.e. 10% -> 0.1 mrad, about 0.1 mm at the tip: 10% of the
nominal penetration f_d / k_e = 1 mm that the force channel regulates. Rates are not noisy.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import as_array_fields, check_range, concrete, pytree_dataclass
from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import ArmParams
from anfc_jax.sensors import SensorModel
from anfc_jax.surface import SurfaceParams

Array = jax.Array

PAPER_CASES = ("nominal", "stiffness", "mass", "joint_friction", "surface_friction", "noise")


@pytree_dataclass
class Scenario:
    """One simulated experiment.

    Attributes:
      arm, surface: the plant before the change.
      change_time: time of the step change (s).
      stiffness_factor, mass_factor, joint_friction_factor, surface_friction_factor:
        multipliers applied from change_time on (dimensionless, 1 = no change).
      noise: sensor noise as a fraction (see module docstring).
      angle_noise_scale: joint-angle noise standard deviation per unit `noise` (rad).
      radius: circle radius (m). force: desired normal force f_d (N).
      angular_speed: final angular speed on the circle (rad/s). ramp_time: ramp-in (s).
      sensors: encoders, estimated joint rates, force-sensor bias, lag and delay, sensing delay
        (`anfc_jax.sensors.SensorModel`; default: the paper's exact sensors).
      actuators: torque saturation and rate limits, motor lag, control period
        (`anfc_jax.actuators.ActuatorModel`; default: the paper's ideal actuators at 1 step).
    """

    arm: ArmParams = dataclasses.field(default_factory=ArmParams)
    surface: SurfaceParams = dataclasses.field(default_factory=SurfaceParams)
    change_time: Array = 5.0
    stiffness_factor: Array = 1.0
    mass_factor: Array = 1.0
    joint_friction_factor: Array = 1.0
    surface_friction_factor: Array = 1.0
    noise: Array = 0.0
    angle_noise_scale: Array = 1.0e-3
    radius: Array = 1.0
    force: Array = 10.0
    angular_speed: Array = 0.5
    ramp_time: Array = 1.0
    sensors: SensorModel = dataclasses.field(default_factory=SensorModel)
    actuators: ActuatorModel = dataclasses.field(default_factory=ActuatorModel)

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("Scenario", "change_time", self.change_time, 0.0, 1e6)
        for name in (
            "stiffness_factor",
            "mass_factor",
            "joint_friction_factor",
            "surface_friction_factor",
        ):
            check_range("Scenario", name, getattr(self, name), 0.0, 100.0, lo_open=True)
        check_range("Scenario", "noise", self.noise, 0.0, 10.0)
        check_range("Scenario", "angle_noise_scale", self.angle_noise_scale, 0.0, 1.0)
        check_range("Scenario", "force", self.force, 0.0, 1e4, lo_open=True)
        check_range("Scenario", "angular_speed", self.angular_speed, 0.0, 10.0)
        check_range("Scenario", "ramp_time", self.ramp_time, 0.0, 1e3)
        _check_reach(self)

    def plant_at(self, t: Array) -> tuple[ArmParams, SurfaceParams]:
        """The true arm and surface at time t (s): factors applied from change_time on."""
        after = t >= self.change_time

        def factor(f: Array) -> Array:
            return jnp.where(after, f, 1.0)

        fm, fj, fs = (
            factor(self.mass_factor),
            factor(self.joint_friction_factor),
            factor(self.surface_friction_factor),
        )
        arm = dataclasses.replace(
            self.arm,
            m1=self.arm.m1 * fm,
            m2=self.arm.m2 * fm,
            m3=self.arm.m3 * fm,
            waist_inertia=self.arm.waist_inertia * fm,
            joint_viscous=self.arm.joint_viscous * fj,
            joint_coulomb=self.arm.joint_coulomb * fj,
        )
        surface = dataclasses.replace(
            self.surface,
            stiffness=self.surface.stiffness * factor(self.stiffness_factor),
            g0=self.surface.g0 * fs,
            g1=self.surface.g1 * fs,
            g2=self.surface.g2 * fs,
        )
        return arm, surface


def _check_reach(sc: Scenario) -> None:
    """A circle the arm cannot reach (or reaches only through a singularity) is refused."""
    r, l2, l3 = concrete(sc.radius), concrete(sc.arm.l2), concrete(sc.arm.l3)
    if r is None or l2 is None or l3 is None:
        return
    lo, hi = np.abs(l2 - l3) * 1.02, (l2 + l3) * 0.98
    bad = ~((r > lo) & (r < hi))
    if np.any(bad):
        raise ValueError(
            f"Scenario.radius = {np.ravel(r)[0]:g} m is out of reach: allowed "
            f"({np.ravel(lo)[0]:g}, {np.ravel(hi)[0]:g}) m, between 1.02 |l2 - l3| and "
            "0.98 (l2 + l3), away from the elbow singularities"
        )


def paper_scenario(name: str) -> Scenario:
    """One of the paper's six cases: each change is +100% at t = 5 s; `noise` is 10%."""
    changes = {
        "nominal": {},
        "stiffness": {"stiffness_factor": 2.0},
        "mass": {"mass_factor": 2.0},
        "joint_friction": {"joint_friction_factor": 2.0},
        "surface_friction": {"surface_friction_factor": 2.0},
        "noise": {"noise": 0.1},
    }
    if name not in changes:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(PAPER_CASES)}")
    return Scenario(**changes[name])


def stack_scenarios(scenarios: list[Scenario]) -> Scenario:
    """One Scenario whose every numeric field has a leading batch axis."""
    if not scenarios:
        raise ValueError("stack_scenarios needs at least one scenario")
    scenarios = _common_options(scenarios)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def batch_size(sc: Scenario) -> int | None:
    """The leading batch size of a stacked scenario, or None for a single one."""
    return None if jnp.ndim(sc.radius) == 0 else int(jnp.shape(sc.radius)[0])


def _common_options(scenarios: list[Scenario]) -> list[Scenario]:
    """Members whose sensor or actuator options differ get the union switched on (an option at
    its "off" value changes nothing), so that they stack into one pytree."""
    out = list(scenarios)
    for part in ("sensors", "actuators"):
        union = sorted({a for sc in out for a in getattr(sc, part).active})
        if any(list(getattr(sc, part).active) != union for sc in out):
            out = [dataclasses.replace(sc, **{part: dataclasses.replace(
                getattr(sc, part), enable=tuple(union))}) for sc in out]  # fmt: skip
    return out


# ------------------------------------------------------------- issue 14: sensors, actuators
# Named scenarios beyond the paper's world: the nominal case with one realistic sensor,
# actuator or timing feature each (`realistic_scenario`). Kept in one block.

SENSING_CASES = (
    "encoders",
    "encoders_alpha_beta",
    "force_sensor_lag",
    "sensing_delay",
    "torque_limited",
    "motor_lag",
    "control_250hz",
)


def sensing_scenario(name: str) -> Scenario:
    """The nominal paper case with one sensor, actuator or timing feature (issue 14, part A).

    "encoders": 4096-count encoders, rates by finite difference and a 5 ms low-pass;
    "encoders_alpha_beta": the same encoders, rates by the alpha-beta filter;
    "force_sensor_lag": force sensor with a 5 ms low-pass, a 2-step delay and a 0.2 N bias;
    "sensing_delay": every sensor 2 steps late;
    "torque_limited": |tau_j| <= 12 N m and |dtau_j/dt| <= 500 N m/s on every joint;
    "motor_lag": a 5 ms first-order motor lag;
    "control_250hz": the controller every 4 physics steps (250 Hz at dt = 1 ms).
    """
    cases = {
        "encoders": {"sensors": SensorModel(encoder_counts=4096.0,
                                            rate_estimator="finite_difference")},
        "encoders_alpha_beta": {"sensors": SensorModel(encoder_counts=4096.0,
                                                       rate_estimator="alpha_beta")},
        "force_sensor_lag": {"sensors": SensorModel(force_time_constant=5.0e-3,
                                                    force_delay_steps=2, force_bias=0.2)},
        "sensing_delay": {"sensors": SensorModel(delay_steps=2)},
        "torque_limited": {"actuators": ActuatorModel(torque_limit=12.0,
                                                      torque_rate_limit=500.0)},
        "motor_lag": {"actuators": ActuatorModel(motor_time_constant=5.0e-3)},
        "control_250hz": {"actuators": ActuatorModel(control_period_steps=4)},
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(SENSING_CASES)}")
    return Scenario(**cases[name])


# --------------------------------------------------------- end issue 14: sensors, actuators
