"""The plant: the arm on the surface, its contact forces and one integration step.

`contact` evaluates the tip's kinematics and the surface's normal force (eq. 8) and friction
(eq. 9) at a state; an integrator (`SemiImplicitEuler`, `RK4`: values, named by
`INTEGRATORS` at the command-line and config boundary, `as_integrator`) advances the arm one
step under torques held over it (semi-implicit Euler with the joint friction taken implicitly,
or RK4 with the contact re-evaluated at every stage); `integrate` is the same by name or value.
Everything is written on scalars, so that for a stacked batch every value is a (B,) array and
the step is elementwise over the batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from anfc_jax._pytree import pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    Kinematics,
    damped_mass,
    inverse_kinematics,
    jacobian_inverse_apply,
    joint_force_balance,
    joint_friction_slopes,
    kinematics,
    mass_entries,
    solve_mass,
    tip_position,
    tip_velocity,
)
from anfc_jax.paths import start_point
from anfc_jax.scenario import Scenario
from anfc_jax.surface import (
    SurfaceContact,
    SurfaceParams,
    contact_tip_force,
    depth_and_normal,
    normal_force,
    stribeck_friction,
    surface_contact,
    surface_height,
)

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

# Runaway limits that flag a divergence (besides any non-finite value).
RUNAWAY = {"joint_rate": 200.0, "penetration": 0.2, "torque": 1.0e5}


@pytree_dataclass
class PlantState:
    """Joint angles q (rad) and rates qd (rad/s), one scalar per joint."""

    q: Vec3
    qd: Vec3


class Contact(NamedTuple):
    """The arm's contact with the surface at one state.

    kin: the kinematics at the joint angles; x, v: tip position (m) and velocity (m/s);
    f_e: normal force (N, eq. 8); f_s: surface friction (N, eq. 9) along the tangents t1, t2
    (x1, x2 on the flat surface; the force on the tip is -f_s); local: on a non-flat surface
    the `SurfaceContact` there (its tangents, outward normal and penetration along it), None on
    the flat one, whose frame is the world's (x3 up, penetration -x3).
    """

    kin: Kinematics
    x: Vec3
    v: Vec3
    f_e: Array
    f_s: tuple[Array, Array]
    local: SurfaceContact | None = None

    def tip_force(self) -> Vec3:
        """The surface's force on the tip (N): f_e n - f_s in world coordinates."""
        if self.local is None:
            return -self.f_s[0], -self.f_s[1], self.f_e
        return contact_tip_force(self.f_e, self.local)

    def height(self) -> Array:
        """The tip's height above the true surface (m): x3 on the flat one, -penetration else."""
        return self.x[2] if self.local is None else -self.local.depth


def contact(arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3) -> Contact:
    """The `Contact` at joint angles q (rad) and rates qd (rad/s): on the flat surface the
    friction is along x1, x2; on any other `SurfaceParams.kind` along its local tangents."""
    kin = kinematics(arm, *q)
    x = tip_position(kin)
    v = tip_velocity(arm, kin, *qd)
    if surface.kind != "flat":  # the true local normal and tangent plane
        f_e, local = surface_contact(surface, x, v)
        return Contact(kin, x, v, f_e, (local.f1, local.f2), local)
    f_e = normal_force(surface, x[2], v[2])
    return Contact(kin, x, v, f_e, stribeck_friction(surface, v[0], v[1], f_e))


def joint_acceleration(
    arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3, tau: Vec3
) -> Vec3:
    """qdd (rad/s^2) of the arm on the surface under joint torques tau (N m), eqs (1), (8), (9)."""
    return _acceleration(arm, contact(arm, surface, q, qd), qd, tau)


def _acceleration(
    arm: ArmParams, con: Contact, qd: Vec3, tau: Vec3, implicit_dt: Array | None = None
) -> Vec3:
    """qdd; with `implicit_dt`, the joint friction is taken linearly implicitly over that step:
    (M + dt dD/dqd) qdd = rhs, so that qd + dt qdd is a backward-Euler step in the friction."""
    rhs = joint_force_balance(arm, con.kin, qd, tau, con.tip_force())
    m = mass_entries(arm, con.kin)
    if implicit_dt is not None:
        m = damped_mass(m, implicit_dt, joint_friction_slopes(arm, *qd))
    return solve_mass(m, *rhs)


def _axpy(a: Array, x: Vec3, y: Vec3) -> Vec3:
    return tuple(yi + a * xi for xi, yi in zip(x, y, strict=True))


def _acc_fn(arm: ArmParams, surface: SurfaceParams, tau: Vec3):  # noqa: ANN202
    def acc(q, qd, con=None, implicit_dt=None):  # noqa: ANN001, ANN202
        con = contact(arm, surface, q, qd) if con is None else con
        return _acceleration(arm, con, qd, tau, implicit_dt)

    return acc


class Integrator(Protocol):
    """One step of the plant: `step(arm, surface, state, tau, dt, con) -> PlantState` with
    torques held constant (zero-order hold); `con` is `contact(arm, surface, state.q,
    state.qd)`, already computed by the caller. `name` is its name in configs."""

    name: ClassVar[str]

    def step(self, arm: ArmParams, surface: SurfaceParams, state: PlantState, tau: Vec3,
             dt: Array, con: Contact) -> PlantState: ...  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SemiImplicitEuler:
    """Semi-implicit Euler: the rates from the accelerations at the step's start, the joint
    friction linearly implicit, then the angles from the new rates."""

    name: ClassVar[str] = "semi_implicit_euler"

    def step(self, arm: ArmParams, surface: SurfaceParams, state: PlantState, tau: Vec3,
             dt: Array, con: Contact) -> PlantState:  # fmt: skip
        q, qd = state.q, state.qd
        acc = _acc_fn(arm, surface, tau)
        # joint friction linearly implicit: the smoothed Coulomb term is a stiff damper on the
        # light elbow that explicit Euler cannot hold at dt = 1 ms (docs/model.md, "Integration")
        qd_new = _axpy(dt, acc(q, qd, con, implicit_dt=dt), qd)
        return PlantState(q=_axpy(dt, qd_new, q), qd=qd_new)


@dataclasses.dataclass(frozen=True)
class RK4:
    """Classical fourth-order Runge-Kutta, the contact re-evaluated at every stage."""

    name: ClassVar[str] = "rk4"

    def step(self, arm: ArmParams, surface: SurfaceParams, state: PlantState, tau: Vec3,
             dt: Array, con: Contact) -> PlantState:  # fmt: skip
        q, qd = state.q, state.qd
        acc = _acc_fn(arm, surface, tau)
        a1 = acc(q, qd, con)
        q2, qd2 = _axpy(dt / 2, qd, q), _axpy(dt / 2, a1, qd)
        a2 = acc(q2, qd2)
        q3, qd3 = _axpy(dt / 2, qd2, q), _axpy(dt / 2, a2, qd)
        a3 = acc(q3, qd3)
        q4, qd4 = _axpy(dt, qd3, q), _axpy(dt, a3, qd)
        a4 = acc(q4, qd4)
        q_new = tuple(q[i] + dt / 6 * (qd[i] + 2 * qd2[i] + 2 * qd3[i] + qd4[i]) for i in range(3))
        qd_new = tuple(qd[i] + dt / 6 * (a1[i] + 2 * a2[i] + 2 * a3[i] + a4[i]) for i in range(3))
        return PlantState(q=q_new, qd=qd_new)


INTEGRATOR_TYPES: dict[str, type] = {c.name: c for c in (SemiImplicitEuler, RK4)}
INTEGRATORS = tuple(INTEGRATOR_TYPES)  # the names configs and the command line accept


def as_integrator(integrator: str | Integrator) -> Integrator:
    """The integrator a name (`INTEGRATORS`) stands for, or the integrator itself."""
    if isinstance(integrator, str):
        if integrator not in INTEGRATOR_TYPES:
            raise ValueError(
                f"integrator {integrator!r} is unknown: allowed {', '.join(INTEGRATORS)}"
            )
        return INTEGRATOR_TYPES[integrator]()
    if not callable(getattr(integrator, "step", None)):
        raise ValueError(
            f"integrator = {integrator!r}: allowed {', '.join(INTEGRATORS)} or an object with "
            "a step(arm, surface, state, tau, dt, con) method"
        )
    return integrator


def integrate(
    integrator: str | Integrator,
    arm: ArmParams,
    surface: SurfaceParams,
    state: PlantState,
    tau: Vec3,
    dt: Array,
    con: Contact | None = None,
) -> PlantState:
    """One step of the plant by `integrator` (a name or an `Integrator`) with torques held
    constant (zero-order hold); `con`, if given, is `contact(arm, surface, state.q, state.qd)`,
    already computed by the caller."""
    con = contact(arm, surface, state.q, state.qd) if con is None else con
    return as_integrator(integrator).step(arm, surface, state, tau, dt, con)


def initial_state(sc: Scenario) -> PlantState:
    """At rest on the surface at the path's start (`paths.start_point`: (R, 0) on the circle),
    pressed in to the static penetration f_d / k_e (on a non-flat surface: at the true surface
    point above the start, pressed in along its normal)."""
    x1, x2 = start_point(sc)
    x0 = jnp.stack([x1, x2, -sc.force / sc.surface.stiffness])
    if sc.surface.kind != "flat":  # on the true surface above the start, along its normal
        p = (x1, x2, surface_height(sc.surface, x1, x2))
        _, n = depth_and_normal(sc.surface, p)
        depth = sc.force / sc.surface.stiffness
        x0 = jnp.stack([p[i] - depth * n[i] for i in range(3)])
    q = inverse_kinematics(sc.arm, x0)
    z = jnp.zeros_like(sc.radius)
    return PlantState(q=(q[0], q[1], q[2]), qd=(z, z, z))


def cartesian_energy(arm: ArmParams, kin: Kinematics, s_cart: Vec3) -> Array:
    """1/2 s^T M_x s (J) for a Cartesian vector s, as 1/2 v^T M v with v = J^{-1} s."""
    v = jacobian_inverse_apply(arm, kin, *s_cart)
    m = mass_entries(arm, kin)
    return 0.5 * (
        m.m11 * v[0] ** 2 + m.m22 * v[1] ** 2 + 2 * m.m23 * v[1] * v[2] + m.m33 * v[2] ** 2
    )


def runaway_check(tau: Vec3, qd: Vec3, x3: Array) -> tuple[Array, Array]:
    """(ok, max |tau|): False once the torque, a joint rate or the penetration runs away
    (`RUNAWAY`). NaN fails every comparison, and the bounds on the torque and the joint rates
    imply that every new plant and built-in controller state value is finite, so those state
    leaves need not be scanned one by one."""
    tau_max = functools.reduce(jnp.maximum, [jnp.abs(a) for a in tau])
    rate = functools.reduce(jnp.maximum, [jnp.abs(a) for a in qd])
    ok = (
        (rate < RUNAWAY["joint_rate"])
        & (-x3 < RUNAWAY["penetration"])
        & (tau_max < RUNAWAY["torque"])
    )
    return ok, tau_max
