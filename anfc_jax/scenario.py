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
from anfc_jax.arm import ArmParams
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
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def batch_size(sc: Scenario) -> int | None:
    """The leading batch size of a stacked scenario, or None for a single one."""
    return None if jnp.ndim(sc.radius) == 0 else int(jnp.shape(sc.radius)[0])
