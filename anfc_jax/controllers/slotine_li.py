"""Slotine-Li adaptive control with a PI force channel (a rival): knows the model structure.

Slotine & Li, "On the adaptive control of robot manipulators", IJRR 6(3), 1987; Applied
Nonlinear Control, 1991, sec. 9.2. The arm's dynamics are linear in 12 parameters,
M(q) u + C(q, qd) v + G(q) + D(qd) = Y(q, qd, v, u) a (`anfc_jax.controllers.regressor`); the
controller knows Y (the structure), not a: its estimate a_hat starts from the nominal model's a.

Reference velocity, from the task space (x1, x2 position; x3 force, in the ANFC's hybrid units):
  e_i = x_i - x_di (i = 1, 2),   e_f = (f_meas - f_d) / k_nominal (m),   I' = e_f, |I| <= i_max,
  xd_r  = (xd_d1 - Lambda_1 e_1,  xd_d2 - Lambda_2 e_2,  Lambda_3 e_f + Lambda_i I),
  xdd_r = (xdd_d1 - Lambda_1 (xdot_1 - xd_d1),  xdd_d2 - Lambda_2 (xdot_2 - xd_d2),  Lambda_i I').
s_x = xdot - xd_r = 0 is then x1, x2 error dynamics e' = -Lambda e and, on a surface
f_e = k_e (-x3), a PI force loop f' = -(k_e / k_nominal) (Lambda_3 (f - f_d) + Lambda_i k_nominal I)
(Lambda_i = Lambda_3^2 / 4 is critically damped on the nominal surface). I is clamped
(anti-windup) and I' is the clamped integrator's own rate, so xdd_r is the exact derivative of
xd_r except for the force-rate term Lambda_3 f_e' / k_nominal, which is left out: it needs a
differentiated force signal (-k_nominal xdot_3 stands in for it only on the nominal surface, and
switched at contact with a noisy sensor it made the loop blow up on light arms). Off the surface
(f_e = 0) the reference is exact.
Joint space: qr_d = J^{-1} xd_r, qr_dd = J^{-1} (xdd_r - Jdot(q, qd) qr_d), s_q = qd - qr_d.

Control and adaptation (Slotine-Li):
  tau    = Y(q, qd, qr_d, qr_dd) a_hat - J^T (K_x s_x) + J^T (0, 0, -f_meas),
  a_hat' = -Gamma Y^T s_q,  then projected onto the box [box_lo a_nom, box_hi a_nom].
K_D = J^T K_x J (state-dependent, positive definite off the singularities) instead of a
constant joint-space K_D: the proof is the same (V' = -s_q^T K_D(q) s_q = -s_x^T K_x s_x), the
gains are per Cartesian channel like every other controller's, and a constant joint damping
large enough for the heavy joints would break explicit stability on the light elbow
(M^{-1}_33 ~ 48 / kg m^2 here). K_x3 is bounded the same way: K_x3 dt / m_x3 < 2 with
m_x3 ~ 0.56 kg along x3 (0.28 kg on a half-mass arm; K_x3 = 400 already diverges there).
The term -J^T (0, 0, f_meas) cancels the measured contact force (the surface's push +f_e on
the tip), so that the remaining plant is Y a; the surface friction is not in Y and acts as a
disturbance on the s_x loop.

Lyapunov function (free motion, exact structure): V = 1/2 s_q^T M s_q + 1/2 a~^T Gamma^{-1} a~,
a~ = a_hat - a, V' = -s_q^T K_D s_q <= 0 (dM/dt - 2C skew). Projection: for a diagonal Gamma,
clipping each a_hat_j into its interval is the Gamma^{-1}-orthogonal projection onto the box,
which never increases a~^T Gamma^{-1} a~ while the true a is inside the box (parameter
projection: Ioannou & Sun, Robust Adaptive Control, 1996), and keeps a_hat bounded whatever
the excitation.
Chosen over sigma-leakage because it leaves the estimate unbiased inside the box.
Finiteness: a_hat is clipped and I clamped; their updates are finite whenever the torque is,
since every column of Y and s_q enters the torque.

Knows "model structure": Y and J (link lengths), the nominal a as the start and the box centre,
the nominal Coulomb width, and k_nominal to put the force error in metres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    Kinematics,
    jacobian_dot_qd,
    jacobian_inverse_apply,
    jacobian_transpose_apply,
)
from anfc_jax.controllers import regressor
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference, StepContext
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.validate import check_range

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

# default adaptation gains, per parameter of `regressor.PARAM_NAMES`
_GAMMA = (5.0, 5.0, 5.0, 1.0, 200.0, 50.0, 20.0, 20.0, 20.0, 20.0, 20.0, 20.0)


@pytree_dataclass
class SlotineLiGains:
    """Slotine-Li gains.

    Attributes:
      Lambda: reference-velocity gains (1/s): x1, x2 position error rates; x3 the force
        channel's proportional rate (per m of hybrid force error (f - f_d) / k_nominal).
      Lambda_i: the force channel's integral gain (1/s^2).
      K: Cartesian gains on s_x = xdot - xd_r (N s/m), per channel (K_D = J^T diag(K) J).
      Gamma: adaptation gains, one per parameter of `anfc_jax.controllers.regressor.PARAM_NAMES`, in
        a_j' = -Gamma_j (Y^T s_q)_j (unit: that of a_j^2 / J, since Y_j a_j . s_q is a power).
      box_lo, box_hi: projection box of a_hat, as factors of the nominal parameters.
      i_max: anti-windup bound of the force integral I (m s).
      k_nominal: the surface stiffness the force channel assumes (N/m).
    """

    Lambda: Array = (20.0, 20.0, 100.0)
    Lambda_i: Array = 2500.0
    K: Array = (300.0, 300.0, 250.0)
    Gamma: Array = _GAMMA
    box_lo: Array = 0.1
    box_hi: Array = 5.0
    i_max: Array = 1.0e-4
    k_nominal: Array = 1.0e4

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("SlotineLiGains", "Lambda", self.Lambda, 0.0, 1e4, lo_open=True)
        check_range("SlotineLiGains", "Lambda_i", self.Lambda_i, 0.0, 1e6)
        check_range("SlotineLiGains", "K", self.K, 0.0, 1e6, lo_open=True)
        check_range("SlotineLiGains", "Gamma", self.Gamma, 0.0, 1e6)
        check_range("SlotineLiGains", "box_lo", self.box_lo, 0.0, 1.0)
        check_range("SlotineLiGains", "box_hi", self.box_hi, 1.0, 1e3)
        check_range("SlotineLiGains", "i_max", self.i_max, 0.0, 1.0)
        check_range("SlotineLiGains", "k_nominal", self.k_nominal, 0.0, 1e9, lo_open=True)
        for name, n in (("Lambda", 3), ("K", 3), ("Gamma", regressor.N_PARAMS)):
            if jnp.shape(getattr(self, name))[-1:] != (n,):
                raise ValueError(f"SlotineLiGains.{name} must have {n} entries")


def fixed_parameters() -> SlotineLiGains:
    """The default gains with the adaptation off (Gamma = 0): a passivity-based controller on
    the nominal parameters."""
    return SlotineLiGains(Gamma=(0.0,) * regressor.N_PARAMS)


def init(model: ArmParams, gains: SlotineLiGains) -> tuple:
    """(a_hat, I): a_hat the nominal parameters (a tuple of 12 scalars), I = 0 (m s)."""
    return tuple(regressor.parameters(model)), jnp.zeros_like(model.l2)



def jacobian_dot_apply(model: ArmParams, kin: Kinematics, qd: Vec3, w: Vec3) -> Vec3:
    """Jdot(q, qd) w (m/s^2): Jdot is linear in qd and Jdot(q, u) w is symmetric in (u, w)
    (a Hessian of the tip position), so it is (B(qd + w) - B(qd - w)) / 4, B(u) = Jdot(q, u) u."""
    p = jacobian_dot_qd(model, kin, *(qd[i] + w[i] for i in range(3)))
    m = jacobian_dot_qd(model, kin, *(qd[i] - w[i] for i in range(3)))
    return tuple(0.25 * (p[i] - m[i]) for i in range(3))


def adaptive_law(
    kin: Kinematics,
    qd: Vec3,
    qr_d: Vec3,
    qr_dd: Vec3,
    a_hat: tuple[Array, ...],
    gains: SlotineLiGains,
    dt: Array,
    model: ArmParams,
) -> tuple[Vec3, Vec3, tuple[Array, ...]]:
    """The joint-space core: (Y a_hat (N m), s_q (rad/s), the projected a_hat after dt)."""
    cols = regressor.regressor(kin, qd, qr_d, qr_dd, model.coulomb_width)
    tau_model = regressor.apply(cols, a_hat)
    s_q = tuple(qd[i] - qr_d[i] for i in range(3))
    ys = regressor.transpose_apply(cols, s_q)
    a_nom = regressor.parameters(model)
    a_new = tuple(
        jnp.clip(a_hat[j] - dt * gains.Gamma[j] * ys[j],
                 gains.box_lo * a_nom[j], gains.box_hi * a_nom[j])
        for j in range(regressor.N_PARAMS)
    )  # fmt: skip
    return tau_model, s_q, a_new


def step(
    flat: tuple, meas: Measurement, ref: Reference, gains: SlotineLiGains, ctx: StepContext
) -> tuple[Command, tuple]:
    """One step on the nominal model; records its sliding vector "s" (m/s: -s_x1, -s_x2,
    s_x3, the hybrid coordinates' signs)."""
    model, dt = ctx.model, ctx.dt
    kin, x, v = ctx.tip
    a_hat, i_f = flat
    lam, K = gains.Lambda, gains.K
    e_f = (meas.f_e - ref.f_d) / gains.k_nominal
    i_new = jnp.clip(i_f + dt * e_f, -gains.i_max, gains.i_max)  # anti-windup: clamped
    xd_r = (
        ref.xd_d[0] - lam[0] * (x[0] - ref.x_d[0]),
        ref.xd_d[1] - lam[1] * (x[1] - ref.x_d[1]),
        lam[2] * e_f + gains.Lambda_i * i_f,
    )
    xdd_r = (
        ref.xdd_d[0] - lam[0] * (v[0] - ref.xd_d[0]),
        ref.xdd_d[1] - lam[1] * (v[1] - ref.xd_d[1]),
        gains.Lambda_i * (i_new - i_f) / dt,  # the force-rate term omitted (see docstring)
    )
    qd = meas.qd
    qr_d = jacobian_inverse_apply(model, kin, *xd_r)
    jdw = jacobian_dot_apply(model, kin, qd, qr_d)
    qr_dd = jacobian_inverse_apply(model, kin, *(xdd_r[i] - jdw[i] for i in range(3)))
    tau_model, _, a_new = adaptive_law(kin, qd, qr_d, qr_dd, a_hat, gains, dt, model)
    s_x = tuple(v[i] - xd_r[i] for i in range(3))
    # -J^T K_x s_x, and J^T (0, 0, -f_meas): the measured contact force cancelled
    fb = jacobian_transpose_apply(
        model, kin, -K[0] * s_x[0], -K[1] * s_x[1], -K[2] * s_x[2] - meas.f_e
    )
    tau = tuple(tau_model[i] + fb[i] for i in range(3))
    s = jnp.stack((-s_x[0], -s_x[1], s_x[2]), axis=-1)  # x3 up: the hybrid third channel is -x3
    return Command(tau=tau, record={"s": s}), (a_new, i_new)


SLOTINE_LI = ControllerKind(
    name="slotine_li",
    gains_cls=SlotineLiGains,
    presets={"default": SlotineLiGains, "fixed_parameters": fixed_parameters},
    controller=Controller(init=init, step=step),
    elementwise=True,
    knows="model structure",
    summary="Slotine-Li adaptive control (12-parameter regressor) with a PI force channel",
)
KIND = SLOTINE_LI
