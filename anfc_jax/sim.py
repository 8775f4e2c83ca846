"""The closed loop: sensing -> control -> contact -> integration, as one `lax.scan`.

Each step: read the (noisy) sensors at the current state, let the controller produce torques
(held over the step), integrate the arm with the surface's normal and friction forces
(semi-implicit Euler or RK4; contact is re-evaluated at every RK4 stage), update the in-scan
metrics and, optionally, record the time series. Everything is written on scalars so that under
`vmap` the step is elementwise over the batch.

`simulate` runs one scenario and `simulate_batch` a stack of them with one compiled `vmap`;
both are differentiable with respect to the gains.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import export_cache
from anfc_jax._pytree import cast_floats, concrete, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    damped_mass,
    inverse_kinematics,
    jacobian_inverse_apply,
    joint_force_balance,
    joint_friction_slopes,
    kinematics_from_trig,
    mass_entries,
    solve_mass,
    tip_position,
    tip_velocity,
)
from anfc_jax.controllers import CONTROLLERS, CtmGains, Gains, Measurement
from anfc_jax.controllers import anfc as _anfc
from anfc_jax.controllers import ctm as _ctm
from anfc_jax.fastmath import fencer, select, sincos, unfenced
from anfc_jax.metrics import finalize_metrics, init_metrics, update_metrics
from anfc_jax.reference import circle_reference
from anfc_jax.scenario import Scenario, batch_size
from anfc_jax.surface import SurfaceParams, normal_force, stribeck_friction

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

INTEGRATORS = ("semi_implicit_euler", "rk4")
REMATS = ("none", "step", "segment")
# The differentiable loss terms of `rollout(..., loss_terms=True)`: mean squared position error
# (m^2), force error (N^2), joint torque (N^2 m^2) and contact gap (N^2) over the window.
LOSS_TERMS = (
    "mean_square_position_error",
    "mean_square_force_error",
    "mean_square_torque",
    "mean_square_contact_gap",
)
DTYPES = ("float32", "float64")

# Runaway limits that flag a divergence (besides any non-finite value).
RUNAWAY = {"joint_rate": 200.0, "penetration": 0.2, "torque": 1.0e5}


@pytree_dataclass
class PlantState:
    """Joint angles q (rad) and rates qd (rad/s), one scalar per joint."""

    q: Vec3
    qd: Vec3


@pytree_dataclass
class Trajectory:
    """Recorded time series (T steps) and the metrics dict; a leading batch axis if batched.

    Attributes:
      t (T,) s; x (T, 3) true tip position, m; x_des (T, 3) desired position (x3: the height
      at which the true surface gives f_d), m; f_e, f_des (T,) true and desired normal force, N;
      tau (T, 3) joint torques, N m; x_meas (T, 3), f_meas (T,) what the sensors reported;
      f_s, f_s_hat (T, 2) true and estimated surface friction along x1, x2, N;
      k_hat, stiffness (T,) estimated and true k_e, N/m; s (T, 3) sliding vector (hybrid
      coordinates), m/s; w (T, 3, 9), theta (T, 2, 7) adaptive weights (zeros for computed
      torque); V_s (T,) = 1/2 s^T M_x s, J; V_s_dot (T,) its time derivative, W; sKs (T,)
      = -s^T K s, W (zeros for computed torque); metrics: see `anfc_jax.metrics`.
    """

    t: Array
    x: Array
    x_des: Array
    f_e: Array
    f_des: Array
    tau: Array
    x_meas: Array
    f_meas: Array
    f_s: Array
    f_s_hat: Array
    k_hat: Array
    stiffness: Array
    s: Array
    w: Array
    theta: Array
    V_s: Array
    V_s_dot: Array
    sKs: Array  # noqa: N815 (the paper's name)
    metrics: dict[str, Array]


# ------------------------------------------------------------------------------- plant


def contact(
    arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3
) -> tuple[Any, Vec3, Vec3, Array, tuple[Array, Array]]:
    """Kinematics, tip position (m) and velocity (m/s), normal force f_e (N), friction f_s (N)."""
    return _contact(arm, surface, q, qd)


def _contact(
    arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3, fz: Any = unfenced
) -> tuple[Any, Vec3, Vec3, Array, tuple[Array, Array]]:
    trig = fz(lambda q: tuple(x for qi in q for x in reversed(sincos(qi))), q)  # c1, s1, ...
    kin = kinematics_from_trig(arm, *trig)
    x = tip_position(kin)
    v = tip_velocity(arm, kin, *qd)
    f_e = normal_force(surface, x[2], v[2])
    f_s = stribeck_friction(surface, v[0], v[1], f_e)
    return kin, x, v, f_e, f_s


def joint_acceleration(
    arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3, tau: Vec3
) -> Vec3:
    """qdd (rad/s^2) of the arm on the surface under joint torques tau (N m), eqs (1), (8), (9)."""
    return _acceleration(arm, contact(arm, surface, q, qd), qd, tau)


def _acceleration(
    arm: ArmParams,
    con: tuple,
    qd: Vec3,
    tau: Vec3,
    fz: Any = unfenced,
    implicit_dt: Array | None = None,
) -> Vec3:
    """qdd; with `implicit_dt`, the joint friction is taken linearly implicitly over that step:
    (M + dt dD/dqd) qdd = rhs, so that qd + dt qdd is a backward-Euler step in the friction."""
    kin, _, _, f_e, f_s = con

    def balance(*tau):
        rhs = joint_force_balance(arm, kin, qd, tau, (-f_s[0], -f_s[1], f_e))
        # the slopes share tanh(qd / width) with the friction in the balance: one fence
        slopes = None if implicit_dt is None else joint_friction_slopes(arm, *qd)
        return rhs, slopes

    rhs, slopes = fz(balance, *tau)
    m = mass_entries(arm, kin)
    if implicit_dt is not None:
        m = damped_mass(m, implicit_dt, slopes)
    return solve_mass(m, *rhs)


def _axpy(a: Array, x: Vec3, y: Vec3) -> Vec3:
    return tuple(yi + a * xi for xi, yi in zip(x, y, strict=True))


def integrate(
    integrator: str, arm: ArmParams, surface: SurfaceParams, state: PlantState, tau: Vec3, dt: Array
) -> PlantState:
    """One step of the plant with torques held constant (zero-order hold)."""
    return _integrate(integrator, arm, surface, state, tau, dt)


def _integrate(
    integrator: str,
    arm: ArmParams,
    surface: SurfaceParams,
    state: PlantState,
    tau: Vec3,
    dt: Array,
    con: tuple | None = None,
    fz: Any = unfenced,
) -> PlantState:
    """`integrate`, reusing `con` = contact(arm, surface, state.q, state.qd) if given."""
    q, qd = state.q, state.qd

    def acc(q, qd, con=None, implicit_dt=None):
        con = _contact(arm, surface, q, qd, fz) if con is None else con
        return _acceleration(arm, con, qd, tau, fz, implicit_dt)

    if integrator == "semi_implicit_euler":
        # joint friction linearly implicit: the smoothed Coulomb term is a stiff damper on the
        # light elbow that explicit Euler cannot hold at dt = 1 ms (NOTES point 5)
        qd_new = _axpy(dt, acc(q, qd, con, implicit_dt=dt), qd)
        return PlantState(q=_axpy(dt, qd_new, q), qd=qd_new)
    if integrator == "rk4":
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
    raise ValueError(f"integrator {integrator!r} is unknown: allowed {', '.join(INTEGRATORS)}")


def initial_state(sc: Scenario) -> PlantState:
    """At rest on the surface at (R, 0), pressed in to the static penetration f_d / k_e."""
    x0 = jnp.stack([sc.radius, jnp.zeros_like(sc.radius), -sc.force / sc.surface.stiffness])
    q = inverse_kinematics(sc.arm, x0)
    z = jnp.zeros_like(sc.radius)
    return PlantState(q=(q[0], q[1], q[2]), qd=(z, z, z))


def cartesian_energy(arm: ArmParams, kin: Any, s_cart: Vec3) -> Array:
    """1/2 s^T M_x s (J) for a Cartesian vector s, as 1/2 v^T M v with v = J^{-1} s."""
    v = jacobian_inverse_apply(arm, kin, *s_cart)
    m = mass_entries(arm, kin)
    return 0.5 * (
        m.m11 * v[0] ** 2 + m.m22 * v[1] ** 2 + 2 * m.m23 * v[1] * v[2] + m.m33 * v[2] ** 2
    )


# ------------------------------------------------------------------------------ rollout


class _Generic:
    """The fast-path interface (see `controllers.anfc.flat_step`) around a plain `Controller`."""

    def __init__(self, ctrl: Any) -> None:
        self.ctrl = ctrl

    def prepare(self, gains: Any, dt: Array) -> tuple:
        return (gains, dt)

    def flat_init(self, model: ArmParams, gains: Any) -> Any:
        return self.ctrl.init(model, gains)

    def flat_step(self, state, meas, ref, c, model, pre=None):  # noqa: ANN001, ANN201
        return self.ctrl.step(state, meas, ref, *c)

    def flat_weights(self, state: Any, n_w: int, n_t: int) -> tuple[Any, Any]:
        return getattr(state, "w", None), getattr(state, "theta", None)


def _fast(controller: str) -> Any:
    if controller == "anfc":
        return _anfc
    if controller == "ctm":
        return _ctm
    return _Generic(CONTROLLERS[controller])


def rollout(
    sc: Scenario,
    gains: Any,
    key: Array,
    dt: Array,
    transient: Array,
    *,
    controller: str,
    n_steps: int,
    integrator: str,
    record: bool,
    noisy: bool,
    remat: str = "none",
    segment_steps: int = 100,
    loss_terms: bool = False,
    truncate: bool = False,
) -> tuple[dict[str, Array], dict[str, Array] | None]:
    """The closed loop over n_steps (pure; jit/vmap/grad it). Returns (metrics, records).

    The controller runs through its scalar fast path (`controllers.anfc.flat_step`), which
    computes the same as its `step`; without noise it reuses the plant's kinematics.
    `remat` sets what reverse mode stores: "none" (every step's residuals: memory linear in
    n_steps), "step" (`jax.checkpoint` on each step: only the carry per step, still linear) or
    "segment" (`jax.checkpoint` on segments of `segment_steps` steps: the carry at segment
    boundaries plus one segment's residuals, O(n_steps / S + S)). The values are the same.

    For gradient-based tuning (`anfc_jax.tune.closed_loop_metrics`): `loss_terms=True` adds the
    differentiable loss terms `LOSS_TERMS` to the metrics (means over the metrics window; the
    error metrics themselves then carry no gradient: their sqrt has an infinite derivative at
    zero error); `truncate=True` cuts the plant and controller state from the gradient at the
    start of every segment of `segment_steps` steps (truncated backpropagation through time).

    A stacked scenario (leading batch axis B on every field) runs natively batched for the
    built-in controllers: every per-scenario scalar is then a (B,) array, every per-scenario
    vector (3, B) (the batch moved last), so the same elementwise code runs without `vmap`
    (which would re-trace the whole step through its batching rules). `key` is then shared
    (shape (2,)) or one per scenario ((B, 2)). Outputs have the batch axis first either way.
    """
    if remat not in REMATS:
        raise ValueError(f"remat {remat!r} is unknown: allowed {', '.join(REMATS)}")
    if int(segment_steps) < 1:
        raise ValueError(f"segment_steps = {segment_steps} is out of range: allowed >= 1")
    impl = _fast(controller)
    bshape = () if batch_size(sc) is None else (batch_size(sc),)
    if bshape and isinstance(impl, _Generic):
        fn = functools.partial(
            rollout, controller=controller, n_steps=n_steps, integrator=integrator,
            record=record, noisy=noisy, remat=remat, segment_steps=segment_steps,
            loss_terms=loss_terms, truncate=truncate,
        )  # fmt: skip
        key_axis = 0 if jnp.ndim(key) == 2 else None
        return jax.vmap(fn, in_axes=(0, None, key_axis, None, None))(sc, gains, key, dt, transient)
    if bshape:
        sc = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1) if a.ndim > 1 else a, sc)
    dtype = jnp.asarray(sc.radius).dtype

    def batched(tree: Any) -> Any:  # per-scenario scalars -> (B,); unbatched: as they are
        if not bshape:
            return tree
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, bshape), tree)

    plant0 = batched(initial_state(sc))
    consts = impl.prepare(gains, dt)
    ctrl0 = batched(impl.flat_init(sc.arm, gains))
    acc0 = batched(init_metrics(dtype))
    zero = jnp.zeros((), dtype)
    extra0 = batched((zero,) * len(LOSS_TERMS)) if loss_terms else ()
    n_w = int(np.shape(getattr(gains, "w0", np.zeros((3, 9))))[-1])
    n_t = int(np.shape(getattr(gains, "theta0", np.zeros((2, 7))))[-1])
    fz = fencer(jnp.asarray(dt) > 0)  # dt > 0 always (checked): a run-time-true predicate
    generic = isinstance(impl, _Generic)

    def body(carry, i):
        plant, cstate, acc, extra = carry
        t = i.astype(dtype) * dt
        arm_t, surf_t = sc.plant_at(t)
        con = _contact(arm_t, surf_t, plant.q, plant.qd, fz)
        kin, x, v, f_e, f_s = con

        # sensing, eq. (10)'s inputs with optional noise from an explicit key
        if noisy:
            n = _noise(key, i, dtype)
            sq = sc.noise * sc.angle_noise_scale
            q_meas = tuple(plant.q[j] + sq * n[j] for j in range(3))
            f_meas = f_e + sc.noise * sc.force * n[3]
            trig = fz(lambda q: tuple(y for qi in q for y in reversed(sincos(qi))), q_meas)
            kin_m = kinematics_from_trig(sc.arm, *trig)
            pre = (kin_m, tip_position(kin_m), tip_velocity(sc.arm, kin_m, *plant.qd))
        else:
            q_meas, f_meas = plant.q, f_e
            pre = (kin, x, v)  # the controller's kinematics are the plant's
        meas = Measurement(q=q_meas, qd=plant.qd, f_e=f_meas)
        ref = fz(circle_reference, t, sc.radius, sc.angular_speed, sc.ramp_time, sc.force)

        if generic:
            cmd, cstate_new = impl.flat_step(cstate, meas, ref, consts, sc.arm, pre)
        else:
            cmd, cstate_new = impl.flat_step(cstate, meas, ref, consts, sc.arm, pre, fz)
        plant_new = _integrate(integrator, arm_t, surf_t, plant, cmd.tau, dt, con, fz)

        def check(tau, qd_new, x3):
            # divergence: runaway or non-finite; for the built-in controllers the bounds on the
            # torque and the joint rates imply that every new state value is finite (NaN fails
            # every comparison), so their state leaves need not be scanned one by one
            tau_max = functools.reduce(jnp.maximum, [jnp.abs(a) for a in tau])
            rate = functools.reduce(jnp.maximum, [jnp.abs(a) for a in qd_new])
            ok = (
                (rate < RUNAWAY["joint_rate"])
                & (-x3 < RUNAWAY["penetration"])
                & (tau_max < RUNAWAY["torque"])
            )
            return ok, ok & acc.alive, tau_max

        ok, keep, tau_max = fz(check, cmd.tau, plant_new.qd, x[2])
        if generic:
            leaves = jax.tree_util.tree_leaves((plant_new, cstate_new))
            finite = functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a)) for a in leaves])
            ok, keep = ok & finite, keep & finite
        # freeze the state from the divergence on
        plant_next = jax.tree_util.tree_map(lambda a, b: select(keep, a, b), plant_new, plant)
        cstate_next = jax.tree_util.tree_map(lambda a, b: select(keep, a, b), cstate_new, cstate)

        pos_sq = (x[0] - ref.x_d[0]) ** 2 + (x[1] - ref.x_d[1]) ** 2
        force_err = f_e - ref.f_d
        pos_err = jnp.sqrt(jax.lax.stop_gradient(pos_sq) if loss_terms else pos_sq)
        metric_force_err = jax.lax.stop_gradient(force_err) if loss_terms else force_err
        acc_new = update_metrics(acc, t, transient, pos_err, metric_force_err, f_e > 0, tau_max, ok)
        extra_new = extra
        if loss_terms:
            # the loss sums over the same window; `where`, not a product, so that a diverged
            # step's non-finite values never reach them. The gap k_e max(0, x3) is a smooth
            # stand-in for contact loss (the normal force is exactly 0 off the surface)
            counted = acc_new.alive & (t >= transient)
            tau_sq = cmd.tau[0] ** 2 + cmd.tau[1] ** 2 + cmd.tau[2] ** 2
            gap = surf_t.stiffness * jnp.maximum(x[2], 0.0)
            terms = (pos_sq, force_err * force_err, tau_sq, gap * gap)
            extra_new = tuple(
                e + select(counted, v, jnp.zeros_like(v)) for e, v in zip(extra, terms, strict=True)
            )

        out = None
        if record:
            nan = jnp.asarray(jnp.nan, dtype)

            def live(a):
                alive = acc_new.alive.reshape(bshape + (1,) * (jnp.ndim(a) - len(bshape)))
                return jnp.where(alive, a, nan)

            def stack(xs):
                return jnp.stack(xs, axis=-1)

            s_cart = (cmd.s[0], cmd.s[1], -cmd.s[2])
            w, theta = impl.flat_weights(cstate, n_w, n_t)
            out = {
                "x": live(stack(x)),
                "x_des": stack((ref.x_d[0], ref.x_d[1], -ref.f_d / surf_t.stiffness)),
                "f_e": live(f_e),
                "tau": live(stack(cmd.tau)),
                "x_meas": live(stack(pre[1])),
                "f_meas": live(f_meas),
                "f_s": live(stack(f_s)),
                "f_s_hat": live(stack(cmd.f_s_hat)),
                "k_hat": live(cmd.k_hat),
                "stiffness": surf_t.stiffness,
                "s": live(stack(cmd.s)),
                "w": live(jnp.zeros(bshape + (3, n_w), dtype) if w is None else w),
                "theta": live(jnp.zeros(bshape + (2, n_t), dtype) if theta is None else theta),
                "V_s": live(cartesian_energy(arm_t, kin, s_cart)),
            }
        return (plant_next, cstate_next, acc_new, extra_new), out

    carry0 = (plant0, ctrl0, acc0, extra0)
    step = jax.checkpoint(body) if remat == "step" else body

    def segment(carry, start, length):
        if truncate:
            plant, cstate, acc, extra = carry
            carry = (jax.lax.stop_gradient(plant), jax.lax.stop_gradient(cstate), acc, extra)
        return jax.lax.scan(step, carry, start + jnp.arange(length))

    if (remat == "segment" or truncate) and n_steps > segment_steps:
        # an outer scan over (checkpointed) segments of an inner scan, then the remainder
        seg = int(segment_steps)
        n_seg, tail = divmod(n_steps, seg)
        outer = functools.partial(segment, length=seg)
        if remat == "segment":
            outer = jax.checkpoint(outer)
        carry, records = jax.lax.scan(outer, carry0, jnp.arange(n_seg) * seg)
        if records is not None:  # (n_seg, seg, ...) -> (n_seg * seg, ...)
            records = jax.tree_util.tree_map(lambda r: r.reshape((-1,) + r.shape[2:]), records)
        if tail:
            carry, rest = segment(carry, n_seg * seg, tail)
            if records is not None:
                records = jax.tree_util.tree_map(
                    lambda a, b: jnp.concatenate([a, b]), records, rest
                )
    else:
        carry, records = jax.lax.scan(step, carry0, jnp.arange(n_steps))
    acc, extra = carry[2], carry[3]
    if bshape and records is not None:  # (T, B, ...) -> (B, T, ...)
        records = jax.tree_util.tree_map(lambda r: jnp.moveaxis(r, 0, 1), records)
    metrics = finalize_metrics(acc)
    n_window = jnp.maximum(acc.n_window, 1.0)
    for name, total in zip(LOSS_TERMS if loss_terms else (), extra, strict=True):
        metrics[name] = total / n_window
    return metrics, records


def _noise(key: Array, i: Array, dtype: Any) -> tuple[Array, ...]:
    """The step's four standard normal sensor-noise samples (q1, q2, q3, f_e): from
    fold_in(key, i), one draw for a shared key (2,), one per scenario for keys (B, 2)."""

    def draw(k: Array) -> Array:
        return jax.random.normal(jax.random.fold_in(k, i), (4,), dtype)

    n = draw(key) if jnp.ndim(key) == 1 else jax.vmap(draw)(key).T
    return tuple(n[j] for j in range(4))


# ------------------------------------------------------------------------ public entry


def _check_inputs(
    controller: str,
    gains: Any,
    dt: float,
    duration: float,
    integrator: str,
    dtype: str,
    transient: float,
) -> tuple[Any, int]:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller {controller!r} is unknown: allowed {', '.join(CONTROLLERS)}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r} is unknown: allowed {', '.join(INTEGRATORS)}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r} is unknown: allowed {', '.join(DTYPES)}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "dtype 'float64' needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
            "(or set JAX_ENABLE_X64=1) before creating arrays"
        )
    dt_c = concrete(dt)
    if dt_c is None or dt_c.ndim or not (0 < dt_c <= 0.1):
        raise ValueError(f"dt = {dt} is out of range: allowed (0, 0.1] s, a Python number")
    dur_c = concrete(duration)
    if dur_c is None or dur_c.ndim or not (dt_c <= dur_c <= 1e5):
        raise ValueError(f"duration = {duration} is out of range: allowed [dt, 1e5] s")
    tr_c = concrete(transient)
    if tr_c is None or tr_c.ndim or not (0 <= tr_c < dur_c):
        raise ValueError(f"transient = {transient} is out of range: allowed [0, duration) s")
    expected = Gains if controller == "anfc" else CtmGains
    if gains is None:
        gains = Gains.working() if controller == "anfc" else CtmGains()
    elif not isinstance(gains, expected):
        raise ValueError(
            f"gains for controller {controller!r} must be {expected.__name__}, "
            f"got {type(gains).__name__}"
        )
    return gains, int(math.floor(float(dur_c) / float(dt_c) + 1e-9))


@functools.partial(
    jax.jit, static_argnames=("controller", "n_steps", "integrator", "record", "noisy", "dtype")
)
def _run(sc, gains, key, dt, transient, *, controller, n_steps, integrator, record, noisy, dtype):
    # cast inside the jit: eager casts would each compile a tiny computation on first use
    dt_ = jnp.float64 if dtype == "float64" else jnp.float32
    sc, gains = cast_floats(sc, dt_), cast_floats(gains, dt_)
    dt, transient = jnp.asarray(dt, dt_), jnp.asarray(transient, dt_)
    metrics, records = rollout(
        sc, gains, key, dt, transient, controller=controller, n_steps=n_steps,
        integrator=integrator, record=record, noisy=noisy,
    )  # fmt: skip
    if records is None:
        return metrics, None, None
    return metrics, records, _derived(records, sc, gains, dt, n_steps, controller)


def _derived(records: dict[str, Array], sc: Scenario, gains: Any, dt: Array, n_steps: int,
             controller: str) -> dict[str, Array]:  # fmt: skip
    """The Trajectory series computed from the records (in the jit)."""
    dtype = records["f_e"].dtype
    V = records["V_s"]
    s = records["s"]
    if controller == "anfc":
        sKs = -jnp.sum(jnp.asarray(gains.K) * s * s, axis=-1)
    else:
        sKs = jnp.zeros_like(V)
    force = jnp.asarray(sc.force)[..., None]
    return {
        "t": jnp.arange(n_steps, dtype=dtype) * dt,
        "f_des": jnp.broadcast_to(force, records["f_e"].shape),
        "V_s_dot": jnp.gradient(V, dt, axis=-1),
        "sKs": sKs,
    }


def _finish(records: dict[str, Array], metrics: dict[str, Array], derived: dict[str, Array]
            ) -> Trajectory:  # fmt: skip
    return Trajectory(metrics=metrics, **derived, **records)


def _prepare(key: Array | None) -> Array:
    return jax.random.PRNGKey(0) if key is None else key


def _is_noisy(sc: Scenario) -> bool:
    n = concrete(sc.noise)
    return True if n is None else bool(np.any(n > 0))


def simulate(
    sc: Scenario,
    controller: str = "anfc",
    gains: Any = None,
    dt: float = 1e-3,
    duration: float = 10.0,
    key: Array | None = None,
    *,
    integrator: str = "semi_implicit_euler",
    dtype: str = "float32",
    transient: float = 2.0,
    record: bool = True,
) -> Trajectory:
    """Run one scenario in closed loop and return its trajectory and metrics.

    Args:
      sc: the scenario (unbatched). controller: "anfc" or "ctm".
      gains: `Gains` for "anfc" (None: `Gains.working()`), `CtmGains` for "ctm" (None: default).
      dt: time step (s). duration: simulated time (s). key: PRNG key for sensor noise.
      integrator: "semi_implicit_euler" or "rk4". dtype: "float32" (default, fast) or "float64".
      transient: start of the metrics window (s). record: keep the time series (else only
        metrics; the Trajectory's series are then None).
    """
    if batch_size(sc) is not None:
        raise ValueError("simulate takes one scenario; use simulate_batch for a stack")
    gains, n_steps = _check_inputs(controller, gains, dt, duration, integrator, dtype, transient)
    metrics, records, derived = export_cache.cached_call(
        _run, (sc, gains, _prepare(key), dt, transient),
        dict(controller=controller, n_steps=n_steps, integrator=integrator, record=record,
             noisy=_is_noisy(sc), dtype=dtype),
    )  # fmt: skip
    if not record:
        return _metrics_only(metrics)
    return _finish(records, metrics, derived)


def simulate_batch(
    batch: Scenario,
    controller: str = "anfc",
    gains: Any = None,
    dt: float = 1e-3,
    duration: float = 10.0,
    key: Array | None = None,
    *,
    integrator: str = "semi_implicit_euler",
    dtype: str = "float32",
    transient: float = 2.0,
    record: bool = True,
) -> Trajectory:
    """Run a stack of scenarios (see `stack_scenarios`) in one compiled, natively batched loop.

    A single `key` is shared by every member (so the result equals a loop of `simulate` calls
    with that key); pass keys of shape (B, 2) (e.g. `jax.random.split(key, B)`) for independent
    noise. Other arguments as in `simulate`; every output has a leading batch axis.
    """
    if batch_size(batch) is None:
        raise ValueError("simulate_batch takes a stacked scenario; see stack_scenarios")
    gains, n_steps = _check_inputs(controller, gains, dt, duration, integrator, dtype, transient)
    metrics, records, derived = export_cache.cached_call(
        _run, (batch, gains, _prepare(key), dt, transient),
        dict(controller=controller, n_steps=n_steps, integrator=integrator, record=record,
             noisy=_is_noisy(batch), dtype=dtype),
    )  # fmt: skip
    if not record:
        return _metrics_only(metrics)
    return _finish(records, metrics, derived)


def _metrics_only(metrics: dict[str, Array]) -> Trajectory:
    fields = {f.name: None for f in dataclasses.fields(Trajectory) if f.name != "metrics"}
    return Trajectory(metrics=metrics, **fields)
