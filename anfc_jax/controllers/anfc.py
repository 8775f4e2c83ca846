"""The adaptive neuro-fuzzy controller (ANFC) of the paper (eqs 11-14, 24-31, 46, 58).

Hybrid coordinates: X = [x1, x2, delta] with delta = f_e / k_hat the penetration (eq. 11), so the
third channel pushes *into* the surface. The hybrid error (eq. 13) is
e = [xd1 - x1, xd2 - x2, (f_d - f_e) / k_hat]; its rate is taken from the tip velocity,
de3/dt = xdot3 (exact for constant f_d and stiffness), rather than from a differentiated force.

On a non-flat surface the simulator gives the controller its nominal surface frame
(`controllers.base.SurfaceFrame` in `Reference.frame`): the hybrid coordinates are then the
tangents t1, t2 and the inward normal -n there, e = ((x_d - x).t1, (x_d - x).t2, (f_d - f_e) /
k_hat) with x_d the path point on the nominal surface, de3/dt = xdot.n, eq. (10) with the
nominal penetration, and tau = J^T (f1 t1 + f2 t2 - f3 n) (docs/DEVIATIONS.md B4).

The controller uses no model of the arm or the surface: only the measured joint angles and rates
(through the Jacobian of eq. 4), the force sensor, the stiffness estimate k_hat (eq. 10) and its
own adaptive weights w (subcontrollers) and theta (friction subcompensators).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import (
    as_array_fields,
    broadcast_channels,
    pytree_dataclass,
)
from anfc_jax.arm import ArmParams, jacobian_transpose_apply, smooth_sign
from anfc_jax.controllers import fuzzy
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference, StepContext
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.surface import stiffness_estimate
from anfc_jax.validate import check_range

Array = jax.Array

N_RULES = 9  # table 1: 3 sets of ||x|| times 3 sets of s_i
N_FRICTION_RULES = 7  # table 2: NB, NM, N, Z, P, PM, PB
# gains with one value per channel: x1, x2, force (or x1, x2 for the friction subcompensators)
PER_CHANNEL = {"K": 3, "Lambda": 3, "Gamma": 3, "Phi": 2, "Q": 3, "boundary_layer": 3,
               "leak_w": 3, "leak_theta": 2}  # fmt: skip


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
class AnfcGains:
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
        broadcast_channels(self, "AnfcGains", PER_CHANNEL)  # a number is the same on every channel
        for name in ("K", "Lambda", "Gamma", "Phi", "Q", "boundary_layer"):
            check_range("AnfcGains", name, getattr(self, name), 0.0, 1e9)
        for name in ("leak_w", "leak_theta"):
            check_range("AnfcGains", name, getattr(self, name), 0.0, 1e6)

    @classmethod
    def paper(cls) -> AnfcGains:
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
    def working(cls) -> AnfcGains:
        """The working preset: every deviation from `paper()` is listed in docs/DEVIATIONS.md."""
        return cls(
            memberships=Memberships(
                s_centres=((-0.2, 0.0, 0.2), (-0.2, 0.0, 0.2), (-1.0, 0.0, 1.0)),
                s_widths=((0.1, 0.1, 0.1), (0.1, 0.1, 0.1), (0.5, 0.5, 0.5)),
            ),
            estimator=StiffnessEstimator(time_constant=0.02),
        )

    @classmethod
    def robust(cls) -> AnfcGains:
        """The min-max tuned preset: `working()` tuned against the worst case of the
        robustness_100k box by `anfc tune sweeps/tune_minmax.toml` (30 Adam steps, 3 s horizon,
        32 random plants plus a pool of 8 adversarial ones from a worst-case search every 3
        steps, the mean loss over both; the best validated step, float32). Checked by
        `benchmarks/tune_minmax.py` (benchmarks/FALSIFY.md, "Min-max tuning"): a fresh search
        of that box over 3 s finds no divergence (worst rho -0.36, against -8.3 for `working()`,
        which diverges); 1 of 2,000 held-out plants fails at 10 s (working: 4.6%); all six
        paper cases pass the thresholds of tests/test_paper_claims.py. CVaR tuning on the same
        budget did as well on these checks. Unlike `working()`: exact sgn(s) on channel 1
        (boundary layer 0), K_1 = 29 (the paper's 30), and the k_hat low-pass at its tuning
        bound (0.1 s). See docs/DEVIATIONS.md."""
        return cls(
            K=(29.179329, 189.2404, 175.00615),
            Lambda=(46.74747, 46.209183, 147.42119),
            Gamma=(5083.369, 4480.0894, 16905.938),
            Phi=(0.50690633, 1.4792714),
            Q=(0.26294875, 1.4607487, 2.0879638),
            boundary_layer=(0.0, 0.060266327, 0.05660053),
            leak_w=(0.21031049, 0.0, 0.0),
            memberships=Memberships(
                s_centres=((-0.2, 0.0, 0.2), (-0.2, 0.0, 0.2), (-1.0, 0.0, 1.0)),
                s_widths=(
                    (0.11073114, 0.06274089, 0.040529046),
                    (0.052794307, 0.17234623, 0.050172433),
                    (0.20099571, 1.1229808, 0.21236716),
                ),
            ),
            estimator=StiffnessEstimator(time_constant=0.1),
        )


class AnfcState(NamedTuple):
    """ANFC state, one scalar per weight (a (B,) array each in a stacked batch), so that the
    whole step is elementwise and XLA fuses it into a few loop kernels (multi-output fusion on
    CPU: see `anfc_jax.xla_flags`): w the subcontroller weights (N) row-major (channel, rule),
    theta the subcompensator weights row-major (channel, set), k_hat the stiffness estimate
    (N/m). `weights` gives w and theta as arrays."""

    w: tuple[Array, ...]
    theta: tuple[Array, ...]
    k_hat: Array


def init(model: ArmParams, gains: AnfcGains) -> AnfcState:
    """Initial ANFC state: w(0), theta(0), k_hat(0). The ANFC uses no model: only the link
    lengths of the nominal arm the loop passes each step, for the Jacobian."""
    w0, th0 = jnp.asarray(gains.w0), jnp.asarray(gains.theta0)
    return AnfcState(
        w=tuple(w0[i, j] for i in range(3) for j in range(w0.shape[1])),
        theta=tuple(th0[i, j] for i in range(2) for j in range(th0.shape[1])),
        k_hat=jnp.asarray(gains.estimator.k0),
    )


def weights(state: AnfcState, n_w: int, n_t: int) -> tuple[Array, Array]:
    """(w, theta) as arrays of shape (..., 3, n_w) and (..., 2, n_t)."""
    w = jnp.stack(state.w, axis=-1).reshape(jnp.shape(state.k_hat) + (3, n_w))
    theta = jnp.stack(state.theta, axis=-1).reshape(jnp.shape(state.k_hat) + (2, n_t))
    return w, theta


def _dot(weights: tuple[Array, ...], firing: tuple[Array, ...]) -> Array:
    return sum(w * f for w, f in zip(weights, firing, strict=True))


class Prepared(NamedTuple):
    """What `step` needs of the gains beyond the gains themselves, computed once per
    rollout, outside the time loop (measured: computing them in every step cost 10-25% of the
    throughput, benchmarks/RESULTS.md): the prepared fuzzy sets (`fuzzy.scalar_sets`: scales,
    clip ranges) of ||x||, each s_i, and xdot_1, xdot_2, and the low-pass factor of eq. (10)."""

    norm_sets: fuzzy.ScalarSets
    s_sets: tuple[fuzzy.ScalarSets, ...]
    v_sets: fuzzy.ScalarSets
    alpha: Array  # dt / (time_constant + dt)


def prepare(gains: AnfcGains, dt: Array) -> Prepared:
    """The `Prepared` constants of `gains` at time step dt (s)."""
    mf = gains.memberships
    return Prepared(
        norm_sets=fuzzy.scalar_sets(mf.norm_centres, mf.norm_widths),
        s_sets=tuple(fuzzy.scalar_sets(mf.s_centres[i], mf.s_widths[i]) for i in range(3)),
        v_sets=fuzzy.scalar_sets(mf.velocity_centres, mf.velocity_widths),
        alpha=dt / (gains.estimator.time_constant + dt),
    )


def step(
    flat: AnfcState, meas: Measurement, ref: Reference, gains: AnfcGains, ctx: StepContext
) -> tuple[Command, AnfcState]:
    """One control period: stiffness estimate, sliding vector, fuzzy control, adaptation.
    Records "s" (m/s, hybrid coordinates), "k_hat" (N/m), "f_s_hat" (N, x1 and x2), the
    weights "w" (3, 9) and "theta" (2, 7) before the step, and the Lyapunov term
    "sKs" = -s^T K s (W)."""
    c, dt, geometry = ctx.constants, ctx.dt, ctx.model
    kin, (x1, x2, x3), (v1, v2, v3) = ctx.tip
    f_e, est = meas.f_e, gains.estimator
    # the surface frame: None is the flat surface, x3 up, penetration -x3; else the
    # hybrid coordinates are (t1, t2, -n) of the nominal frame at the measured tip
    fr = getattr(ref, "frame", None)
    pen = -x3 if fr is None else fr.depth

    # eq. (10), guarded, then low-passed with the time constant est.time_constant
    k_raw = stiffness_estimate(
        flat.k_hat, f_e, pen, min_penetration=est.min_penetration, min_force=est.min_force,
        k_min=est.k_min, k_max=est.k_max,
    )  # fmt: skip
    k_hat = flat.k_hat + c.alpha * (k_raw - flat.k_hat)

    # eqs (13)-(14): hybrid error and sliding vector
    if fr is None:
        e = (ref.x_d[0] - x1, ref.x_d[1] - x2, (ref.f_d - f_e) / k_hat)
        e_dot = (ref.xd_d[0] - v1, ref.xd_d[1] - v2, v3)
        v_t = (v1, v2)
    else:  # tangential errors to the desired point on the nominal surface; de3/dt = v.n
        dx = (fr.x_d[0] - x1, fr.x_d[1] - x2, fr.x_d[2] - x3)
        dv = (fr.xd_d[0] - v1, fr.xd_d[1] - v2, fr.xd_d[2] - v3)
        e = (_dot(dx, fr.t1), _dot(dx, fr.t2), (ref.f_d - f_e) / k_hat)
        e_dot = (_dot(dv, fr.t1), _dot(dv, fr.t2), _dot((v1, v2, v3), fr.normal))
        v_t = (_dot((v1, v2, v3), fr.t1), _dot((v1, v2, v3), fr.t2))
    s = tuple(e_dot[i] + gains.Lambda[i] * e[i] for i in range(3))

    # eqs (24)-(27): memberships of ||x|| and of each s_i (table 1), and eq. (29) of the tip
    # velocity along x1, x2 (table 2), as (e, inv): normalised membership e_j * inv
    e_p, inv_p = fuzzy.membership_terms(jnp.sqrt(x1 * x1 + x2 * x2 + x3 * x3), c.norm_sets)
    e_n = [fuzzy.membership_terms(s[i], c.s_sets[i]) for i in range(3)]
    e_v = [fuzzy.membership_terms(v, c.v_sets) for v in v_t]
    n_p, n_v = len(e_p), len(e_v[0][0])
    n_r = len(e_n[0][0]) * n_p
    w = [flat.w[i * n_r : (i + 1) * n_r] for i in range(3)]
    theta = [flat.theta[i * n_v : (i + 1) * n_v] for i in range(2)]

    # eq. (25): u_i = w_i^T eta_i, the firing strength of rule (a, b) of table 1 being the
    # product of the normalised memberships n_a(s_i) p_b(||x||): summed row by row, normalised once
    u = [
        sum(e_a * _dot(w[i][a * n_p : (a + 1) * n_p], e_p) for a, e_a in enumerate(e_n[i][0]))
        * (e_n[i][1] * inv_p)
        for i in range(3)
    ]
    # eq. (28): friction subcompensators, f_s_hat_i = theta_i^T xi_i f_e
    f_s_hat = tuple(_dot(theta[i], e_v[i][0]) * e_v[i][1] * f_e for i in range(2))
    # eq. (58): f_i = w_i^T eta_i + (f_s_hat_i, or f_e on the force channel) + K s + Q sgn(s)
    compensation = (*f_s_hat, f_e)
    f_h = tuple(
        u[i] + compensation[i] + gains.K[i] * s[i]
        + gains.Q[i] * smooth_sign(s[i], gains.boundary_layer[i])
        for i in range(3)
    )  # fmt: skip
    # eqs (5), (11): tau = J^T f, back from hybrid coordinates (the third channel pushes down)
    if fr is None:
        tau = jacobian_transpose_apply(geometry, kin, f_h[0], f_h[1], -f_h[2])
    else:  # f = f1 t1 + f2 t2 - f3 n: the third channel pushes into the nominal surface
        tau = jacobian_transpose_apply(
            geometry,
            kin,
            *(f_h[0] * fr.t1[i] + f_h[1] * fr.t2[i] - f_h[2] * fr.normal[i] for i in range(3)),
        )

    # eq. (46), one explicit Euler step: dw_i = Gamma_i s_i eta_i, dtheta_i = Phi_i s_i f_e xi_i,
    # with optional sigma-leakage towards w0, theta0, w <- (1 - dt sigma) w + dt sigma w0 + dw;
    # the row factor dt Gamma_i s_i n_a and the kept fraction 1 - dt sigma once. (Written so, the
    # adjoint scales each weight's cotangent by one factor: 30 fewer backward kernels per step
    # than w + (dw - dt sigma (w - w0)), benchmarks/RESULTS.md.)
    w0, theta0 = jnp.asarray(gains.w0), jnp.asarray(gains.theta0)
    w_new = []
    for i in range(3):
        g = dt * gains.Gamma[i] * s[i] * (e_n[i][1] * inv_p)
        leak = dt * gains.leak_w[i]
        kept = 1.0 - leak
        for a, e_a in enumerate(e_n[i][0]):
            g_a = g * e_a
            for b in range(n_p):
                r = a * n_p + b
                w_new.append(kept * w[i][r] + (g_a * e_p[b] + leak * w0[i, r]))
    theta_new = []
    for i in range(2):
        g = dt * gains.Phi[i] * s[i] * f_e * e_v[i][1]
        leak = dt * gains.leak_theta[i]
        kept = 1.0 - leak
        for j in range(n_v):
            theta_new.append(kept * theta[i][j] + (g * e_v[i][0][j] + leak * theta0[i, j]))
    new = AnfcState(w=tuple(w_new), theta=tuple(theta_new), k_hat=k_hat)
    w_before, theta_before = weights(flat, np.shape(gains.w0)[-1], np.shape(gains.theta0)[-1])
    k = gains.K
    sks = -(k[0] * s[0] * s[0] + k[1] * s[1] * s[1] + k[2] * s[2] * s[2])
    record = {"s": jnp.stack(s, axis=-1), "k_hat": k_hat, "f_s_hat": jnp.stack(f_s_hat, axis=-1),
              "w": w_before, "theta": theta_before, "sKs": sks}  # fmt: skip
    return Command(tau=tau, record=record), new


ANFC = ControllerKind(
    name="anfc",
    gains_cls=AnfcGains,
    presets={"working": AnfcGains.working, "paper": AnfcGains.paper, "robust": AnfcGains.robust},
    controller=Controller(init=init, step=step, prepare=prepare),
    elementwise=True,
    knows="none",
    supports_surface_frame=True,
    summary="the paper's adaptive neuro-fuzzy controller (model-free, adaptive)",
)
KIND = ANFC
