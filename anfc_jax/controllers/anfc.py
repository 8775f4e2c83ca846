"""The adaptive neuro-fuzzy controller (ANFC) of the paper (eqs 11-14, 24-31, 46, 58).

Hybrid coordinates: X = [x1, x2, delta] with delta = f_e / k_hat the penetration (eq. 11), so the
third channel pushes *into* the surface. The hybrid error (eq. 13) is
e = [xd1 - x1, xd2 - x2, (f_d - f_e) / k_hat]; its rate is taken from the tip velocity,
de3/dt = xdot3 (exact for constant f_d and stiffness), rather than from a differentiated force.

The controller uses no model of the arm or the surface: only the measured joint angles and rates
(through the Jacobian of eq. 4), the force sensor, the stiffness estimate k_hat (eq. 10) and its
own adaptive weights w (subcontrollers) and theta (friction subcompensators).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import fuzzy
from anfc_jax._pytree import as_array_fields, check_range, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    jacobian_transpose_apply,
    kinematics,
    smooth_sign,
    tip_position,
    tip_velocity,
)
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference
from anfc_jax.surface import stiffness_estimate

Array = jax.Array

N_RULES = 9  # table 1: 3 sets of ||x|| times 3 sets of s_i
N_FRICTION_RULES = 7  # table 2: NB, NM, N, Z, P, PM, PB


@pytree_dataclass
class Memberships:
    """Gaussian input sets (Figs 7 and 9 are lost from the paper; these are our choice).

    Attributes:
      norm_centres, norm_widths: sets P, PM, PB of ||x|| (m), shape (3,).
      s_centres, s_widths: sets N, Z, P of s_i per channel (m/s), shape (3, 3).
      velocity_centres, velocity_widths: sets NB..PB of the tip velocity component (m/s), (7,).
    """

    norm_centres: Array = (0.5, 1.0, 1.5)
    norm_widths: Array = (0.25, 0.25, 0.25)
    s_centres: Array = ((-1.0, 0.0, 1.0),) * 3
    s_widths: Array = ((0.5, 0.5, 0.5),) * 3
    velocity_centres: Array = (-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6)
    velocity_widths: Array = (0.1,) * 7

    def __post_init__(self) -> None:
        as_array_fields(self)
        for name in ("norm_widths", "s_widths", "velocity_widths"):
            check_range("Memberships", name, getattr(self, name), 0.0, 1e6, lo_open=True)


@pytree_dataclass
class StiffnessEstimator:
    """Settings of the guarded online stiffness estimate (eq. 10).

    Attributes:
      k0: estimate before the first valid measurement (N/m).
      time_constant: first-order low-pass on the estimate (s); 0 means the raw eq. (10).
      min_penetration: below this measured penetration (m) the estimate is held.
      min_force: below this measured force (N) the estimate is held.
      k_min, k_max: clip range of the estimate (N/m).
    """

    k0: Array = 1.0e4
    time_constant: Array = 0.0
    min_penetration: Array = 2.0e-4
    min_force: Array = 1.0
    k_min: Array = 1.0e2
    k_max: Array = 1.0e7

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("StiffnessEstimator", "k0", self.k0, 0.0, 1e9, lo_open=True)
        check_range("StiffnessEstimator", "time_constant", self.time_constant, 0.0, 100.0)
        check_range("StiffnessEstimator", "min_penetration", self.min_penetration, 0.0, 1.0)
        check_range("StiffnessEstimator", "min_force", self.min_force, 0.0, 1e6)
        check_range("StiffnessEstimator", "k_min", self.k_min, 0.0, 1e9, lo_open=True)


def _ramp_weights() -> np.ndarray:
    # w(0) = [-4 ... 4] (sec. 6), in the order of table 1 read row by row: rules
    # (s=N, ||x||=P) ... (s=P, ||x||=PB). So M9 = -4 ... M1 = +4, which makes the initial rule
    # surface increase with s_i (stabilising), the "prior knowledge" the paper mentions.
    return np.tile(np.arange(-4.0, 5.0), (3, 1))


@pytree_dataclass
class Gains:
    """ANFC gains (all diagonal matrices stored as their diagonals).

    Attributes:
      K: sliding gain (eq. 17), per channel (N s/m).
      Lambda: sliding-surface slope (eq. 14), per channel (1/s).
      Gamma: adaptation rate of w_i (eq. 46), Gamma_i = Gamma[i] * I (N/m).
      Phi: adaptation rate of theta_i (eq. 46), Phi_i = Phi[i] * I, channels x1, x2 (1/(N m)).
      Q: robust gain of eq. (58) (N).
      boundary_layer: width of the smooth sgn(s) in eq. (58) (m/s); 0 is the exact sign.
      w0: initial subcontroller weights (N), shape (3, 9), rule order of table 1 row by row.
      theta0: initial subcompensator weights (dimensionless), shape (2, 7).
      leak_w, leak_theta: sigma-modification rates (1/s) pulling w, theta back to w0, theta0;
        0 is the paper's pure integral law.
      memberships: the input fuzzy sets.
      estimator: the stiffness-estimate settings.
    """

    K: Array = (100.0, 100.0, 200.0)
    Lambda: Array = (20.0, 20.0, 200.0)
    Gamma: Array = (2000.0, 2000.0, 5000.0)
    Phi: Array = (1.0, 1.0)
    Q: Array = (1.0, 1.0, 1.0)
    boundary_layer: Array = (0.02, 0.02, 0.02)
    w0: Array = None  # type: ignore[assignment]
    theta0: Array = None  # type: ignore[assignment]
    leak_w: Array = (0.1, 0.1, 0.0)
    leak_theta: Array = (0.0, 0.0)
    memberships: Memberships = None  # type: ignore[assignment]
    estimator: StiffnessEstimator = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.w0 is None:
            object.__setattr__(self, "w0", _ramp_weights())
        if self.theta0 is None:
            object.__setattr__(self, "theta0", np.zeros((2, N_FRICTION_RULES)))
        if self.memberships is None:
            object.__setattr__(self, "memberships", Memberships())
        if self.estimator is None:
            object.__setattr__(self, "estimator", StiffnessEstimator())
        as_array_fields(self)
        for name in ("K", "Lambda", "Gamma", "Phi", "Q", "boundary_layer"):
            check_range("Gains", name, getattr(self, name), 0.0, 1e9)
        for name in ("leak_w", "leak_theta"):
            check_range("Gains", name, getattr(self, name), 0.0, 1e6)

    @classmethod
    def paper(cls) -> Gains:
        """The printed gains of sec. 6, read literally (they do not work: see the README)."""
        return cls(
            K=(30.0, 30.0, 30.0),
            Lambda=(0.4, 0.4, 0.4),
            Gamma=(50.0, 50.0, 50.0),
            Phi=(50.0, 50.0),
            Q=(10.0, 10.0, 10.0),
            boundary_layer=(0.0, 0.0, 0.0),
            leak_w=(0.0, 0.0, 0.0),
            leak_theta=(0.0, 0.0),
            estimator=StiffnessEstimator(time_constant=0.0),
        )

    @classmethod
    def working(cls) -> Gains:
        """The working preset: every deviation from `paper()` is listed in docs/DEVIATIONS.md."""
        return cls(
            memberships=Memberships(
                s_centres=((-0.2, 0.0, 0.2), (-0.2, 0.0, 0.2), (-1.0, 0.0, 1.0)),
                s_widths=((0.1, 0.1, 0.1), (0.1, 0.1, 0.1), (0.5, 0.5, 0.5)),
            ),
            estimator=StiffnessEstimator(time_constant=0.02),
        )


@pytree_dataclass
class AnfcState:
    """Controller state: adaptive weights, the stiffness estimate and the known geometry.

    Attributes:
      w: subcontroller weights (N), (3, 9). theta: subcompensator weights, (2, 7).
      k_hat: stiffness estimate (N/m). l2, l3: link lengths (m) for the Jacobian.
    """

    w: Array
    theta: Array
    k_hat: Array
    l2: Array
    l3: Array


def init(model: ArmParams, gains: Gains) -> AnfcState:
    """Initial ANFC state: w(0), theta(0), k_hat(0); keeps only the arm's link lengths."""
    return AnfcState(
        w=jnp.asarray(gains.w0),
        theta=jnp.asarray(gains.theta0),
        k_hat=jnp.asarray(gains.estimator.k0),
        l2=model.l2,
        l3=model.l3,
    )


def step(
    state: AnfcState, meas: Measurement, ref: Reference, gains: Gains, dt: Array
) -> tuple[Command, AnfcState]:
    """One control period: stiffness estimate, sliding vector, fuzzy control, adaptation."""
    geometry = ArmParams(l2=state.l2, l3=state.l3)
    kin = kinematics(geometry, *meas.q)
    x1, x2, x3 = tip_position(kin)
    v1, v2, v3 = tip_velocity(geometry, kin, *meas.qd)
    f_e = meas.f_e
    est = gains.estimator

    # eq. (10), guarded, optionally low-passed
    k_raw = stiffness_estimate(
        state.k_hat,
        f_e,
        -x3,
        min_penetration=est.min_penetration,
        min_force=est.min_force,
        k_min=est.k_min,
        k_max=est.k_max,
    )
    alpha = dt / (est.time_constant + dt)
    k_hat = state.k_hat + alpha * (k_raw - state.k_hat)

    # eqs (13)-(14): hybrid error and sliding vector
    e = (ref.x_d[0] - x1, ref.x_d[1] - x2, (ref.f_d - f_e) / k_hat)
    e_dot = (ref.xd_d[0] - v1, ref.xd_d[1] - v2, v3)
    lam = gains.Lambda
    s = tuple(e_dot[i] + lam[i] * e[i] for i in range(3))

    # eqs (24)-(25): subcontrollers on (||x||, s_i), table 1 rule grid
    mf = gains.memberships
    norm_sets = fuzzy.normalised_memberships(
        jnp.sqrt(x1 * x1 + x2 * x2 + x3 * x3), mf.norm_centres, mf.norm_widths
    )
    s_vec = jnp.stack(s)
    s_sets = fuzzy.normalised_memberships(s_vec, mf.s_centres, mf.s_widths)  # (3, 3) via bcast
    eta = fuzzy.grid_firing_strengths(s_sets, norm_sets[None, :])  # (3, 9)
    u_fuzzy = fuzzy.defuzzify(state.w, eta)  # (3,)

    # eqs (26)-(30): friction subcompensators on xdot_1, xdot_2, output times f_e
    v_vec = jnp.stack((v1, v2))
    xi = fuzzy.normalised_memberships(v_vec, mf.velocity_centres, mf.velocity_widths)  # (2, 7)
    f_s_hat = fuzzy.defuzzify(state.theta, xi) * f_e  # eq. (28)

    # eq. (58): f = w^T eta + f_e + f_s_hat + K s + Q sgn(s)
    robust = gains.Q * smooth_sign(s_vec, gains.boundary_layer)
    f_h = u_fuzzy + gains.K * s_vec + robust
    f_h = f_h + jnp.stack((f_s_hat[0], f_s_hat[1], f_e))
    # back from hybrid to Cartesian coordinates: the third channel pushes down (-x3)
    tau = jacobian_transpose_apply(geometry, kin, f_h[0], f_h[1], -f_h[2])

    # eq. (46), integrated over this step (explicit Euler), with optional sigma-leakage
    w_dot = gains.Gamma[:, None] * s_vec[:, None] * eta - gains.leak_w[:, None] * (
        state.w - gains.w0
    )
    theta_dot = gains.Phi[:, None] * (s_vec[:2, None] * f_e) * xi - gains.leak_theta[
        :, None
    ] * (state.theta - gains.theta0)
    new_state = AnfcState(
        w=state.w + dt * w_dot,
        theta=state.theta + dt * theta_dot,
        k_hat=k_hat,
        l2=state.l2,
        l3=state.l3,
    )
    return Command(tau=tau, s=s, k_hat=k_hat, f_s_hat=(f_s_hat[0], f_s_hat[1])), new_state


ANFC = Controller(init=init, step=step)
