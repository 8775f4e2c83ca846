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

The paper's six cases (`PAPER_CASES`, `paper_scenario`) stay beside the type: they are the
type's own defaults with one field changed each, and the simulator, the paper study, tuning and
comparisons use them. The named scenarios beyond the paper's world (other paths, sensors,
surfaces) are a catalogue of their own, `anfc_jax.catalogue`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import as_array_fields, concrete, pytree_dataclass
from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import ArmParams
from anfc_jax.paths import (
    ForceProfile,
    PathSpec,
    path_points,
    path_radius_range,
    start_point,
)
from anfc_jax.sensors import SensorModel
from anfc_jax.surface import SurfaceParams, nominal_surface, surface_fields, surface_over_points
from anfc_jax.validate import check_instance, check_number_fields, check_range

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
      path: the desired path (`anfc_jax.paths.PathSpec`; default: the paper's circle of
        `radius`); every kind runs on the phase of `angular_speed` and `ramp_time`.
      force_profile: f_d over time from `force` at t = 0 (`anfc_jax.paths.ForceProfile`;
        default: constant). `force` also scales the force-sensor noise.
      tilt_error, radius_error, offset_error: the controller's surface model errors (rad, m,
        m): its nominal surface (`Scenario.nominal_surface`) is the true `surface` tilted,
        resized and raised by these, anchored at the path's start (`anfc_jax.surface.
        nominal_surface`). A flat surface with a tilt or offset error is read as a "plane";
        radius_error applies to spheres and cylinders only.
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
    path: PathSpec = dataclasses.field(default_factory=PathSpec)
    force_profile: ForceProfile = dataclasses.field(default_factory=ForceProfile)
    tilt_error: Array = 0.0
    radius_error: Array = 0.0
    offset_error: Array = 0.0
    sensors: SensorModel = dataclasses.field(default_factory=SensorModel)
    actuators: ActuatorModel = dataclasses.field(default_factory=ActuatorModel)

    def __post_init__(self) -> None:
        for name, cls in _MODEL_FIELDS.items():
            check_instance("Scenario", name, getattr(self, name), cls)
        check_number_fields("Scenario", self, tuple(_MODEL_FIELDS))
        as_array_fields(self)
        check_range("Scenario", "radius", self.radius, 0.0, 10.0, lo_open=True)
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
        _check_surface_model(self)  # the fields' own ranges before the geometry they make
        _check_surface_reach(self)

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

    def nominal_surface(self) -> SurfaceParams:
        """The controller's model of the surface: the true one (before any change) with the
        model errors `tilt_error`, `radius_error`, `offset_error`, anchored at the path's start
        (`anfc_jax.paths.start_point`; `anfc_jax.surface.nominal_surface`). The flat default:
        the surface itself."""
        start = start_point(self)
        return nominal_surface(self.surface, start, self.tilt_error, self.radius_error,
                               self.offset_error)  # fmt: skip


_MODEL_FIELDS = {
    "arm": ArmParams,
    "surface": SurfaceParams,
    "path": PathSpec,
    "force_profile": ForceProfile,
    "sensors": SensorModel,
    "actuators": ActuatorModel,
}


def _reach_limits(sc: Scenario) -> tuple[np.ndarray, np.ndarray] | None:
    """The distances (m) from the shoulder that the arm reaches away from its singularities:
    ((1 + m) |l2 - l3|, (1 - m) (l2 + l3)), m = path.reach_margin; None if not concrete."""
    l2, l3 = concrete(sc.arm.l2), concrete(sc.arm.l3)
    if l2 is None or l3 is None:
        return None
    m = sc.path.reach_margin
    return np.abs(l2 - l3) * (1 + m), (l2 + l3) * (1 - m)


def _check_surface_reach(sc: Scenario) -> None:
    """The path lifted onto the surface (the arm presses there) must lie within the arm's reach
    from the shoulder (at x = 0): a surface far above or below the path is refused, naming the
    surface fields that place it."""
    kind = sc.surface.kind
    limits = _reach_limits(sc)
    if kind == "flat" or limits is None:
        return  # the flat surface is at the shoulder's height: `_check_reach` covers it
    pts = path_points(sc.path, sc.radius)
    if pts is None or np.ndim(limits[0]) or np.ndim(pts[0]) > 1:
        return  # traced or batched: the batch's members were checked one by one
    h = surface_over_points(sc.surface, *pts, owner="Scenario.surface")
    if h is None:
        return
    dist = np.sqrt(pts[0] ** 2 + pts[1] ** 2 + h**2)
    lo, hi = float(limits[0]), float(limits[1])
    if np.any(~((dist > lo) & (dist < hi))):
        raise ValueError(
            f"Scenario.surface ({kind}: {surface_fields(kind)}) is out of reach of the path: "
            f"its heights over the path span {np.min(h):g} to {np.max(h):g} m, so the tip would "
            f"be {np.min(dist):g} to {np.max(dist):g} m from the shoulder: allowed ({lo:g}, "
            f"{hi:g}) m (PathSpec.reach_margin = {sc.path.reach_margin:g})"
        )


def _check_surface_model(sc: Scenario) -> None:
    """The nominal surface's errors: ranges, the kinds they apply to, flat -> plane."""
    check_range("Scenario", "tilt_error", sc.tilt_error, -0.5, 0.5)
    check_range("Scenario", "radius_error", sc.radius_error, -10.0, 10.0)
    check_range("Scenario", "offset_error", sc.offset_error, -0.1, 0.1)
    kind = sc.surface.kind
    errs = {n: concrete(getattr(sc, n)) for n in ("tilt_error", "radius_error", "offset_error")}
    nonzero = {n for n, v in errs.items() if v is not None and np.any(v != 0.0)}
    if "radius_error" in nonzero and kind not in ("sphere", "cylinder"):
        raise ValueError(f"Scenario.radius_error = {np.ravel(errs['radius_error'])[0]:g} is out "
                         f"of range for a {kind!r} surface: allowed 0 (spheres and cylinders "
                         "only)")  # fmt: skip
    if "tilt_error" in nonzero and kind not in ("flat", "plane"):
        raise ValueError(f"Scenario.tilt_error = {np.ravel(errs['tilt_error'])[0]:g} is out of "
                         f"range for a {kind!r} surface: allowed 0 (planes only)")  # fmt: skip
    r, dr = concrete(sc.surface.shape_radius), errs["radius_error"]
    curved = kind in ("sphere", "cylinder")
    if curved and r is not None and dr is not None and np.any(r + dr < 0.05):
        raise ValueError(f"Scenario.radius_error = {np.min(dr):g} is out of range: allowed "
                         "shape_radius + radius_error >= 0.05 m")  # fmt: skip
    tilt = concrete(sc.surface.tilt)
    if (
        tilt is not None
        and errs["tilt_error"] is not None
        and np.any(np.abs(tilt + errs["tilt_error"]) > 1.0)
    ):
        raise ValueError("Scenario.tilt_error is out of range: allowed |surface.tilt + "
                         "tilt_error| <= 1 rad")  # fmt: skip
    if kind == "flat" and nonzero & {"tilt_error", "offset_error"}:
        object.__setattr__(sc, "surface", dataclasses.replace(sc.surface, kind="plane"))


def _check_reach(sc: Scenario) -> None:
    """A path the arm cannot reach (or reaches only through a singularity) is refused: every
    point within ((1 + m) |l2 - l3|, (1 - m) (l2 + l3)) of the waist axis, m = path.reach_margin
    (the circle: its radius; other paths: `paths.path_radius_range`)."""
    l2, l3 = concrete(sc.arm.l2), concrete(sc.arm.l3)
    span = path_radius_range(sc.path, sc.radius)
    if span is None or l2 is None or l3 is None:
        return
    m = sc.path.reach_margin
    lo, hi = np.abs(l2 - l3) * (1 + m), (l2 + l3) * (1 - m)
    if sc.path.kind == "circle":
        r = span[0]
        bad = ~((r > lo) & (r < hi))
        if np.any(bad):
            raise ValueError(
                f"Scenario.radius = {np.ravel(r)[0]:g} m is out of reach: allowed "
                f"({np.ravel(lo)[0]:g}, {np.ravel(hi)[0]:g}) m, between {1 + m:g} |l2 - l3| and "
                f"{1 - m:g} (l2 + l3), away from the elbow singularities"
            )
        return
    (r_min, r_max), shape = span, np.broadcast_shapes(np.shape(span[0]), np.shape(lo))
    bad = ~((np.broadcast_to(r_min, shape) > np.broadcast_to(lo, shape))
            & (np.broadcast_to(r_max, shape) < np.broadcast_to(hi, shape)))  # fmt: skip
    if np.any(bad):
        i = np.flatnonzero(np.ravel(bad))[0]
        pick = [np.ravel(np.broadcast_to(a, shape))[i] for a in (r_min, r_max, lo, hi)]
        raise ValueError(
            f"Scenario.path ({sc.path.kind}) spans {pick[0]:g} to {pick[1]:g} m from the waist "
            f"axis, out of reach: allowed ({pick[2]:g}, {pick[3]:g}) m, between {1 + m:g} "
            f"|l2 - l3| and {1 - m:g} (l2 + l3) (PathSpec.reach_margin = {m:g})"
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
    kinds = {(sc.surface.kind, sc.surface.concave) for sc in scenarios}
    if len(kinds) > 1:  # static: one compiled program per surface shape
        raise ValueError(f"stack_scenarios: surface.kind (and concave) must be the same in every "
                         f"member, got {sorted(kinds)}")  # fmt: skip
    for part in ("path", "force_profile"):  # static kinds: one compiled program each
        statics = {jax.tree_util.tree_structure(getattr(sc, part)) for sc in scenarios}
        if len(statics) > 1:
            kinds = sorted({repr(getattr(sc, part).kind) for sc in scenarios})
            raise ValueError(f"stack_scenarios: {part}.kind and its static fields must be the "
                             f"same in every member, got kinds {', '.join(kinds)}")  # fmt: skip
    scenarios = _common_options(scenarios)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def batch_size(sc: Scenario) -> int | None:
    """The leading batch size of a stacked scenario, or None for a single one."""
    return None if jnp.ndim(sc.radius) == 0 else int(jnp.shape(sc.radius)[0])


def _common_options(scenarios: list[Scenario]) -> list[Scenario]:
    """Members whose sensor or actuator options differ get the union switched on (an option at
    its "off" value changes nothing), so that they stack into one pytree."""
    out = list(scenarios)
    statics = {"sensors": ("rate_estimator", "force_delay_steps", "delay_steps"),
               "actuators": ("control_period_steps",)}  # fmt: skip
    for part, names in statics.items():
        for n in names:
            seen = sorted({repr(getattr(getattr(sc, part), n)) for sc in out})
            if len(seen) > 1:
                raise ValueError(
                    f"stack_scenarios: Scenario.{part}.{n} differs between members "
                    f"({', '.join(seen)}): allowed one value per stack (it is static)"
                )
    for part in ("sensors", "actuators"):
        union = sorted({a for sc in out for a in getattr(sc, part).active})
        if any(list(getattr(sc, part).active) != union for sc in out):
            out = [dataclasses.replace(sc, **{part: dataclasses.replace(
                getattr(sc, part), enable=tuple(union))}) for sc in out]  # fmt: skip
    return out


def check_horizon(sc: Scenario, n_steps: int) -> None:
    """Refuse a scenario whose static step counts do not fit a run of `n_steps` steps: a
    controller period longer than the run would never update the command."""
    period = sc.actuators.control_period_steps
    if period > n_steps:
        raise ValueError(
            f"Scenario.actuators.control_period_steps = {period} exceeds the run's {n_steps} "
            f"steps (duration / dt): allowed 1 to {n_steps}, or a longer run"
        )
