"""The controller interface: a pair of pure functions, like an optax GradientTransformation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

Array = jax.Array
Vec3 = tuple[Array, Array, Array]


class Measurement(NamedTuple):
    """What the sensors report at one step (possibly noisy).

    q: joint angles (rad); qd: joint rates (rad/s); f_e: normal force on the surface (N).
    """

    q: Vec3
    qd: Vec3
    f_e: Array


class SurfaceFrame(NamedTuple):
    """The controller's (nominal) surface frame at the measured tip, on a non-flat surface.

    normal, t1, t2: the nominal surface's unit outward normal and tangents at the measured tip
    ((t1, t2, normal) is (x1, x2, x3) on the flat surface); depth: the measured tip's nominal
    penetration along the normal (m); x_d, xd_d, xdd_d: the desired point, the path point
    (`Reference.x_d`) projected vertically onto the nominal surface, with its velocity and
    acceleration (m, m/s, m/s^2), 3 components each.
    """

    normal: Vec3
    t1: Vec3
    t2: Vec3
    depth: Array
    x_d: Vec3
    xd_d: Vec3
    xdd_d: Vec3


class Reference(NamedTuple):
    """The desired motion and force at one step.

    x_d, xd_d, xdd_d: desired tip position (m), velocity (m/s), acceleration (m/s^2) in the
    x1-x2 plane; f_d: desired normal force (N); frame: the nominal `SurfaceFrame` on a non-flat
    surface, None on the flat one (today's horizontal frame: x3 up, penetration -x3). Only
    controllers whose `ControllerKind.supports_surface_frame` is True are given a frame.
    """

    x_d: tuple[Array, Array]
    xd_d: tuple[Array, Array]
    xdd_d: tuple[Array, Array]
    f_d: Array
    frame: SurfaceFrame | None = None


class TipKinematics(NamedTuple):
    """What the loop passes a fast path as `pre`: the kinematics of the measured joint angles,
    the tip position x (m) and velocity xdot (m/s) computed from them (the plant's own when the
    measurement is exact)."""

    kin: Any
    x: Vec3
    xdot: Vec3


class Command(NamedTuple):
    """The controller's output: joint torques (N m) and diagnostics for the record.

    s: sliding vector in hybrid coordinates (eq. 14), m/s; k_hat: stiffness estimate (N/m);
    f_s_hat: estimated surface friction along x1, x2 (N).
    """

    tau: Vec3
    s: Vec3
    k_hat: Array
    f_s_hat: tuple[Array, Array]


class Controller(NamedTuple):
    """A controller: `init(model, gains) -> state`, `step(state, meas, ref, gains, dt)`.

    `model` is the nominal arm (`ArmParams`) the controller may know: the ANFC uses only its
    link lengths (the Jacobian from measured angles, as in the paper); computed torque uses all
    of it. `step` returns `(Command, new_state)`.
    """

    init: Callable[[Any, Any], Any]
    step: Callable[[Any, Measurement, Reference, Any, Array], tuple[Command, Any]]


def carrying_nominal_model(flat_init: Callable, flat_step: Callable) -> Controller:
    """The plain `Controller` of a fast path (`flat_init(model, gains)`, `flat_step(flat, meas,
    ref, gains, dt, model)`) whose constant is the nominal model: its state is (model, flat), so
    that `step` works outside the simulator, which passes the model itself."""

    def init(model: Any, gains: Any) -> tuple[Any, Any]:
        return model, flat_init(model, gains)

    def step(state: tuple[Any, Any], meas: Measurement, ref: Reference, gains: Any,
             dt: Array) -> tuple[Command, tuple[Any, Any]]:  # fmt: skip
        model, flat = state
        cmd, flat = flat_step(flat, meas, ref, gains, dt, model)
        return cmd, (model, flat)

    return Controller(init=init, step=step)
