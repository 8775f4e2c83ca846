"""The catalogue of named scenarios beyond the paper's world, by family, behind one lookup.

Each is the nominal paper case (`anfc_jax.scenario.Scenario()`) with one thing changed:

- ``paths`` (`path_scenario`): another desired path, a desired-force profile, or a pass near
  a singularity;
- ``sensing`` (`sensing_scenario`): one realistic sensor, actuator or timing feature;
- ``surfaces`` (`surface_scenario`): a curved or tilted surface, or a wrong surface model.

`named_scenario` looks any name up, the paper's six cases (`anfc_jax.scenario.paper_scenario`)
included; `WORLD_CASES` lists the names by family. A sweep's ``[space]`` table names its base
scenario this way (``base = "figure_eight"``).
"""

from __future__ import annotations

import numpy as np

from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import ArmParams
from anfc_jax.paths import ForceProfile, PathSpec, fourier_from_waypoints
from anfc_jax.scenario import PAPER_CASES, Scenario, paper_scenario
from anfc_jax.sensors import SensorModel
from anfc_jax.surface import SurfaceParams

__all__ = [
    "PATH_CASES",
    "SENSING_CASES",
    "SURFACE_CASES",
    "WORLD_CASES",
    "named_scenario",
    "path_scenario",
    "sensing_scenario",
    "surface_scenario",
]

# ---------------------------------------------------------------- paths, force profiles
# Named scenarios with another path, a desired-force profile or a pass near a singularity
# (`path_scenario`): the nominal plant otherwise.

PATH_CASES = (
    "figure_eight",
    "rounded_rectangle",
    "strokes",
    "waypoints",
    "force_steps",
    "force_ramp",
    "near_boundary",
    "near_shoulder",
)
# a closed triangle of 12 waypoints about (0.8, 0) (m), fitted with 5 harmonics
_TRIANGLE = np.array([(0.8 + 0.25 * np.cos(a), 0.25 * np.sin(a)) for a in (0, 2.094, 4.189)])
_WAYPOINTS = np.concatenate(
    [np.linspace(_TRIANGLE[i], _TRIANGLE[(i + 1) % 3], 4, endpoint=False) for i in range(3)]
)


def path_scenario(name: str) -> Scenario:
    """The nominal paper case on another path or force profile.

    "figure_eight": a lemniscate of Gerono about (0.75, 0) m, lobes along x2 (0.6 m by 0.3 m),
    1 rad/s (0.42 m/s at the crossing); "rounded_rectangle": a superellipse (n = 4) of half
    sides 0.15 m (x1) and 0.3 m (x2) about (0.8, 0) m, 1 rad/s; "strokes": 0.5 m strokes along x2
    through (0.8, 0) m, 2 rad/s (1.6 s a stroke, 0.42 m/s cruising); "waypoints": a 5-harmonic
    fit to 12 waypoints on a triangle about (0.8, 0) m, 1 rad/s; "force_steps": the circle with
    f_d 10 -> 15 N at 4 s -> 7 N at 7 s (jumps); "force_ramp": the circle with f_d ramping 10 ->
    20 N over 3-5 s and back to 10 N by 8 s; "near_boundary": radial strokes from 0.8 m to
    0.99998 (l2 + l3) (the elbow within 0.7 deg of straight at the far end), 2 rad/s;
    "near_shoulder": an arm with l2 = l3 = 0.55 m stroking along x2 at x1 = 0.05 m, past the
    waist axis at 5 cm (the shoulder singularity, the elbow nearly folded), 2 rad/s. The two
    "near_" cases have no surface friction, so that computed torque's coupling of friction
    along radial motion into its force channel (it breaks the other paths) does not hide what
    the Jacobian inverse does; compare `CtmGains()` (damped) with `CtmGains(dls_damping=0)`.
    """
    half_pi = float(np.pi / 2)
    frictionless = SurfaceParams(g0=0.0, g1=0.0, g2=0.0)
    cases = {
        "figure_eight": {"path": PathSpec(kind="figure_eight", center_x=0.75, a=0.3, b=0.3,
                                          angle=half_pi), "angular_speed": 1.0},
        "rounded_rectangle": {"path": PathSpec(kind="rounded_rectangle", center_x=0.8, a=0.15,
                                               b=0.3, exponent=4.0), "angular_speed": 1.0},
        "strokes": {"path": PathSpec(kind="strokes", center_x=0.8, a=0.25, angle=half_pi),
                    "angular_speed": 2.0},
        "waypoints": {"path": fourier_from_waypoints(_WAYPOINTS, 5), "angular_speed": 1.0},
        "force_steps": {"force_profile": ForceProfile(kind="steps", times=(4.0, 7.0),
                                                      levels=(15.0, 7.0))},
        "force_ramp": {"force_profile": ForceProfile(kind="ramp", times=(3.0, 5.0, 8.0),
                                                     levels=(10.0, 20.0, 10.0))},
        "near_boundary": {"path": PathSpec(kind="strokes", center_x=0.94999, a=0.14999,
                                           reach_margin=1e-5), "angular_speed": 2.0,
                          "surface": frictionless},
        "near_shoulder": {"arm": ArmParams(l2=0.55, l3=0.55),
                          "path": PathSpec(kind="strokes", center_x=0.05, a=0.4, angle=half_pi),
                          "angular_speed": 2.0, "surface": frictionless},
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(PATH_CASES)}")
    return Scenario(**cases[name])



# ----------------------------------------------------------------------- sensors, actuators
# Named scenarios beyond the paper's world: the nominal case with one realistic sensor,
# actuator or timing feature each (`sensing_scenario`).

SENSING_CASES = (
    "encoders",
    "encoders_alpha_beta",
    "force_sensor_lag",
    "force_sensor_bias",
    "sensing_delay",
    "torque_limited",
    "torque_rate_limited",
    "motor_lag",
    "control_250hz",
)


def sensing_scenario(name: str) -> Scenario:
    """The nominal paper case with one sensor, actuator or timing feature.

    "encoders": 4096-count encoders, rates by finite difference and a 5 ms low-pass;
    "encoders_alpha_beta": the same encoders, rates by the alpha-beta filter;
    "force_sensor_lag": force sensor with a 5 ms low-pass and a 2-step delay;
    "force_sensor_bias": force sensor reading 0.5 N high;
    "sensing_delay": every sensor 2 steps late;
    "torque_limited": |tau_j| <= 8 N m on every joint (the working ANFC peaks near 10 N m);
    "torque_rate_limited": |dtau_j/dt| <= 100 N m/s on every joint;
    "motor_lag": a 5 ms first-order motor lag;
    "control_250hz": the controller every 4 physics steps (250 Hz at dt = 1 ms).
    """
    cases = {
        "encoders": {"sensors": SensorModel(encoder_counts=4096.0,
                                            rate_estimator="finite_difference")},
        "encoders_alpha_beta": {"sensors": SensorModel(encoder_counts=4096.0,
                                                       rate_estimator="alpha_beta")},
        "force_sensor_lag": {"sensors": SensorModel(force_time_constant=5.0e-3,
                                                    force_delay_steps=2)},
        "force_sensor_bias": {"sensors": SensorModel(force_bias=0.5)},
        "sensing_delay": {"sensors": SensorModel(delay_steps=2)},
        "torque_limited": {"actuators": ActuatorModel(torque_limit=8.0)},
        "torque_rate_limited": {"actuators": ActuatorModel(torque_rate_limit=100.0)},
        "motor_lag": {"actuators": ActuatorModel(motor_time_constant=5.0e-3)},
        "control_250hz": {"actuators": ActuatorModel(control_period_steps=4)},
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(SENSING_CASES)}")
    return Scenario(**cases[name])



# -------------------------------------------------------------------------- surfaces
# Named scenarios on curved and tilted surfaces, and with a wrong surface model: the nominal
# paper case (10 N on the R = 1 m circle) on another surface (`surface_scenario`). Each shape
# is placed so that the path's start (1, 0) lies on it: the arm starts there.

SURFACE_CASES = (
    "tilted_5deg",
    "tilt_error_0p1deg",
    "tilt_error_2deg",
    "tilted_5deg_tilt_error_2deg",
    "sphere_convex",
    "sphere_concave",
    "cylinder_convex",
    "cylinder_concave",
    "radius_error_sphere",
    "wavy",
)


def surface_scenario(name: str) -> Scenario:
    """The nominal paper case on one of the `SURFACE_CASES` surfaces.

    "tilted_5deg": a plane through the origin, its normal 5 deg from vertical, leaning towards
    +x1 (the path climbs and falls by 8.7 cm); "tilt_error_0p1deg", "tilt_error_2deg": the flat
    surface, the controller's model tilted 0.1 or 2 deg (towards +x1, anchored at the start:
    3.5 mm or 7 cm wrong across the circle); "tilted_5deg_tilt_error_2deg": both;
    "sphere_convex" / "sphere_concave": a dome / a bowl of radius 10 m whose top / bottom is the
    path's start (the far side of the circle is 20 cm lower / higher); "cylinder_convex" /
    "cylinder_concave": a horizontal rod / trough of radius 5 m, axis along x1 through x2 = 0
    (10 cm lower / higher at x2 = +-1); "radius_error_sphere": the dome, modelled with radius
    8 m; "wavy": x3 = 1 cm sin(10 x1) (slope 0.1).
    """
    deg = np.pi / 180.0
    cases = {
        "tilted_5deg": dict(surface=SurfaceParams(kind="plane", tilt=5 * deg)),
        "tilt_error_0p1deg": dict(tilt_error=0.1 * deg),
        "tilt_error_2deg": dict(tilt_error=2 * deg),
        "tilted_5deg_tilt_error_2deg": dict(surface=SurfaceParams(kind="plane", tilt=5 * deg),
                                            tilt_error=2 * deg),
        "sphere_convex": dict(surface=SurfaceParams(kind="sphere", centre=(1.0, 0.0, -10.0),
                                                    shape_radius=10.0)),
        "sphere_concave": dict(surface=SurfaceParams(kind="sphere", concave=True,
                                                     centre=(1.0, 0.0, 10.0), shape_radius=10.0)),
        "cylinder_convex": dict(surface=SurfaceParams(kind="cylinder", centre=(0.0, 0.0, -5.0),
                                                      shape_radius=5.0)),
        "cylinder_concave": dict(surface=SurfaceParams(kind="cylinder", concave=True,
                                                       centre=(0.0, 0.0, 5.0), shape_radius=5.0)),
        "radius_error_sphere": dict(surface=SurfaceParams(kind="sphere", centre=(1.0, 0.0, -10.0),
                                                          shape_radius=10.0), radius_error=-2.0),
        "wavy": dict(surface=SurfaceParams(kind="wavy", amplitude=0.01, wavenumber=10.0)),
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(SURFACE_CASES)}")
    return Scenario(**cases[name])



# --------------------------------------------------------------- all named scenarios
# The paper's six cases and the named scenarios beyond the paper's world, by family, behind
# one lookup.

WORLD_CASES = {
    "paper": PAPER_CASES,
    "paths": PATH_CASES,
    "sensing": SENSING_CASES,
    "surfaces": SURFACE_CASES,
}


def named_scenario(name: str) -> Scenario:
    """Any named scenario: a paper case or one beyond the paper's world (`WORLD_CASES`)."""
    makers = {"paper": paper_scenario, "paths": path_scenario, "sensing": sensing_scenario,
              "surfaces": surface_scenario}  # fmt: skip
    for family, names in WORLD_CASES.items():
        if name in names:
            return makers[family](name)
    allowed = "; ".join(f"{f}: {', '.join(n)}" for f, n in WORLD_CASES.items())
    raise ValueError(f"scenario name {name!r} is unknown: allowed {allowed}")

