"""The 3-DoF waist/shoulder/elbow arm: kinematics and Lagrangian dynamics (paper eqs 1-7).

Conventions: joint angles q = (q1 waist, q2 shoulder, q3 elbow) in rad; the shoulder sits at the
origin; x3 is vertical (up), and the surface is the plane x3 = 0. Links 2 and 3 are uniform
slender rods about their proximal joints; the waist contributes (2/3) m1 l1^2 about the vertical
axis (the constant term of M11 in eq. 7), plus an optional extra rotor inertia.

Every formula is written component-wise on scalars (`Kinematics`, `mass_entries`, ...), so that
under `vmap` the closed loop is elementwise over the batch. The matrix forms (`jacobian`,
`mass_matrix`, ...) assemble the same scalars and are the readable API and the test oracle.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, pytree_dataclass
from anfc_jax.trig import sincos
from anfc_jax.validate import check_range

Array = jax.Array


@pytree_dataclass
class ArmParams:
    """Physical parameters of the arm (paper sec. 6 values by default).

    Attributes:
      l1, l2, l3: link lengths (m). l1 only enters the waist inertia; it does not enter eq. 3.
      m1, m2, m3: link masses (kg).
      waist_inertia: extra rotor inertia about the vertical axis (kg m^2) added to (2/3) m1 l1^2.
      g: gravitational acceleration (m/s^2).
      joint_viscous: viscous joint friction coefficients (N m s/rad), eq. 7's D: 2 qd.
      joint_coulomb: Coulomb joint friction levels (N m), eq. 7's D: sgn(qd).
      coulomb_width: velocity scale (rad/s) of the smooth sign tanh(qd / width) used for the
        Coulomb term; an explicit integrator at dt = 1 ms needs it (docs/model.md, "Joint
        friction").
    """

    l1: Array = 0.5
    l2: Array = 0.8
    l3: Array = 0.3
    m1: Array = 2.0
    m2: Array = 1.0
    m3: Array = 1.0
    waist_inertia: Array = 0.0
    g: Array = 9.81
    joint_viscous: Array = (2.0, 2.0, 2.0)
    joint_coulomb: Array = (1.0, 1.0, 1.0)
    coulomb_width: Array = 0.05

    def __post_init__(self) -> None:
        as_array_fields(self)
        for name in ("l1", "l2", "l3", "m1", "m2", "m3", "coulomb_width"):
            check_range("ArmParams", name, getattr(self, name), 0.0, 1e6, lo_open=True)
        check_range("ArmParams", "waist_inertia", self.waist_inertia, 0.0, 1e6)
        check_range("ArmParams", "g", self.g, 0.0, 100.0)
        check_range("ArmParams", "joint_viscous", self.joint_viscous, 0.0, 1e6)
        check_range("ArmParams", "joint_coulomb", self.joint_coulomb, 0.0, 1e6)

    @property
    def reach(self) -> Array:
        """Maximum distance of the end-effector from the shoulder (m)."""
        return self.l2 + self.l3


class Kinematics(NamedTuple):
    """Trigonometric terms and the radial/vertical tip coordinates, shared by every formula."""

    c1: Array
    s1: Array
    c2: Array
    s2: Array
    c3: Array
    s3: Array
    c23: Array
    s23: Array
    rho: Array  # horizontal distance of the tip from the waist axis (m)
    z: Array  # tip height x3 (m)


def kinematics(arm: ArmParams, q1: Array, q2: Array, q3: Array) -> Kinematics:
    """Trigonometric terms of the joint angles, computed once per step."""
    (s1, c1), (s2, c2), (s3, c3) = (sincos(q) for q in (q1, q2, q3))
    return kinematics_from_trig(arm, c1, s1, c2, s2, c3, s3)


def kinematics_from_trig(
    arm: ArmParams, c1: Array, s1: Array, c2: Array, s2: Array, c3: Array, s3: Array
) -> Kinematics:
    """`kinematics` from the cosines and sines of the three joint angles."""
    c23 = c2 * c3 - s2 * s3
    s23 = s2 * c3 + c2 * s3
    rho = arm.l2 * c2 + arm.l3 * c23
    z = arm.l2 * s2 + arm.l3 * s23
    return Kinematics(c1, s1, c2, s2, c3, s3, c23, s23, rho, z)


# ---------------------------------------------------------------- kinematics, component-wise


def tip_position(k: Kinematics) -> tuple[Array, Array, Array]:
    """Eq. (3): end-effector position (m)."""
    return k.rho * k.c1, k.rho * k.s1, k.z


def tip_velocity(
    arm: ArmParams, k: Kinematics, qd1: Array, qd2: Array, qd3: Array
) -> tuple[Array, Array, Array]:
    """Eq. (4): xdot = J(q) qdot (m/s)."""
    rho_d = -k.z * qd2 - arm.l3 * k.s23 * qd3
    z_d = k.rho * qd2 + arm.l3 * k.c23 * qd3
    return (
        rho_d * k.c1 - k.rho * k.s1 * qd1,
        rho_d * k.s1 + k.rho * k.c1 * qd1,
        z_d,
    )


def jacobian_dot_qd(
    arm: ArmParams, k: Kinematics, qd1: Array, qd2: Array, qd3: Array
) -> tuple[Array, Array, Array]:
    """Velocity-product acceleration Jdot(q, qd) qd (m/s^2), the tip acceleration at qdd = 0."""
    qd23 = qd2 + qd3
    rho_d = -k.z * qd2 - arm.l3 * k.s23 * qd3
    a_rho = -arm.l2 * k.c2 * qd2**2 - arm.l3 * k.c23 * qd23**2
    a_z = -arm.l2 * k.s2 * qd2**2 - arm.l3 * k.s23 * qd23**2
    return (
        a_rho * k.c1 - 2.0 * rho_d * k.s1 * qd1 - k.rho * k.c1 * qd1**2,
        a_rho * k.s1 + 2.0 * rho_d * k.c1 * qd1 - k.rho * k.s1 * qd1**2,
        a_z,
    )


def jacobian_transpose_apply(
    arm: ArmParams, k: Kinematics, f1: Array, f2: Array, f3: Array
) -> tuple[Array, Array, Array]:
    """Eq. (5) inverted: joint torques tau = J^T f (N m) for a tip force f (N)."""
    f_rho = k.c1 * f1 + k.s1 * f2
    return (
        k.rho * (k.c1 * f2 - k.s1 * f1),
        -k.z * f_rho + k.rho * f3,
        arm.l3 * (k.c23 * f3 - k.s23 * f_rho),
    )


# Singularity-robust inverse (damped least squares: Nakamura & Hanafusa 1986, in Chiaverini's
# 1997 form). J = R(q1) blockdiag(rho, J2) is block diagonal in cylindrical coordinates: the
# waist block (singular value rho, zero on the waist axis: the shoulder singularity) and the
# shoulder-elbow block J2 (det = l2 l3 s3, zero with the elbow straight or folded: the workspace
# boundaries). Each block is damped by its own normalised manipulability mu (rho / (l2 + l3),
# |s3|): lambda^2 = lambda_max^2 (1 - (mu / mu0)^2) for mu < mu0, else 0 (the exact inverse).
DLS_THRESHOLD = 0.1  # mu0: |s3| < 0.1 is the elbow within 5.7 deg of straight or folded
DLS_DAMPING = 0.05  # lambda_max (m): |J^# v| <= |v| / (2 lambda_max) on a singular block


def jacobian_inverse_apply(
    arm: ArmParams,
    k: Kinematics,
    v1: Array,
    v2: Array,
    v3: Array,
    threshold: Array = DLS_THRESHOLD,
    damping: Array = DLS_DAMPING,
) -> tuple[Array, Array, Array]:
    """J^# v (rad/s for v in m/s): the damped least-squares inverse J^T (J J^T + lambda^2)^{-1}
    per block (see `DLS_THRESHOLD`). Away from the singularities (mu >= threshold) it is the
    exact J^{-1} v, the same float operations; `damping = 0` is the exact inverse everywhere
    (singular at rho = 0 or s3 = 0). threshold: mu0 (dimensionless); damping: lambda_max (m)."""
    v_rho = k.c1 * v1 + k.s1 * v2
    v_t = k.c1 * v2 - k.s1 * v1
    det = arm.l2 * arm.l3 * k.s3
    # the waist block
    mu_w = jnp.abs(k.rho) / (arm.l2 + arm.l3)
    near_w = mu_w < threshold
    lam_w = damping**2 * (1.0 - (mu_w / threshold) ** 2)
    rho = jnp.where(near_w, 1.0, k.rho)  # the exact branch never divides by a vanishing rho
    qd1 = jnp.where(near_w, k.rho * v_t / (k.rho**2 + lam_w), v_t / rho)
    # the shoulder-elbow block J2 = [[-z, -l3 s23], [rho, l3 c23]]: J2^# = (det adj J2 +
    # lambda^2 J2^T) / (det^2 + lambda^2 |J2|_F^2 + lambda^4), exactly J2^{-1} at lambda = 0
    mu_e = jnp.abs(k.s3)
    near_e = mu_e < threshold
    lam_e = damping**2 * (1.0 - (mu_e / threshold) ** 2)
    det_e = jnp.where(near_e, 1.0, det)
    fro = k.rho**2 + k.z**2 + arm.l3**2
    den = det**2 + lam_e * fro + lam_e**2
    adj2 = arm.l3 * (k.c23 * v_rho + k.s23 * v3)  # (adj J2 v)_2, (adj J2 v)_3
    adj3 = -(k.rho * v_rho + k.z * v3)
    jt2 = -k.z * v_rho + k.rho * v3  # (J2^T v)_2, (J2^T v)_3
    jt3 = arm.l3 * (k.c23 * v3 - k.s23 * v_rho)
    qd2 = jnp.where(near_e, (det * adj2 + lam_e * jt2) / den, adj2 / det_e)
    qd3 = jnp.where(near_e, (det * adj3 + lam_e * jt3) / den, adj3 / det_e)
    return qd1, qd2, qd3


# ------------------------------------------------------------------ dynamics, component-wise


class MassEntries(NamedTuple):
    """The non-zero entries of the symmetric mass matrix (M12 = M13 = 0), kg m^2."""

    m11: Array
    m22: Array
    m23: Array
    m33: Array


def mass_entries(arm: ArmParams, k: Kinematics) -> MassEntries:
    """Eq. (7) mass matrix with the physically correct M11 (docs/model.md, "Corrections")."""
    a = (arm.m3 + arm.m2 / 3.0) * arm.l2**2
    b = arm.m3 * arm.l2 * arm.l3
    d = arm.m3 * arm.l3**2 / 3.0
    waist = 2.0 / 3.0 * arm.m1 * arm.l1**2 + arm.waist_inertia
    m11 = waist + a * k.c2**2 + b * k.c2 * k.c23 + d * k.c23**2
    m22 = a + b * k.c3 + d
    m23 = 0.5 * b * k.c3 + d
    return MassEntries(m11, m22, m23, jnp.broadcast_to(d, m22.shape))


def coriolis_vector(
    arm: ArmParams, k: Kinematics, qd1: Array, qd2: Array, qd3: Array
) -> tuple[Array, Array, Array]:
    """C(q, qd) qd (N m), Christoffel form from the Lagrangian (docs/model.md, "Dynamics")."""
    a = (arm.m3 + arm.m2 / 3.0) * arm.l2**2
    b = arm.m3 * arm.l2 * arm.l3
    d = arm.m3 * arm.l3**2 / 3.0
    sin_2q2 = 2.0 * k.s2 * k.c2
    sin_2q23 = 2.0 * k.s23 * k.c23
    sin_2q2_q3 = k.s2 * k.c23 + k.c2 * k.s23  # sin(2 q2 + q3)
    A2 = -(a * sin_2q2 + b * sin_2q2_q3 + d * sin_2q23)
    A3 = -(b * k.c2 * k.s23 + d * sin_2q23)
    return (
        qd1 * (A2 * qd2 + A3 * qd3),
        -0.5 * A2 * qd1**2 - b * k.s3 * (qd2 * qd3 + 0.5 * qd3**2),
        -0.5 * A3 * qd1**2 + 0.5 * b * k.s3 * qd2**2,
    )


def gravity_terms(arm: ArmParams, k: Kinematics) -> tuple[Array, Array, Array]:
    """Eq. (7) gravity vector G(q) (N m), with the factor g the print omits."""
    g3 = arm.g * arm.m3 * arm.l3 * k.c23 / 2.0
    g2 = arm.g * (arm.m3 * arm.l2 + arm.m2 * arm.l2 / 2.0) * k.c2 + g3
    return jnp.zeros_like(g2), g2, g3


def smooth_sign(x: Array, width: Array) -> Array:
    """The project's one smooth twin of sgn(x): tanh(x / width); exact sign when width == 0."""
    safe = jnp.where(width > 0, width, 1.0)
    return jnp.where(width > 0, jnp.tanh(x / safe), jnp.sign(x))


def joint_friction_terms(
    arm: ArmParams, qd1: Array, qd2: Array, qd3: Array
) -> tuple[Array, Array, Array]:
    """Eq. (7) joint friction D(qd) = viscous * qd + coulomb * sgn(qd) (N m), smooth sign."""
    v, c, w = arm.joint_viscous, arm.joint_coulomb, arm.coulomb_width
    return tuple(v[i] * qd + c[i] * smooth_sign(qd, w) for i, qd in enumerate((qd1, qd2, qd3)))


def joint_friction_slopes(
    arm: ArmParams, qd1: Array, qd2: Array, qd3: Array
) -> tuple[Array, Array, Array]:
    """dD_i/dqd_i (N m s/rad): viscous + coulomb (1 - tanh^2(qd / width)) / width.

    The semi-implicit integrator treats joint friction linearly implicitly with these slopes: at
    dt = 1 ms the smoothed Coulomb term is a stiff damper on the light elbow (docs/model.md,
    "Integration").
    """
    v, c, w = arm.joint_viscous, arm.joint_coulomb, arm.coulomb_width
    safe = jnp.where(w > 0, w, 1.0)

    def slope(i: int, qd: Array) -> Array:
        th = jnp.tanh(qd / safe)
        return v[i] + jnp.where(w > 0, c[i] * (1.0 - th * th) / safe, 0.0)

    return slope(0, qd1), slope(1, qd2), slope(2, qd3)


def damped_mass(m: MassEntries, dt: Array, slopes: tuple[Array, Array, Array]) -> MassEntries:
    """M + dt diag(slopes): the matrix of a linearly implicit step in the joint friction."""
    return MassEntries(
        m.m11 + dt * slopes[0], m.m22 + dt * slopes[1], m.m23, m.m33 + dt * slopes[2]
    )


def solve_mass(m: MassEntries, r1: Array, r2: Array, r3: Array) -> tuple[Array, Array, Array]:
    """M^{-1} r using the block structure: M11 is decoupled, joints 2-3 are a 2x2 block."""
    det = m.m22 * m.m33 - m.m23**2
    return r1 / m.m11, (m.m33 * r2 - m.m23 * r3) / det, (m.m22 * r3 - m.m23 * r2) / det


def joint_accelerations(
    arm: ArmParams,
    k: Kinematics,
    qd: tuple[Array, Array, Array],
    tau: tuple[Array, Array, Array],
    tip_force: tuple[Array, Array, Array],
) -> tuple[Array, Array, Array]:
    """Forward dynamics: qdd = M^{-1} (tau + J^T f_tip - C qd - G - D) (rad/s^2).

    `tip_force` is the external force the surface exerts on the end-effector (N): the normal
    reaction and the friction, i.e. -(f_e + f_s) of eq. (1) with the paper's sign convention.
    """
    rhs = joint_force_balance(arm, k, qd, tau, tip_force)
    return solve_mass(mass_entries(arm, k), *rhs)


def joint_force_balance(
    arm: ArmParams,
    k: Kinematics,
    qd: tuple[Array, Array, Array],
    tau: tuple[Array, Array, Array],
    tip_force: tuple[Array, Array, Array],
) -> tuple[Array, Array, Array]:
    """tau + J^T f_tip - C qd - G - D (N m): the right-hand side of the forward dynamics."""
    cq = coriolis_vector(arm, k, *qd)
    gq = gravity_terms(arm, k)
    dq = joint_friction_terms(arm, *qd)
    jf = jacobian_transpose_apply(arm, k, *tip_force)
    return tuple(tau[i] + jf[i] - cq[i] - gq[i] - dq[i] for i in range(3))


# ---------------------------------------------------------------- matrix forms (public API)


def _k(arm: ArmParams, q: Array) -> Kinematics:
    q = jnp.asarray(q)
    return kinematics(arm, q[..., 0], q[..., 1], q[..., 2])


def _split(v: Array) -> tuple[Array, Array, Array]:
    v = jnp.asarray(v)
    return v[..., 0], v[..., 1], v[..., 2]


def forward_kinematics(arm: ArmParams, q: Array) -> Array:
    """Eq. (3): end-effector position x (m), shape (3,)."""
    return jnp.stack(tip_position(_k(arm, q)), axis=-1)


def jacobian(arm: ArmParams, q: Array) -> Array:
    """Eq. (4): translational Jacobian dx/dq, shape (3, 3)."""
    k = _k(arm, q)
    zero = jnp.zeros_like(k.rho)
    return jnp.stack(
        [
            jnp.stack([-k.rho * k.s1, -k.z * k.c1, -arm.l3 * k.s23 * k.c1], -1),
            jnp.stack([k.rho * k.c1, -k.z * k.s1, -arm.l3 * k.s23 * k.s1], -1),
            jnp.stack([zero, k.rho, arm.l3 * k.c23], -1),
        ],
        axis=-2,
    )


def mass_matrix(arm: ArmParams, q: Array) -> Array:
    """Eq. (7): joint-space mass matrix M(q) (kg m^2), shape (3, 3)."""
    m = mass_entries(arm, _k(arm, q))
    zero = jnp.zeros_like(m.m11)
    return jnp.stack(
        [
            jnp.stack([m.m11, zero, zero], -1),
            jnp.stack([zero, m.m22, m.m23], -1),
            jnp.stack([zero, m.m23, m.m33], -1),
        ],
        axis=-2,
    )


def coriolis_matrix(arm: ArmParams, q: Array, qd: Array) -> Array:
    """Christoffel-form C(q, qd) (N m s/rad), shape (3, 3), so that dM/dt - 2C is skew.

    C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) qd_i, from autodiff of `mass_matrix`.
    """
    dM = jax.jacfwd(lambda qq: mass_matrix(arm, qq))(jnp.asarray(q))  # dM[k, j, i] = dM_kj/dq_i
    gamma = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 1, 0)))
    return jnp.einsum("kji,i->kj", gamma, jnp.asarray(qd))


def gravity(arm: ArmParams, q: Array) -> Array:
    """Eq. (7): gravity torques G(q) (N m), shape (3,)."""
    return jnp.stack(gravity_terms(arm, _k(arm, q)), axis=-1)


def joint_friction(arm: ArmParams, qd: Array) -> Array:
    """Eq. (7): joint friction torques D(qd) (N m), shape (3,)."""
    return jnp.stack(joint_friction_terms(arm, *_split(qd)), axis=-1)


def bias_forces(arm: ArmParams, q: Array, qd: Array) -> Array:
    """C(q, qd) qd + G(q) (N m), shape (3,); joint friction is not included."""
    k = _k(arm, q)
    cq = coriolis_vector(arm, k, *_split(qd))
    gq = gravity_terms(arm, k)
    return jnp.stack([cq[i] + gq[i] for i in range(3)], axis=-1)


def cartesian_mass_matrix(arm: ArmParams, q: Array) -> Array:
    """Eq. (6): M_x = J^{-T} M J^{-1} (kg), shape (3, 3)."""
    j_inv = jnp.linalg.inv(jacobian(arm, q))
    return j_inv.T @ mass_matrix(arm, q) @ j_inv


def cartesian_bias(arm: ArmParams, q: Array, qd: Array) -> Array:
    """Eq. (6): C_x + G_x + D_x = J^{-T} (C qd + G + D) - M_x Jdot qd (N), shape (3,)."""
    k = _k(arm, q)
    j_inv = jnp.linalg.inv(jacobian(arm, q))
    joint = bias_forces(arm, q, qd) + joint_friction(arm, qd)
    jdqd = jnp.stack(jacobian_dot_qd(arm, k, *_split(qd)), axis=-1)
    return j_inv.T @ joint - cartesian_mass_matrix(arm, q) @ jdqd


def kinetic_energy(arm: ArmParams, q: Array, qd: Array) -> Array:
    """Kinetic energy 1/2 qd^T M(q) qd (J)."""
    qd = jnp.asarray(qd)
    return 0.5 * qd @ mass_matrix(arm, q) @ qd


def potential_energy(arm: ArmParams, q: Array) -> Array:
    """Gravitational potential energy of links 2 and 3 (J), zero at the shoulder height."""
    k = _k(arm, q)
    return arm.g * (arm.m2 * arm.l2 * k.s2 / 2.0 + arm.m3 * (arm.l2 * k.s2 + arm.l3 * k.s23 / 2.0))


def inverse_kinematics(arm: ArmParams, x: Array, elbow_up: bool = True) -> Array:
    """Joint angles (rad) that put the tip at x (m); elbow-up branch by default (q3 < 0)."""
    x = jnp.asarray(x)
    rho = jnp.hypot(x[0], x[1])
    c3 = (rho**2 + x[2] ** 2 - arm.l2**2 - arm.l3**2) / (2.0 * arm.l2 * arm.l3)
    q3 = jnp.arccos(jnp.clip(c3, -1.0, 1.0)) * (-1.0 if elbow_up else 1.0)
    q2 = jnp.arctan2(x[2], rho) - jnp.arctan2(arm.l3 * jnp.sin(q3), arm.l2 + arm.l3 * jnp.cos(q3))
    return jnp.stack([jnp.arctan2(x[1], x[0]), q2, q3])
