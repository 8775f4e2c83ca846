"""Arm kinematics and dynamics against independent computations (autodiff Lagrangian, paper)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import anfc_jax as anfc
from anfc_jax import arm as arm_mod

ARM = anfc.ArmParams(m1=2.3, m2=1.4, m3=0.7, l1=0.45, l2=0.8, l3=0.35, waist_inertia=0.05)
RNG = np.random.default_rng(0)
QS = RNG.uniform([-np.pi, -1.2, -2.8], [np.pi, 1.2, -0.2], size=(40, 3)).astype(np.float32)
QDS = RNG.normal(size=(40, 3)).astype(np.float32)


# ---- an independent model: point kinematics of the two rods and the waist, by hand
def _joint_points(p, q):
    c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
    elbow = p.l2 * jnp.array([jnp.cos(q[1]) * c1, jnp.cos(q[1]) * s1, jnp.sin(q[1])])
    tip = elbow + p.l3 * jnp.array(
        [jnp.cos(q[1] + q[2]) * c1, jnp.cos(q[1] + q[2]) * s1, jnp.sin(q[1] + q[2])]
    )
    return elbow, tip


def _lagrangian_terms(p, q, qd):
    """T and V of uniform slender rods (shoulder-elbow, elbow-tip) plus the waist inertia."""

    def points(qq):
        return _joint_points(p, qq)

    (elbow, tip), (v_e, v_t) = jax.jvp(points, (q,), (qd,))
    # a uniform rod between points a, b: T = m/2 (|va|^2 + va.(vb-va) + |vb-va|^2 / 3)
    rod2 = 0.5 * p.m2 * (jnp.dot(v_e, v_e) / 3.0)  # proximal end fixed
    d = v_t - v_e
    rod3 = 0.5 * p.m3 * (jnp.dot(v_e, v_e) + jnp.dot(v_e, d) + jnp.dot(d, d) / 3.0)
    waist = 0.5 * (2.0 / 3.0 * p.m1 * p.l1**2 + p.waist_inertia) * qd[0] ** 2
    T = rod2 + rod3 + waist
    V = p.g * (p.m2 * elbow[2] / 2.0 + p.m3 * (elbow[2] + tip[2]) / 2.0)
    return T, V


def _oracle(p, q, qd):
    """M, C qd and G from the Lagrangian by autodiff."""
    T = lambda qq, vv: _lagrangian_terms(p, qq, vv)[0]  # noqa: E731
    V = lambda qq: _lagrangian_terms(p, qq, qd)[1]  # noqa: E731
    M = jax.hessian(T, argnums=1)(q, qd)
    dTdqd_dq = jax.jacfwd(jax.grad(T, argnums=1), argnums=0)(q, qd)
    Cqd = dTdqd_dq @ qd - jax.grad(T, argnums=0)(q, qd)
    G = jax.grad(V)(q)
    return M, Cqd, G


def test_dynamics_match_autodiff_lagrangian():
    oracle = jax.jit(jax.vmap(_oracle, in_axes=(None, 0, 0)))
    M_o, Cqd_o, G_o = oracle(ARM, QS, QDS)
    api = jax.jit(
        jax.vmap(
            lambda p, q, qd: (
                arm_mod.mass_matrix(p, q),
                arm_mod.gravity(p, q),
                arm_mod.bias_forces(p, q, qd),
                arm_mod.coriolis_matrix(p, q, qd) @ qd,
            ),
            in_axes=(None, 0, 0),
        )
    )
    M, G, bias, Cqd = api(ARM, QS, QDS)
    np.testing.assert_allclose(M, M_o, atol=2e-5)
    np.testing.assert_allclose(G, G_o, atol=1e-4)
    np.testing.assert_allclose(bias, Cqd_o + G_o, atol=1e-4)
    # the Christoffel matrix form gives the same C qd
    np.testing.assert_allclose(Cqd, Cqd_o, atol=1e-4)
    assert np.abs(np.asarray(Cqd_o)).max() > 0.1  # the velocities really excite C


def test_mass_matrix_symmetric_positive_definite():
    for q in QS:
        M = np.asarray(arm_mod.mass_matrix(ARM, q), np.float64)
        np.testing.assert_allclose(M, M.T, atol=1e-7)
        assert np.linalg.eigvalsh(M).min() > 0


def test_mdot_minus_2c_is_skew():
    for q, qd in zip(QS[:10], QDS[:10], strict=True):
        _, Mdot = jax.jvp(
            lambda qq: arm_mod.mass_matrix(ARM, qq), (jnp.asarray(q),), (jnp.asarray(qd),)
        )
        S = np.asarray(Mdot - 2.0 * arm_mod.coriolis_matrix(ARM, q, qd))
        np.testing.assert_allclose(S, -S.T, atol=1e-5)
        assert np.abs(S).max() > 1e-3  # not trivially zero


def test_forward_kinematics_and_jacobian_consistent_with_autodiff():
    for q, qd in zip(QS[:10], QDS[:10], strict=True):
        q = jnp.asarray(q)
        np.testing.assert_allclose(
            arm_mod.forward_kinematics(ARM, q), _joint_points(ARM, q)[1], atol=1e-6
        )
        np.testing.assert_allclose(
            arm_mod.jacobian(ARM, q),
            jax.jacfwd(lambda qq: arm_mod.forward_kinematics(ARM, qq))(q),
            atol=1e-5,
        )
        # Jdot qd: the tip acceleration at zero joint acceleration
        k = arm_mod.kinematics(ARM, *q)
        jdqd = jnp.stack(arm_mod.jacobian_dot_qd(ARM, k, *jnp.asarray(qd)))
        qd_j = jnp.asarray(qd)
        _, jd = jax.jvp(lambda qq, v=qd_j: arm_mod.jacobian(ARM, qq) @ v, (q,), (qd_j,))
        np.testing.assert_allclose(jdqd, jd, atol=1e-5)
        # closed-form J^{-1} v and J^T f agree with the matrix
        v = jnp.asarray(qd)
        Jm = arm_mod.jacobian(ARM, q)
        np.testing.assert_allclose(
            jnp.stack(arm_mod.jacobian_inverse_apply(ARM, k, *v)),
            jnp.linalg.solve(Jm, v),
            rtol=1e-4,
            atol=1e-4,
        )
        np.testing.assert_allclose(
            jnp.stack(arm_mod.jacobian_transpose_apply(ARM, k, *v)), Jm.T @ v, atol=1e-5
        )


def test_gravity_is_gradient_of_potential_energy():
    for q in QS[:10]:
        q = jnp.asarray(q)
        np.testing.assert_allclose(
            arm_mod.gravity(ARM, q),
            jax.grad(lambda qq: arm_mod.potential_energy(ARM, qq))(q),
            atol=1e-5,
        )


def test_paper_printed_entries_match_and_m11_misprint_is_corrected():
    """M22, M23, M33 and g*G as printed in eq. (7); M11 as corrected (docs/model.md), not as
    printed."""
    p = anfc.ArmParams()
    l1, l2, l3, m1, m2, m3 = 0.5, 0.8, 0.3, 2.0, 1.0, 1.0
    worst_misprint = 0.0
    for q in QS:
        c2, c3, c23 = np.cos(q[1]), np.cos(q[2]), np.cos(q[1] + q[2])
        M = np.asarray(arm_mod.mass_matrix(p, q))
        m22 = m3 * l3 * l2 * c3 + m3 * l3**2 / 3 + m3 * l2**2 + m2 * l2**2 / 3
        m23 = 0.5 * m3 * l3 * l2 * c3 + m3 * l3**2 / 3
        m33 = m3 * l3**2 / 3
        np.testing.assert_allclose(
            [M[1, 1], M[1, 2], M[2, 1], M[2, 2]], [m22, m23, m23, m33], rtol=1e-5
        )
        np.testing.assert_allclose([M[0, 1], M[0, 2]], [0.0, 0.0])
        g = 9.81 * np.array(
            [0.0, m3 * (l3 * c23 / 2 + l2 * c2) + m2 * l2 * c2 / 2, m3 * l3 * c23 / 2]
        )
        np.testing.assert_allclose(arm_mod.gravity(p, q), g, rtol=1e-5, atol=1e-5)
        printed_m11 = (
            m3 * l3 * l2 * c2 * c3
            + m3 * l2**2 * c2**2
            + 2 / 3 * m1 * l1**2
            + m3 * l3**2 * c2**2 / 3
            + m2 * l2**2 * c2**2 / 3
        )
        correct_m11 = (
            2 / 3 * m1 * l1**2
            + (m3 + m2 / 3) * l2**2 * c2**2
            + m3 * l2 * l3 * c2 * c23
            + m3 * l3**2 * c23**2 / 3
        )
        np.testing.assert_allclose(M[0, 0], correct_m11, rtol=1e-5)
        worst_misprint = max(worst_misprint, abs(printed_m11 - M[0, 0]))
    assert worst_misprint > 0.1  # the printed M11 is really different (up to 0.47 kg m^2)


def test_inverse_kinematics_round_trip():
    x = jnp.array([0.7, -0.5, -0.001])
    q = arm_mod.inverse_kinematics(anfc.ArmParams(), x)
    np.testing.assert_allclose(arm_mod.forward_kinematics(anfc.ArmParams(), q), x, atol=1e-6)
    assert q[2] < 0  # elbow up


def test_cartesian_quantities_consistent_with_joint_space():
    """f = M_x xdd + bias_x maps to tau = J^T f = M qdd + C qd + G + D (eq. 6)."""
    q, qd = jnp.asarray(QS[3]), jnp.asarray(QDS[3])
    qdd = jnp.array([0.3, -0.2, 0.5])
    J = arm_mod.jacobian(ARM, q)
    k = arm_mod.kinematics(ARM, *q)
    xdd = J @ qdd + jnp.stack(arm_mod.jacobian_dot_qd(ARM, k, *qd))
    f = arm_mod.cartesian_mass_matrix(ARM, q) @ xdd + arm_mod.cartesian_bias(ARM, q, qd)
    tau = (
        arm_mod.mass_matrix(ARM, q) @ qdd
        + arm_mod.bias_forces(ARM, q, qd)
        + arm_mod.joint_friction(ARM, qd)
    )
    np.testing.assert_allclose(J.T @ f, tau, rtol=1e-3, atol=1e-3)
