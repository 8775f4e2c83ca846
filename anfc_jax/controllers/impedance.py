"""Cartesian impedance control with force tracking (a rival): the nominal model.

Impedance (Hogan 1985, "Impedance control: an approach to manipulation"): the controller makes
the tip behave as a spring-damper about a moving reference x_r, here with the arm's own
Cartesian inertia kept (no inertia shaping, so no tangential force sensor is needed; only f_e is
measured; Ott, "Cartesian Impedance Control of Redundant and Flexible-Joint Robots",
Springer, 2008). With the nominal model's M, C, G, D (eq. 7) and J (eq. 4):

  F   = K (x_r - x) + B (xd_r - xdot)                                      (N, per channel)
  tau = M J^{-1} (a_ff - Jdot qd) + C qd + G + D + J^T F,   a_ff = (xdd_d1, xdd_d2, 0),

so that on the nominal plant M_x(q) (xdd - a_ff) + B (xdot - xd_r) + K (x - x_r) = f_tip
(M_x = J^{-T} M J^{-1}, eq. 6; f_tip the surface's force on the tip): a mass-spring-damper
in every channel, coupled only through M_x. x_r = (x_d1, x_d2, x3_r), xd_r = (xd_d1, xd_d2, 0).

Normal channel: at rest the impedance balances the contact force, f_e = K3 (x3 - x3_r), so the
reference penetration sets the force. It is a feed-forward for the nominal stiffness plus an
integral of the force error (the outer loop):

  x3_r = -f_d (1 / k_nominal + 1 / K3) + z,      z' = k_i (f_meas - f_d),   |z| <= depth_max.

On the nominal surface z = 0 gives f_e = f_d; on any other stiffness the integral removes the
offset that a fixed reference leaves (k_e = 2 k_nominal, K3 = k_nominal / 2: 12 N instead of
10; `k_i = 0` is that pure impedance). z' = -k_i (f_d - f_e) is the direct adaptive
force-tracking law of Seraji & Colbaugh ("Force tracking in impedance control", IJRR 16(1),
1997) reduced to its integral part, and the reference-update Phi(t) = Phi(t - lambda) +
eta (f_d - f_e) / b of Jung, Hsia & Bonitz ("Force tracking impedance control of robot
manipulators under unknown environment", IEEE TCST 12(3), 2004) with lambda = dt. Chosen
because it needs neither the surface's location nor its stiffness (the ANFC knows neither),
has one gain, and its steady state is f_e = f_d for any stiffness. Anti-windup by clamping: z is
kept in [-depth_max, depth_max] (the integration stops at the bound), so off the surface, where
f_e = 0 and the integral runs, the reference goes at most depth_max below the feed-forward.

Knows the nominal model: M, C, G, D and J for the feed-forward and gravity compensation, and
the nominal stiffness k_nominal for the reference's feed-forward (not for the steady state).
No surface-friction compensation: the tangential stiffness K takes it (f_s / K of error).
Finiteness: z is clamped and its update is finite whenever the measured force is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    coriolis_vector,
    gravity_terms,
    jacobian_dot_qd,
    jacobian_inverse_apply,
    jacobian_transpose_apply,
    joint_friction_terms,
    mass_entries,
)
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference, StepContext
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.validate import check_range

Array = jax.Array


@pytree_dataclass
class ImpedanceGains:
    """Impedance gains, per Cartesian channel (x1, x2 tangential; x3 normal).

    Attributes:
      K: desired stiffness (N/m). B: desired damping (N s/m).
      k_i: integral gain of the force loop (m/(N s)): the reference penetration's rate per N of
        force error; 0 is pure impedance with a fixed reference.
      depth_max: anti-windup bound on the integral shift z of the reference (m).
      k_nominal: the surface stiffness assumed by the reference's feed-forward (N/m).
    """

    K: Array = (5000.0, 5000.0, 5000.0)
    B: Array = (150.0, 150.0, 100.0)
    k_i: Array = 5.0e-3
    depth_max: Array = 0.02
    k_nominal: Array = 1.0e4

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("ImpedanceGains", "K", self.K, 0.0, 1e7, lo_open=True)
        check_range("ImpedanceGains", "B", self.B, 0.0, 1e6)
        check_range("ImpedanceGains", "k_i", self.k_i, 0.0, 10.0)
        check_range("ImpedanceGains", "depth_max", self.depth_max, 0.0, 0.2)
        check_range("ImpedanceGains", "k_nominal", self.k_nominal, 0.0, 1e9, lo_open=True)
        for name in ("K", "B"):
            if jnp.shape(getattr(self, name))[-1:] != (3,):
                raise ValueError(f"ImpedanceGains.{name} must have 3 entries (x1, x2, x3)")


def pure_impedance() -> ImpedanceGains:
    """The default gains without the force loop (k_i = 0): a fixed reference penetration."""
    return ImpedanceGains(k_i=0.0)


def init(model: ArmParams, gains: ImpedanceGains) -> tuple:
    """(z,) = (0,): the reference starts at the nominal feed-forward."""
    return (jnp.zeros_like(model.l2),)


def step(
    flat: tuple, meas: Measurement, ref: Reference, gains: ImpedanceGains, ctx: StepContext
) -> tuple[Command, tuple]:
    """One step on the nominal model (module docstring); records the velocity error
    (xd_d1 - xdot_1, xd_d2 - xdot_2, xdot_3) as "s" (m/s)."""
    model, dt = ctx.model, ctx.dt
    kin, x, v = ctx.tip
    (z,) = flat
    K, B = gains.K, gains.B
    x3_r = -ref.f_d * (1.0 / gains.k_nominal + 1.0 / K[2]) + z
    F = (
        K[0] * (ref.x_d[0] - x[0]) + B[0] * (ref.xd_d[0] - v[0]),
        K[1] * (ref.x_d[1] - x[1]) + B[1] * (ref.xd_d[1] - v[1]),
        K[2] * (x3_r - x[2]) - B[2] * v[2],
    )
    qd = meas.qd
    jdqd = jacobian_dot_qd(model, kin, *qd)
    a_ff = (ref.xdd_d[0], ref.xdd_d[1], jnp.zeros_like(ref.xdd_d[0]))
    qdd = jacobian_inverse_apply(model, kin, *(a_ff[i] - jdqd[i] for i in range(3)))
    m = mass_entries(model, kin)
    inertial = (m.m11 * qdd[0], m.m22 * qdd[1] + m.m23 * qdd[2], m.m23 * qdd[1] + m.m33 * qdd[2])
    cq = coriolis_vector(model, kin, *qd)
    gq = gravity_terms(model, kin)
    dq = joint_friction_terms(model, *qd)
    jf = jacobian_transpose_apply(model, kin, *F)
    tau = tuple(inertial[i] + cq[i] + gq[i] + dq[i] + jf[i] for i in range(3))
    # the outer force loop: integral of the force error, clamped (anti-windup)
    z_new = jnp.clip(z + dt * gains.k_i * (meas.f_e - ref.f_d), -gains.depth_max, gains.depth_max)
    s = jnp.stack((ref.xd_d[0] - v[0], ref.xd_d[1] - v[1], v[2]), axis=-1)
    return Command(tau=tau, record={"s": s}), (z_new,)


IMPEDANCE = ControllerKind(
    name="impedance",
    gains_cls=ImpedanceGains,
    presets={"default": ImpedanceGains, "pure_impedance": pure_impedance},
    controller=Controller(init=init, step=step),
    elementwise=True,
    knows="nominal model",
    summary="Cartesian impedance (natural inertia) with an integral force loop on the reference",
)
KIND = IMPEDANCE
