"""The arm's dynamics as Y(q, qd, v, u) a: linear in 12 inertial, gravity and friction parameters.

For Slotine-Li adaptive control (Slotine & Li 1987; Applied Nonlinear Control, 1991, sec. 9.2)
the torque M(q) u + C(q, qd) v + G(q) + D(qd) of the model in `anfc_jax.arm` (eq. 7 with the
corrections of docs/model.md: the physical M11, the Christoffel C, G times g) is written as Y a,
with u = qdd_r, v = qd_r (rad/s^2, rad/s) and C(q, qd) the Christoffel-form matrix (so that
dM/dt - 2C is skew, the property the Lyapunov proof uses). The parameters (`PARAM_NAMES`):

  waist = (2/3) m1 l1^2 + waist_inertia,  a = (m3 + m2/3) l2^2,  b = m3 l2 l3,  d = m3 l3^2 / 3
      (kg m^2): M11 = waist + a c2^2 + b c2 c23 + d c23^2, M22 = a + b c3 + d,
      M23 = b c3 / 2 + d, M33 = d;
  g2 = g l2 (m3 + m2/2), g3 = g m3 l3 / 2 (N m): G = (0, g2 c2 + g3 c23, g3 c23);
  fv1..3 (N m s/rad), fc1..3 (N m): D_i = fv_i qd_i + fc_i tanh(qd_i / width).

The Coulomb term's smoothing width is a fixed, known function of qd (the nominal model's
`coulomb_width`), so fc_i enters linearly. The 12 are not independent functions of the masses
and lengths (b, d and g3 all scale with m3); Slotine-Li needs linearity, not minimality.

C(q, qd) v, from the Christoffel symbols of M (derived by hand; the test checks it against
`arm.coriolis_matrix`, which differentiates `arm.mass_matrix` automatically), with
A2 = dM11/dq2 = -(a sin 2q2 + b sin(2q2 + q3) + d sin(2q2 + 2q3)),
A3 = dM11/dq3 = -(b c2 s23 + d sin(2q2 + 2q3)):
  (C v)_1 = A2 (qd1 v2 + qd2 v1) / 2 + A3 (qd1 v3 + qd3 v1) / 2,
  (C v)_2 = -A2 qd1 v1 / 2 - b s3 (qd3 v2 + (qd2 + qd3) v3) / 2,
  (C v)_3 = -A3 qd1 v1 / 2 + b s3 qd2 v2 / 2;
at v = qd this is `arm.coriolis_vector`.

Everything is component-wise on scalars (or (B,) arrays), like `anfc_jax.arm`: `regressor`
returns one column (a 3-tuple, a zero entry as the Python float 0.0) per parameter.
"""

from __future__ import annotations

import jax

from anfc_jax.arm import ArmParams, Kinematics, smooth_sign

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

PARAM_NAMES = (
    "waist", "a", "b", "d", "g2", "g3", "fv1", "fv2", "fv3", "fc1", "fc2", "fc3",
)  # fmt: skip
N_PARAMS = len(PARAM_NAMES)


def parameters(arm: ArmParams) -> tuple[Array, ...]:
    """The 12 parameters a(arm) of `PARAM_NAMES` (kg m^2, N m, N m s/rad, N m)."""
    waist = 2.0 / 3.0 * arm.m1 * arm.l1**2 + arm.waist_inertia
    a = (arm.m3 + arm.m2 / 3.0) * arm.l2**2
    b = arm.m3 * arm.l2 * arm.l3
    d = arm.m3 * arm.l3**2 / 3.0
    g2 = arm.g * arm.l2 * (arm.m3 + arm.m2 / 2.0)
    g3 = arm.g * arm.m3 * arm.l3 / 2.0
    fv = tuple(arm.joint_viscous[i] for i in range(3))
    fc = tuple(arm.joint_coulomb[i] for i in range(3))
    return (waist, a, b, d, g2, g3, *fv, *fc)


def regressor(k: Kinematics, qd: Vec3, v: Vec3, u: Vec3, coulomb_width: Array) -> tuple[Vec3, ...]:
    """Y(q, qd, v, u): 12 columns (3-tuples) with sum_j Y_j a_j = M u + C(q, qd) v + G + D(qd).

    k: kinematics of q; qd: joint rates (rad/s); v: the rates C multiplies (rad/s); u: the
    accelerations M multiplies (rad/s^2); coulomb_width: the smooth sign's width (rad/s).
    """
    qd1, qd2, qd3 = qd
    v1, v2, v3 = v
    u1, u2, u3 = u
    sin_2q2 = 2.0 * k.s2 * k.c2
    sin_2q23 = 2.0 * k.s23 * k.c23
    sin_2q2_q3 = k.s2 * k.c23 + k.c2 * k.s23
    p = 0.5 * (qd1 * v2 + qd2 * v1)  # multiplies A2 in (C v)_1
    r = 0.5 * (qd1 * v3 + qd3 * v1)  # multiplies A3 in (C v)_1
    h = 0.5 * qd1 * v1  # -A2 h, -A3 h in (C v)_2, (C v)_3
    c2_s23 = k.c2 * k.s23
    col_waist = (u1, 0.0, 0.0)
    col_a = (k.c2**2 * u1 - sin_2q2 * p, u2 + sin_2q2 * h, 0.0)
    col_b = (
        k.c2 * k.c23 * u1 - sin_2q2_q3 * p - c2_s23 * r,
        k.c3 * u2 + 0.5 * k.c3 * u3 + sin_2q2_q3 * h - 0.5 * k.s3 * (qd3 * v2 + (qd2 + qd3) * v3),
        0.5 * k.c3 * u2 + c2_s23 * h + 0.5 * k.s3 * qd2 * v2,
    )
    col_d = (
        k.c23**2 * u1 - sin_2q23 * (p + r),
        u2 + u3 + sin_2q23 * h,
        u2 + u3 + sin_2q23 * h,
    )
    col_g2 = (0.0, k.c2, 0.0)
    col_g3 = (0.0, k.c23, k.c23)
    z = 0.0
    fv = ((qd1, z, z), (z, qd2, z), (z, z, qd3))
    sg = tuple(smooth_sign(x, coulomb_width) for x in qd)
    fc = ((sg[0], z, z), (z, sg[1], z), (z, z, sg[2]))
    return (col_waist, col_a, col_b, col_d, col_g2, col_g3, *fv, *fc)


def apply(columns: tuple[Vec3, ...], a: tuple[Array, ...]) -> Vec3:
    """Y a (N m): the torque of parameters `a` through the regressor `columns`."""
    return tuple(sum(col[i] * aj for col, aj in zip(columns, a, strict=True)) for i in range(3))


def transpose_apply(columns: tuple[Vec3, ...], s: Vec3) -> tuple[Array, ...]:
    """Y^T s: one entry per parameter (its column dotted with s)."""
    return tuple(col[0] * s[0] + col[1] * s[1] + col[2] * s[2] for col in columns)
