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

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import fastmath, fuzzy
from anfc_jax._pytree import as_array_fields, check_range, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    jacobian_transpose_apply,
    kinematics,
    tip_position,
    tip_velocity,
)
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference
from anfc_jax.fastmath import select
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
    n_w, n_t = state.w.shape[-1], state.theta.shape[-1]
    flat = FlatState(
        w=tuple(state.w[i, j] for i in range(3) for j in range(n_w)),
        theta=tuple(state.theta[i, j] for i in range(2) for j in range(n_t)),
        k_hat=state.k_hat,
    )
    cmd, flat = flat_step(flat, meas, ref, prepare(gains, dt), geometry)
    w, theta = flat_weights(flat, n_w, n_t)
    return cmd, AnfcState(w=w, theta=theta, k_hat=flat.k_hat, l2=state.l2, l3=state.l3)


ANFC = Controller(init=init, step=step)


# ------------------------------------------------------------------ the fast path (internal)
#
# `step` above is the public, array-shaped interface. The closed loop (`sim.rollout`) carries the
# weights as one scalar per weight instead (`FlatState`), so that under `vmap` each is one (B,)
# array and the whole step is elementwise over the batch; gain-derived constants are computed
# once per rollout (`prepare`). `step` is a thin wrapper around the same `flat_step`.


class FlatState(NamedTuple):
    """ANFC state as scalars: w row-major (channel, rule), theta row-major (channel, set)."""

    w: tuple[Array, ...]
    theta: tuple[Array, ...]
    k_hat: Array


class Prepared(NamedTuple):
    """Gain-derived constants of one rollout, as a few small arrays (computed once, outside the
    time loop; `flat_step` slices them inside the loop, where XLA folds each slice into the
    kernel that uses it: slicing them outside would cost one compiled kernel per scalar)."""

    vec3: Array  # (6, 3): Lambda, K, Q, 1 / boundary layer (1 where 0), dt Gamma, dt leak_w
    bl_on: Array  # (3,) boundary layer > 0
    vec2: Array  # (2, 2): dt Phi, dt leak_theta
    w0: Array  # (3, rules)
    theta0: Array  # (2, sets)
    norm_sets: tuple  # (centres, scales, lo, hi) of ||x||: (n,), (n,), (), ()
    s_sets: tuple  # the same per channel of s: (3, n), (3, n), (3,), (3,)
    v_sets: tuple  # the same per channel of xdot_1, xdot_2: (2, n), (2, n), (2,), (2,)
    est: Array  # (5,): low-pass alpha, min_penetration, min_force, k_min, k_max


class _View(NamedTuple):
    """`Prepared` sliced into scalars, indexed by channel / set."""

    lam: tuple
    K: tuple
    Q: tuple
    bl_inv: tuple
    gamma_dt: tuple
    leak_w_dt: tuple
    bl_on: tuple
    phi_dt: tuple
    leak_theta_dt: tuple
    w0: tuple
    theta0: tuple
    norm_sets: tuple
    s_sets: tuple
    v_sets: tuple
    alpha: Array
    min_penetration: Array
    min_force: Array
    k_min: Array
    k_max: Array


def _rows(a: Array) -> tuple:
    return tuple(a[i] for i in range(a.shape[0]))


def _view(p: Prepared) -> _View:
    def sets(c, h, lo, hi):
        return (_rows(c), _rows(h), lo, hi)

    def per_channel(st):
        c, h, lo, hi = st
        return tuple(sets(c[i], h[i], lo[i], hi[i]) for i in range(c.shape[0]))

    return _View(
        *(_rows(p.vec3[k]) for k in range(6)),
        _rows(p.bl_on),
        _rows(p.vec2[0]),
        _rows(p.vec2[1]),
        tuple(_rows(r) for r in _rows(p.w0)),
        tuple(_rows(r) for r in _rows(p.theta0)),
        sets(*p.norm_sets),
        per_channel(p.s_sets),
        per_channel(p.v_sets),
        *_rows(p.est),
    )


def _sets(centres: Array, widths: Array, shape: tuple[int, ...]) -> tuple:
    c = jnp.broadcast_to(jnp.asarray(centres), shape)
    w = jnp.broadcast_to(jnp.asarray(widths), shape)
    lo, hi = fuzzy.clip_range(c, w)
    return c, fuzzy.gaussian_scale(w), lo, hi


def prepare(gains: Gains, dt: Array) -> Prepared:
    """The gain-derived constants `flat_step` uses, computed once (outside the time loop)."""
    mf, est = gains.memberships, gains.estimator
    n_s = jnp.shape(mf.s_centres)[-1]
    n_v = jnp.shape(mf.velocity_centres)[-1]
    bl = jnp.broadcast_to(jnp.asarray(gains.boundary_layer), (3,))
    on = bl > 0

    def v3(x):
        return jnp.broadcast_to(jnp.asarray(x), (3,))

    def v2(x):
        return jnp.broadcast_to(jnp.asarray(x), (2,))

    vec3 = jnp.stack([v3(gains.Lambda), v3(gains.K), v3(gains.Q), 1.0 / jnp.where(on, bl, 1.0),
                      dt * v3(gains.Gamma), dt * v3(gains.leak_w)])  # fmt: skip
    return Prepared(
        vec3=vec3,
        bl_on=on,
        vec2=jnp.stack([dt * v2(gains.Phi), dt * v2(gains.leak_theta)]),
        w0=jnp.asarray(gains.w0),
        theta0=jnp.asarray(gains.theta0),
        norm_sets=_sets(mf.norm_centres, mf.norm_widths, jnp.shape(mf.norm_centres)[-1:]),
        s_sets=_sets(mf.s_centres, mf.s_widths, (3, n_s)),
        v_sets=_sets(mf.velocity_centres, mf.velocity_widths, (2, n_v)),
        est=jnp.stack(
            [
                jnp.broadcast_to(dt / (est.time_constant + dt), ()),
                est.min_penetration,
                est.min_force,
                est.k_min,
                est.k_max,
            ]
        ),  # fmt: skip
    )


def flat_init(model: ArmParams, gains: Gains) -> FlatState:
    """`init` in the scalar layout."""
    w0, th0 = jnp.asarray(gains.w0), jnp.asarray(gains.theta0)
    return FlatState(
        w=tuple(w0[i, j] for i in range(3) for j in range(w0.shape[-1])),
        theta=tuple(th0[i, j] for i in range(2) for j in range(th0.shape[-1])),
        k_hat=jnp.asarray(gains.estimator.k0),
    )


def flat_weights(flat: FlatState, n_w: int, n_t: int) -> tuple[Array, Array]:
    """(w, theta) as arrays of shape (3, n_w) and (2, n_t)."""
    w = jnp.stack(flat.w, axis=-1).reshape(jnp.shape(flat.k_hat) + (3, n_w))
    theta = jnp.stack(flat.theta, axis=-1).reshape(jnp.shape(flat.k_hat) + (2, n_t))
    return w, theta


def flat_step(
    flat: FlatState,
    meas: Measurement,
    ref: Reference,
    c: Prepared,
    geometry: ArmParams,
    pre: tuple | None = None,
    fz: Callable[..., Any] = fastmath.unfenced,
) -> tuple[Command, FlatState]:
    """One control period on scalars.

    `pre` = (kinematics, x, xdot) of `meas` if the caller knows them; `fz` (see
    `fastmath.fencer`) marks the values every later kernel of the step reads: the sliding
    vector, the memberships and the Cartesian command.
    """
    p = c
    c = _view(p)  # the slices outside the fences fold into the weight-update kernels
    if pre is None:
        kin = kinematics(geometry, *meas.q)
        x1, x2, x3 = tip_position(kin)
        v1, v2, v3 = tip_velocity(geometry, kin, *meas.qd)
    else:
        kin, (x1, x2, x3), (v1, v2, v3) = pre
    f_e = meas.f_e

    def sliding(p, x1, x2, x3, v1, v2, v3, f_e, k_hat_old, ref):
        c = _view(p)  # sliced inside the fence, where it folds into the kernels
        # eq. (10), guarded, optionally low-passed
        k_raw = stiffness_estimate(
            k_hat_old,
            f_e,
            -x3,
            min_penetration=c.min_penetration,
            min_force=c.min_force,
            k_min=c.k_min,
            k_max=c.k_max,
        )
        k_hat = k_hat_old + c.alpha * (k_raw - k_hat_old)
        # eqs (13)-(14): hybrid error and sliding vector
        e = (ref.x_d[0] - x1, ref.x_d[1] - x2, (ref.f_d - f_e) / k_hat)
        e_dot = (ref.xd_d[0] - v1, ref.xd_d[1] - v2, v3)
        s = tuple(e_dot[i] + c.lam[i] * e[i] for i in range(3))
        return s, k_hat, jnp.sqrt(x1 * x1 + x2 * x2 + x3 * x3)

    s, k_hat, norm = fz(sliding, p, x1, x2, x3, v1, v2, v3, f_e, flat.k_hat, ref)

    # eqs (24)-(30): memberships of ||x||, s_i (table 1) and xdot_1, xdot_2 (table 2), each as
    # (e, inv) with normalised membership e_j * inv; the shifts first, so that no exponential
    # recomputes the logits of its neighbours
    def membership_inputs(c):
        return ((norm, c.norm_sets), *zip(s, c.s_sets, strict=True), (v1, c.v_sets[0]),
                (v2, c.v_sets[1]))  # fmt: skip

    def shifts_of(p, xs):
        sets = [st for _, st in membership_inputs(_view(p))]
        return tuple(fuzzy.log_membership_max(x, *st) for x, st in zip(xs, sets, strict=True))

    def terms_of(p, xs, ms):
        sets = [st for _, st in membership_inputs(_view(p))]
        return tuple(
            fuzzy.membership_terms(x, *st, shift=m) for x, st, m in zip(xs, sets, ms, strict=True)
        )

    xs = (norm, *s, v1, v2)
    terms = fz(terms_of, p, xs, fz(shifts_of, p, xs))
    (e_n, inv_n), s_terms, xi_terms = terms[0], terms[1:4], terms[4:6]
    n_b = len(e_n)
    n_v = len(xi_terms[0][0])
    th = [flat.theta[i * n_v : (i + 1) * n_v] for i in range(2)]

    def command(p, s, f_e, w, th):
        c = _view(p)
        # eq. (25): u_i = sum_(a, b) w_iab p_a n_b, the firing strength of rule (a, b) being
        # the product of the normalised memberships of s_i (outer) and ||x|| (inner)
        f_h = []
        f_s_hat = []
        for i in range(3):
            e_s, inv_s = s_terms[i]
            n_r = len(e_s) * n_b
            w_i = w[i * n_r : (i + 1) * n_r]
            rows = [
                e_a * functools.reduce(jnp.add, [w_i[a * n_b + b] * e_n[b] for b in range(n_b)])
                for a, e_a in enumerate(e_s)
            ]
            u = functools.reduce(jnp.add, rows) * (inv_s * inv_n)
            if i < 2:  # eq. (28): friction subcompensator output times f_e
                e_v, inv_v = xi_terms[i]
                y = functools.reduce(jnp.add, [th[i][j] * e_v[j] for j in range(n_v)]) * inv_v
                extra = y * f_e
                f_s_hat.append(extra)
            else:
                extra = f_e
            sgn = select(c.bl_on[i], jnp.tanh(s[i] * c.bl_inv[i]), jnp.sign(s[i]))
            # eq. (58): f = w^T eta + f_e + f_s_hat + K s + Q sgn(s)
            f_h.append(u + c.K[i] * s[i] + c.Q[i] * sgn + extra)
        return tuple(f_h), tuple(f_s_hat)

    f_h, f_s_hat = fz(command, p, s, f_e, flat.w, th)
    # back from hybrid to Cartesian coordinates: the third channel pushes down (-x3)
    tau = jacobian_transpose_apply(geometry, kin, f_h[0], f_h[1], -f_h[2])

    # eq. (46), integrated over this step (explicit Euler), with optional sigma-leakage; the
    # per-row factors dt Gamma_i s_i p_a (and dt Phi_i s_i f_e / sum) are computed once
    def rates(p, s, f_e):
        c = _view(p)
        ga = []
        for i in range(3):
            e_s, inv_s = s_terms[i]
            g = c.gamma_dt[i] * s[i] * (inv_s * inv_n)
            ga.append(tuple(g * e_a for e_a in e_s))
        gv = tuple(c.phi_dt[i] * (s[i] * f_e) * xi_terms[i][1] for i in range(2))
        return tuple(ga), gv

    ga, gv = fz(rates, p, s, f_e)
    w_new = []
    for i in range(3):
        n_r = len(ga[i]) * n_b
        for a, ga_ia in enumerate(ga[i]):
            for b in range(n_b):
                r = a * n_b + b
                w = flat.w[i * n_r + r]
                w_new.append(w + (ga_ia * e_n[b] - c.leak_w_dt[i] * (w - c.w0[i][r])))
    theta_new = []
    for i in range(2):
        e_v = xi_terms[i][0]
        for j in range(n_v):
            t = th[i][j]
            theta_new.append(t + (gv[i] * e_v[j] - c.leak_theta_dt[i] * (t - c.theta0[i][j])))
    new = FlatState(w=tuple(w_new), theta=tuple(theta_new), k_hat=k_hat)
    return Command(tau=tau, s=s, k_hat=k_hat, f_s_hat=f_s_hat), new
