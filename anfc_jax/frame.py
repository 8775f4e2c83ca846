"""The controller's side of the loop: how a controller is driven, and the surface frame it sees.

`driver` gives the loop one fast-path interface (`controllers.registry.FastPath`) for every
controller: its own fast path, or `PlainDriver` around its plain `Controller(init, step)`; on a
non-flat surface `Framed` hands it the nominal `SurfaceFrame` at the measured tip. The recorded
desired point and the tangential position error are defined here as well, on the true surface.
"""

from __future__ import annotations

from typing import Any

import jax

from anfc_jax.arm import ArmParams, kinematics, tip_position, tip_velocity
from anfc_jax.controllers.base import (
    Command,
    Controller,
    Measurement,
    Reference,
    SurfaceFrame,
    TipKinematics,
)
from anfc_jax.controllers.registry import ControllerKind, FastPath, names, resolve
from anfc_jax.plant import Contact
from anfc_jax.surface import SurfaceParams, depth_and_normal, lift, surface_height, tangents

Array = jax.Array
Vec3 = tuple[Array, Array, Array]


class PlainDriver:
    """The fast-path interface around a plain `Controller`: its state is the controller's own,
    its step `Controller.step` (for a stacked batch the loop `vmap`s over the members)."""

    def __init__(self, ctrl: Controller) -> None:
        self.ctrl = ctrl

    def prepare(self, gains: Any, dt: Array) -> None:
        return None

    def flat_init(self, model: ArmParams, gains: Any) -> Any:
        return self.ctrl.init(model, gains)

    def flat_step(self, state: Any, meas: Measurement, ref: Reference, gains: Any, dt: Array,
                  model: ArmParams, pre: TipKinematics | None = None, c: Any = None
                  ) -> tuple[Command, Any]:  # fmt: skip
        return self.ctrl.step(state, meas, ref, gains, dt)


def driver(kind: ControllerKind) -> FastPath:
    """The interface the loop drives `kind` through: its fast path, else `PlainDriver`."""
    return kind.fast if kind.fast is not None else PlainDriver(kind.controller)


def desired_point(surface: SurfaceParams, ref: Reference) -> Vec3:
    """The recorded `x_des` (m): the path point projected vertically onto the true surface and
    pressed in along its normal to the depth f_d / k_e at which the surface gives f_d (on the
    flat surface (x_d1, x_d2, -f_d / k_e))."""
    if surface.kind == "flat":
        return ref.x_d[0], ref.x_d[1], -ref.f_d / surface.stiffness
    p = (ref.x_d[0], ref.x_d[1], surface_height(surface, ref.x_d[0], ref.x_d[1]))
    _, n = depth_and_normal(surface, p)
    depth = ref.f_d / surface.stiffness
    return tuple(p[i] - depth * n[i] for i in range(3))


def position_error_sq(surface: SurfaceParams, con: Contact, ref: Reference) -> Array:
    """The squared position error (m^2): on the flat surface the x1-x2 distance to the path
    point; else |e - (e.n) n|^2 for e = `desired_point` - x and n the true normal at the tip,
    the error in the tangent plane."""
    x = con.x
    if con.local is None:
        return (x[0] - ref.x_d[0]) ** 2 + (x[1] - ref.x_d[1]) ** 2
    n = con.local.normal
    e = tuple(d - xi for d, xi in zip(desired_point(surface, ref), x, strict=True))
    e_n = e[0] * n[0] + e[1] * n[1] + e[2] * n[2]
    return e[0] ** 2 + e[1] ** 2 + e[2] ** 2 - e_n * e_n


def surface_frame(nominal: SurfaceParams, x: Vec3, ref: Reference) -> SurfaceFrame:
    """The controller's nominal `SurfaceFrame` at the measured tip x (m): the normal, tangents
    and penetration there, and the path point lifted onto the nominal surface."""
    depth, n = depth_and_normal(nominal, x)
    t1, t2 = tangents(n)
    x_d, xd_d, xdd_d = lift(nominal, ref.x_d, ref.xd_d, ref.xdd_d)
    return SurfaceFrame(normal=n, t1=t1, t2=t2, depth=depth, x_d=x_d, xd_d=xd_d, xdd_d=xdd_d)


class Framed:
    """A driver whose step is given the nominal `SurfaceFrame` at the measured tip in
    `Reference.frame` (a non-flat surface; the controller supports frames)."""

    def __init__(self, impl: FastPath, nominal: SurfaceParams) -> None:
        self.impl, self.nominal = impl, nominal

    def prepare(self, gains: Any, dt: Array) -> Any:
        return self.impl.prepare(gains, dt)

    def flat_init(self, model: ArmParams, gains: Any) -> Any:
        return self.impl.flat_init(model, gains)

    def flat_step(self, state: Any, meas: Measurement, ref: Reference, gains: Any, dt: Array,
                  model: ArmParams, pre: TipKinematics | None = None, c: Any = None
                  ) -> tuple[Command, Any]:  # fmt: skip
        if pre is None:
            kin = kinematics(model, *meas.q)
            pre = TipKinematics(kin, tip_position(kin), tip_velocity(model, kin, *meas.qd))
        ref = ref._replace(frame=surface_frame(self.nominal, pre[1], ref))
        return self.impl.flat_step(state, meas, ref, gains, dt, model, pre, c)


def check_surface_frame(kind: ControllerKind, surface: SurfaceParams) -> None:
    """A non-flat surface needs a controller that works in the surface frame (before tracing)."""
    if surface.kind == "flat" or kind.supports_surface_frame:
        return
    ok = [n for n in names() if resolve(n).supports_surface_frame]
    raise ValueError(
        f"controller {kind.name!r} does not support a non-flat surface (surface.kind = "
        f"{surface.kind!r}): allowed kind 'flat', or a controller with a surface frame: "
        f"{', '.join(ok)}"
    )
