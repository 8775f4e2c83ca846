"""The controller's side of the loop: the surface frame it sees, and the errors on the true one.

On a non-flat surface `framed` wraps a `Controller` so that its step is handed the nominal
`SurfaceFrame` at the measured tip. The recorded desired point and the tangential position
error are defined here as well, on the true surface.
"""

from __future__ import annotations

from typing import Any

import jax

from anfc_jax.controllers.base import (
    Command,
    Controller,
    Measurement,
    Reference,
    StepContext,
    SurfaceFrame,
)
from anfc_jax.controllers.registry import ControllerKind, names, resolve
from anfc_jax.plant import Contact
from anfc_jax.surface import SurfaceParams, depth_and_normal, lift, surface_height, tangents

Array = jax.Array
Vec3 = tuple[Array, Array, Array]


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


def framed(ctrl: Controller, nominal: SurfaceParams) -> Controller:
    """`ctrl` with its step given the nominal `SurfaceFrame` at the measured tip in
    `Reference.frame` (a non-flat surface; the controller supports frames)."""

    def step(state: Any, meas: Measurement, ref: Reference, gains: Any, ctx: StepContext
             ) -> tuple[Command, Any]:  # fmt: skip
        ref = ref._replace(frame=surface_frame(nominal, ctx.tip.x, ref))
        return ctrl.step(state, meas, ref, gains, ctx)

    return ctrl._replace(step=step)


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
