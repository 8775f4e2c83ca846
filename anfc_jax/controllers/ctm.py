"""Computed-torque baseline (paper sec. 6, ref. [11]): dynamics-dependent and non-adaptive.

Built on the *nominal* model (the arm as it is before any change at `change_time`): it cancels
the nominal M, C, G and joint friction D, cancels the measured normal force, and imposes
linear error dynamics in Cartesian space. It has no surface-friction compensation.

Position channels: a_i = xdd_di + Kd_i (xd_di - xdot_i) + Kp_i (x_di - x_i).
Force channel, in the same hybrid error as the ANFC with the nominal stiffness k_nominal:
e3 = -(f_d - f_e) / k_nominal (the x3 offset that would give f_d), a_3 = Kp_3 e3 - Kd_3 xdot_3.
Then qdd_ref = J^{-1}(a - Jdot qd) and tau = M qdd_ref + C qd + G + D - J^T [0, 0, f_e].
J^{-1} is the damped least-squares inverse `arm.jacobian_inverse_apply`: the exact
inverse away from the singularities, damped near them by `dls_threshold` and `dls_damping`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, pytree_dataclass
from anfc_jax.arm import (
    DLS_DAMPING,
    DLS_THRESHOLD,
    ArmParams,
    Kinematics,
    coriolis_vector,
    gravity_terms,
    jacobian_dot_qd,
    jacobian_inverse_apply,
    jacobian_transpose_apply,
    joint_friction_terms,
    mass_entries,
)
from anfc_jax.controllers.base import (
    Command,
    Controller,
    Measurement,
    Reference,
    StepContext,
    Vec3,
)
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.validate import check_range

Array = jax.Array


@pytree_dataclass
class CtmGains:
    """Computed-torque gains: natural frequency 20 rad/s, critically damped, on every channel.

    Attributes:
      Kp: proportional gains (1/s^2), Kd: derivative gains (1/s), per Cartesian channel.
      k_nominal: the surface stiffness the baseline assumes (N/m).
      dls_threshold, dls_damping: the Jacobian inverse's damping (`arm.DLS_THRESHOLD`, the
        normalised manipulability below which it starts, and `arm.DLS_DAMPING`, lambda_max in
        m); dls_damping = 0 is the exact inverse (unbounded at a singularity).
    """

    Kp: Array = (400.0, 400.0, 400.0)
    Kd: Array = (40.0, 40.0, 40.0)
    k_nominal: Array = 1.0e4
    dls_threshold: Array = DLS_THRESHOLD
    dls_damping: Array = DLS_DAMPING

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("CtmGains", "Kp", self.Kp, 0.0, 1e9)
        check_range("CtmGains", "Kd", self.Kd, 0.0, 1e9)
        check_range("CtmGains", "k_nominal", self.k_nominal, 0.0, 1e9, lo_open=True)
        check_range("CtmGains", "dls_threshold", self.dls_threshold, 0.0, 1.0, lo_open=True)
        check_range("CtmGains", "dls_damping", self.dls_damping, 0.0, 1.0)


def init(model: ArmParams, gains: CtmGains) -> tuple:
    """No state: the nominal model is the loop's (`StepContext.model`)."""
    return ()


def step(
    state: tuple, meas: Measurement, ref: Reference, gains: CtmGains, ctx: StepContext
) -> tuple[Command, tuple]:
    """Computed torque on the nominal model, with the measured contact force cancelled.

    With a surface frame (`Reference.frame`) the channels are those of the frame:
    `_torque_in_frame`."""
    model, (kin, x, v) = ctx.model, ctx.tip
    if getattr(ref, "frame", None) is not None:
        return _torque_in_frame(meas, ref, gains, model, kin, x, v)
    return _torque(meas, ref, gains, model, kin, x[0], x[1], *v)


def _torque(meas, ref, gains, model, kin, x1, x2, v1, v2, v3):  # noqa: ANN001, ANN202
    a = hybrid_acceleration(meas, ref, gains, x1, x2, v1, v2, v3)
    tau = computed_torque(meas, model, kin, a, gains.dls_threshold, gains.dls_damping)
    return Command(tau=tau, record={"s": velocity_error(ref, v1, v2, v3)}), ()


def hybrid_acceleration(
    meas: Measurement, ref: Reference, gains: CtmGains, x1: Array, x2: Array, v1: Array,
    v2: Array, v3: Array,
) -> Vec3:  # fmt: skip
    """The commanded Cartesian acceleration a (m/s^2) of the PD law (module docstring)."""
    kp, kd = gains.Kp, gains.Kd
    e3 = hybrid_force_error(meas, ref, gains)
    return (
        ref.xdd_d[0] + kd[0] * (ref.xd_d[0] - v1) + kp[0] * (ref.x_d[0] - x1),
        ref.xdd_d[1] + kd[1] * (ref.xd_d[1] - v2) + kp[1] * (ref.x_d[1] - x2),
        kp[2] * e3 - kd[2] * v3,
    )


def hybrid_force_error(meas: Measurement, ref: Reference, gains: CtmGains) -> Array:
    """e3 = -(f_d - f_e) / k_nominal (m): the x3 offset that would give f_d."""
    return -(ref.f_d - meas.f_e) / gains.k_nominal


def computed_torque(
    meas: Measurement, model: ArmParams, kin: Kinematics, a: Vec3,
    dls_threshold: Array = DLS_THRESHOLD, dls_damping: Array = DLS_DAMPING,
) -> Vec3:  # fmt: skip
    """tau = M qdd_ref + C qd + G + D - J^T [0, 0, f_e] (N m), qdd_ref = J^{-1}(a - Jdot qd),
    on the nominal `model` at the measured angles (`kin`) and rates, a in m/s^2; J^{-1} damped
    near the singularities (`arm.jacobian_inverse_apply` with dls_threshold, dls_damping)."""
    jdqd = jacobian_dot_qd(model, kin, *meas.qd)
    qdd = jacobian_inverse_apply(model, kin, *(a[i] - jdqd[i] for i in range(3)),
                                 dls_threshold, dls_damping)  # fmt: skip
    m = mass_entries(model, kin)
    inertial = (m.m11 * qdd[0], m.m22 * qdd[1] + m.m23 * qdd[2], m.m23 * qdd[1] + m.m33 * qdd[2])
    cq = coriolis_vector(model, kin, *meas.qd)
    gq = gravity_terms(model, kin)
    dq = joint_friction_terms(model, *meas.qd)
    # J^T [0, 0, -f_e]: the contact force cancelled
    contact = (0.0, -kin.rho * meas.f_e, -model.l3 * kin.c23 * meas.f_e)
    return (
        inertial[0] + cq[0] + gq[0] + dq[0],
        inertial[1] + cq[1] + gq[1] + dq[1] + contact[1],
        inertial[2] + cq[2] + gq[2] + dq[2] + contact[2],
    )


def velocity_error(ref: Reference, v1: Array, v2: Array, v3: Array) -> Array:
    """The velocity error in hybrid coordinates, (xd_d1 - xdot_1, xd_d2 - xdot_2, xdot_3)
    (m/s, stacked last): what computed torque records as "s" (its energy on the true arm is
    the recorded "V_s")."""
    return jnp.stack((ref.xd_d[0] - v1, ref.xd_d[1] - v2, v3), axis=-1)


def _torque_in_frame(meas, ref, gains, model, kin, x, v):  # noqa: ANN001, ANN202
    """Computed torque in the nominal surface frame (t1, t2, n) at the measured tip:
    the tangential channels track the desired point on the nominal surface
    (`SurfaceFrame.x_d`), a_i = xdd_d.t_i + Kd_i (xd_d - xdot).t_i + Kp_i (x_d - x).t_i
    (i = 1, 2); the normal one a_n = xdd_d.n + Kp_3 e3 - Kd_3 xdot.n with the same e3, the
    desired point's normal acceleration (the surface's curvature) as feed-forward; the measured
    force is cancelled along the nominal normal, -J^T (f_e n). Records the velocity error in
    the frame as "s"."""
    fr, kp, kd = ref.frame, gains.Kp, gains.Kd

    def dot(a, b):  # noqa: ANN001, ANN202
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    dx = tuple(fr.x_d[i] - x[i] for i in range(3))
    dv = tuple(fr.xd_d[i] - v[i] for i in range(3))
    a_t = tuple(dot(fr.xdd_d, t) + kd[i] * dot(dv, t) + kp[i] * dot(dx, t)
                for i, t in enumerate((fr.t1, fr.t2)))  # fmt: skip
    v_n = dot(v, fr.normal)
    a_n = dot(fr.xdd_d, fr.normal) + kp[2] * hybrid_force_error(meas, ref, gains) - kd[2] * v_n
    a = tuple(a_t[0] * fr.t1[i] + a_t[1] * fr.t2[i] + a_n * fr.normal[i] for i in range(3))
    zero = jnp.zeros_like(meas.f_e)
    free = computed_torque(meas._replace(f_e=zero), model, kin, a, gains.dls_threshold,
                           gains.dls_damping)  # fmt: skip
    contact = jacobian_transpose_apply(model, kin, *(-meas.f_e * fr.normal[i] for i in range(3)))
    tau = tuple(free[i] + contact[i] for i in range(3))
    s = jnp.stack((dot(dv, fr.t1), dot(dv, fr.t2), v_n), axis=-1)
    return Command(tau=tau, record={"s": s}), ()


CTM = ControllerKind(
    name="ctm",
    gains_cls=CtmGains,
    presets={"default": CtmGains},
    controller=Controller(init=init, step=step),
    elementwise=True,
    knows="nominal model",
    supports_surface_frame=True,
    summary="the paper's computed-torque baseline (nominal model, no integral action)",
)
KIND = CTM
