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
from jax.sharding import Mesh, PartitionSpec

from anfc_jax import actuators as _act
from anfc_jax import export_cache
from anfc_jax import sensors as _sens
from anfc_jax._pytree import cast_floats, concrete, pytree_dataclass
from anfc_jax.arm import (
    ArmParams,
    damped_mass,
    inverse_kinematics,
    jacobian_inverse_apply,
    joint_force_balance,
    joint_friction_slopes,
    kinematics,
    mass_entries,
    solve_mass,
    tip_position,
    tip_velocity,
)
from anfc_jax.batching import default_tile, shard_batch, tiled
from anfc_jax.controllers import CONTROLLERS, Command, Measurement, registry
from anfc_jax.controllers.base import SurfaceFrame
from anfc_jax.metrics import finalize_metrics, init_metrics, update_metrics
from anfc_jax.noise import sensor_noise
from anfc_jax.paths import reference, start_point
from anfc_jax.scenario import Scenario, batch_size
from anfc_jax.surface import (
    SurfaceContact,
    SurfaceParams,
    contact_tip_force,
    depth_and_normal,
    lift,
    normal_force,
    stribeck_friction,
    surface_contact,
    surface_height,
    tangents,
)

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
      at which the true surface gives f_d; on a non-flat surface the path point projected
      vertically onto the true surface, pressed in along its normal by f_d / k_e:
      `desired_point`), m; f_e, f_des (T,) true and desired normal force, N;
      tau (T, 3) joint torques, N m; x_meas (T, 3), f_meas (T,) what the sensors reported;
      f_s, f_s_hat (T, 2) true and estimated surface friction along x1, x2 (on a non-flat
      surface along the true and the nominal tangents t1, t2), N;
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
    """Kinematics, tip position (m) and velocity (m/s), normal force f_e (N, eq. 8) and surface
    friction f_s (N, eq. 9) at joint angles q (rad) and rates qd (rad/s).

    On the flat surface f_s = (f_s1, f_s2) along x1, x2; on any other `SurfaceParams.kind` it is
    a `anfc_jax.surface.SurfaceContact` (friction along the local tangents t1, t2, the normal
    and the penetration along it), whose [0], [1] are the friction along t1, t2."""
    kin = kinematics(arm, *q)
    x = tip_position(kin)
    v = tip_velocity(arm, kin, *qd)
    if surface.kind != "flat":  # issue 14: the true local normal and tangent plane
        return (kin, x, v, *surface_contact(surface, x, v))
    f_e = normal_force(surface, x[2], v[2])
    f_s = stribeck_friction(surface, v[0], v[1], f_e)
    return kin, x, v, f_e, f_s


def joint_acceleration(
    arm: ArmParams, surface: SurfaceParams, q: Vec3, qd: Vec3, tau: Vec3
) -> Vec3:
    """qdd (rad/s^2) of the arm on the surface under joint torques tau (N m), eqs (1), (8), (9)."""
    return _acceleration(arm, contact(arm, surface, q, qd), qd, tau)


def _acceleration(
    arm: ArmParams, con: tuple, qd: Vec3, tau: Vec3, implicit_dt: Array | None = None
) -> Vec3:
    """qdd; with `implicit_dt`, the joint friction is taken linearly implicitly over that step:
    (M + dt dD/dqd) qdd = rhs, so that qd + dt qdd is a backward-Euler step in the friction."""
    kin, _, _, f_e, f_s = con
    force = contact_tip_force(f_e, f_s) if isinstance(f_s, SurfaceContact) else (
        -f_s[0], -f_s[1], f_e)  # fmt: skip
    rhs = joint_force_balance(arm, kin, qd, tau, force)
    m = mass_entries(arm, kin)
    if implicit_dt is not None:
        m = damped_mass(m, implicit_dt, joint_friction_slopes(arm, *qd))
    return solve_mass(m, *rhs)


def _axpy(a: Array, x: Vec3, y: Vec3) -> Vec3:
    return tuple(yi + a * xi for xi, yi in zip(x, y, strict=True))


def integrate(
    integrator: str,
    arm: ArmParams,
    surface: SurfaceParams,
    state: PlantState,
    tau: Vec3,
    dt: Array,
    con: tuple | None = None,
) -> PlantState:
    """One step of the plant with torques held constant (zero-order hold); `con`, if given, is
    `contact(arm, surface, state.q, state.qd)`, already computed by the caller."""
    q, qd = state.q, state.qd

    def acc(q, qd, con=None, implicit_dt=None):
        con = contact(arm, surface, q, qd) if con is None else con
        return _acceleration(arm, con, qd, tau, implicit_dt)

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
    """At rest on the surface at the path's start (`paths.start_point`: (R, 0) on the circle),
    pressed in to the static penetration f_d / k_e (on a non-flat surface: at the true surface
    point above the start, pressed in along its normal)."""
    x1, x2 = start_point(sc)
    x0 = jnp.stack([x1, x2, -sc.force / sc.surface.stiffness])
    if sc.surface.kind != "flat":  # on the true surface above the start, along its normal
        p = (x1, x2, surface_height(sc.surface, x1, x2))
        _, n = depth_and_normal(sc.surface, p)
        depth = sc.force / sc.surface.stiffness
        x0 = jnp.stack([p[i] - depth * n[i] for i in range(3)])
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

    def prepare(self, gains: Any, dt: Array) -> None:
        return None

    def flat_init(self, model: ArmParams, gains: Any) -> Any:
        return self.ctrl.init(model, gains)

    def flat_step(self, state, meas, ref, gains, dt, model, pre=None, c=None):  # noqa: ANN001, ANN201
        return self.ctrl.step(state, meas, ref, gains, dt)

    def flat_weights(self, state: Any, n_w: int, n_t: int) -> tuple[Any, Any]:
        return getattr(state, "w", None), getattr(state, "theta", None)


def _fast(controller: str) -> Any:
    if controller in registry.names():
        return registry.get(controller).fast
    return _Generic(CONTROLLERS[controller])


def sense(
    sc: Scenario, plant: PlantState, con: tuple, key: Array, i: Array, noisy: bool
) -> tuple[Measurement, tuple]:
    """What the sensors report at step i, and the controller's kinematics of it.

    Joint angles with Gaussian noise of standard deviation noise * angle_noise_scale (rad) and
    the normal force with noise * force (N), `sensor_noise(key, i)`; joint rates exact.
    Without noise the controller's kinematics (kin, x, xdot) are the plant's `con`.
    """
    kin, x, v, f_e, _ = con
    if not noisy:
        return Measurement(q=plant.q, qd=plant.qd, f_e=f_e), (kin, x, v)
    n = sensor_noise(key, i, jnp.asarray(f_e).dtype)
    q_meas = tuple(plant.q[j] + sc.noise * sc.angle_noise_scale * n[j] for j in range(3))
    f_meas = f_e + sc.noise * sc.force * n[3]
    kin_m = kinematics(sc.arm, *q_meas)
    pre = (kin_m, tip_position(kin_m), tip_velocity(sc.arm, kin_m, *plant.qd))
    return Measurement(q=q_meas, qd=plant.qd, f_e=f_meas), pre


def _world(sc: Scenario, impl: Any, gains: Any, dt: Array, key: Array, noisy: bool,
           record: bool, bshape: tuple, dtype: Any) -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """The closed loop's sensor-to-torque path with the scenario's ``sensors`` and
    ``actuators`` (issue 14): `(world_step, world0)`, where `world_step(w, cstate, plant,
    con, ref, i)` returns (command, new controller state, applied torque, measurement,
    (kin, x, xdot) of it, new w) and `world0` is the initial carry of that path (its filters
    and delay lines are filled with the first reading at step 0).

    Per physics step: the force low-pass and the delay lines (`sensors.physics_read`); every
    `control_period_steps` steps (`lax.cond`, else the held command and state): encoders,
    bias, noise (as in `sense`), the rate estimator and the controller at dt_c = period * dt;
    then the drive and motor (`actuators.actuate`) at every step."""
    sm, am = sc.sensors, sc.actuators
    period = am.control_period_steps
    dt_c = dt * period
    prepared = impl.prepare(gains, dt_c)
    z = jnp.zeros(bshape, dtype)
    z3 = (z, z, z)
    exact_pre = (sm.rate_estimator == "true" and not sm.delay_steps
                 and "encoders" not in sm.active and not noisy)  # fmt: skip
    w0: dict[str, Any] = {
        "sens": _sens.init_state(sm, z3, z3, z),
        "est": _sens.rate_init(sm, z3),
        "act": _act.init_state(am, z3),
    }
    if period > 1:  # the held command (and what the record shows of its measurement)
        w0["cmd"] = Command(tau=z3, s=z3, k_hat=z, f_s_hat=(z, z))
        w0["rec"] = (z3, z) if record else ()

    def first(i, fresh, state):  # step 0 fills a state with its first value
        return jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), fresh, state)

    def world_step(w, cstate, plant, con, ref, i):  # noqa: ANN001, ANN202
        kin, _, v, f_e, _ = con
        sens = first(i, _sens.init_state(sm, plant.q, plant.qd, f_e), w["sens"])
        (q_r, qd_r, f_r), sens = _sens.physics_read(sm, sens, plant.q, plant.qd, f_e, dt)

        def control(cstate, est):
            q_m, f_m = _sens.digitize(sm, q_r, f_r)
            if noisy:  # the Gaussian noise of `sense`, added last
                n = sensor_noise(key, i, dtype)
                q_m = tuple(q_m[j] + sc.noise * sc.angle_noise_scale * n[j] for j in range(3))
                f_m = f_m + sc.noise * sc.force * n[3]
            est = first(i, _sens.rate_init(sm, q_m), est)
            qd_m, est = _sens.rate_step(sm, est, q_m, qd_r, dt_c)
            if exact_pre:
                pre = (kin, con[1], v)
            else:
                kin_m = kinematics(sc.arm, *q_m)
                pre = (kin_m, tip_position(kin_m), tip_velocity(sc.arm, kin_m, *qd_m))
            meas = Measurement(q=q_m, qd=qd_m, f_e=f_m)
            cmd, cstate = impl.flat_step(cstate, meas, ref, gains, dt_c, sc.arm, pre, prepared)
            return cmd, cstate, est, ((pre[1], f_m) if record else ())

        if period == 1:
            cmd, cstate_new, est, rec = control(cstate, w["est"])
        else:

            def hold(cstate, est):
                return w["cmd"], cstate, est, w["rec"]

            cmd, cstate_new, est, rec = jax.lax.cond(i % period == 0, control, hold, cstate,
                                                     w["est"])  # fmt: skip
        act = first(i, _act.init_state(am, _act.saturate(am, cmd.tau)), w["act"])
        tau, act = _act.actuate(am, act, cmd.tau, dt)
        new = {"sens": sens, "est": est, "act": act}
        if period > 1:
            new["cmd"], new["rec"] = cmd, rec
        meas_r = Measurement(q=None, qd=None, f_e=rec[1] if record else None)
        pre_r = (None, rec[0] if record else None, None)
        return cmd, cstate_new, tau, meas_r, pre_r, new

    return world_step, w0


def runaway_check(tau: Vec3, qd: Vec3, x3: Array) -> tuple[Array, Array]:
    """(ok, max |tau|): False once the torque, a joint rate or the penetration runs away
    (`RUNAWAY`). NaN fails every comparison, and the bounds on the torque and the joint rates
    imply that every new plant and built-in controller state value is finite, so those state
    leaves need not be scanned one by one."""
    tau_max = functools.reduce(jnp.maximum, [jnp.abs(a) for a in tau])
    rate = functools.reduce(jnp.maximum, [jnp.abs(a) for a in qd])
    ok = (
        (rate < RUNAWAY["joint_rate"])
        & (-x3 < RUNAWAY["penetration"])
        & (tau_max < RUNAWAY["torque"])
    )
    return ok, tau_max


def _loss_step(extra: tuple, counted: Array, pos_sq: Array, force_err: Array, tau: Vec3,
               x3: Array, stiffness: Array) -> tuple:  # fmt: skip
    """Add one step to the `LOSS_TERMS` sums; `where`, not a product, so that a diverged step's
    non-finite values never reach them. The gap k_e max(0, x3) is a smooth stand-in for contact
    loss (the normal force is exactly 0 off the surface)."""
    tau_sq = tau[0] ** 2 + tau[1] ** 2 + tau[2] ** 2
    gap = stiffness * jnp.maximum(x3, 0.0)
    terms = (pos_sq, force_err * force_err, tau_sq, gap * gap)
    return tuple(e + jnp.where(counted, v, 0.0) for e, v in zip(extra, terms, strict=True))


# ------------------------------------------------------- issue 14: surfaces and their frame


def desired_point(surface: SurfaceParams, ref: Any) -> Vec3:
    """The recorded `x_des` (m): the path point projected vertically onto the true surface and
    pressed in along its normal to the depth f_d / k_e at which the surface gives f_d (on the
    flat surface (x_d1, x_d2, -f_d / k_e))."""
    if surface.kind == "flat":
        return ref.x_d[0], ref.x_d[1], -ref.f_d / surface.stiffness
    p = (ref.x_d[0], ref.x_d[1], surface_height(surface, ref.x_d[0], ref.x_d[1]))
    _, n = depth_and_normal(surface, p)
    depth = ref.f_d / surface.stiffness
    return tuple(p[i] - depth * n[i] for i in range(3))


def _tangential_error_sq(surface: SurfaceParams, con: tuple, ref: Any) -> Array:
    """|e - (e.n) n|^2 (m^2) for e = `desired_point` - x and n the true normal at the tip: the
    position error in the tangent plane (on the flat surface, the x1-x2 distance)."""
    x, n = con[1], con[4].normal
    e = tuple(d - xi for d, xi in zip(desired_point(surface, ref), x, strict=True))
    e_n = e[0] * n[0] + e[1] * n[1] + e[2] * n[2]
    return e[0] ** 2 + e[1] ** 2 + e[2] ** 2 - e_n * e_n


def _height(con: tuple) -> Array:
    """The tip's height above the true surface (m): x3 on the flat one, -penetration else."""
    return -con[4].depth if isinstance(con[4], SurfaceContact) else con[1][2]


def surface_frame(nominal: SurfaceParams, x: Vec3, ref: Any) -> SurfaceFrame:
    """The controller's nominal `SurfaceFrame` at the measured tip x (m): the normal, tangents
    and penetration there, and the path point lifted onto the nominal surface."""
    depth, n = depth_and_normal(nominal, x)
    t1, t2 = tangents(n)
    x_d, xd_d, xdd_d = lift(nominal, ref.x_d, ref.xd_d, ref.xdd_d)
    return SurfaceFrame(normal=n, t1=t1, t2=t2, depth=depth, x_d=x_d, xd_d=xd_d, xdd_d=xdd_d)


class _Framed:
    """A fast path (see `_fast`) whose step is given the nominal `SurfaceFrame` at the measured
    tip in `Reference.frame` (a non-flat surface; the controller supports frames)."""

    def __init__(self, impl: Any, nominal: SurfaceParams) -> None:
        self.impl, self.nominal = impl, nominal

    def prepare(self, gains: Any, dt: Array) -> Any:
        return self.impl.prepare(gains, dt)

    def flat_init(self, model: ArmParams, gains: Any) -> Any:
        return self.impl.flat_init(model, gains)

    def flat_weights(self, state: Any, n_w: int, n_t: int) -> tuple[Any, Any]:
        return self.impl.flat_weights(state, n_w, n_t)

    def flat_step(self, state, meas, ref, gains, dt, model, pre=None, c=None):  # noqa: ANN001, ANN201
        if pre is None:
            kin = kinematics(model, *meas.q)
            pre = (kin, tip_position(kin), tip_velocity(model, kin, *meas.qd))
        ref = ref._replace(frame=surface_frame(self.nominal, pre[1], ref))
        return self.impl.flat_step(state, meas, ref, gains, dt, model, pre, c)


def _check_surface_frame(controller: str, surface: SurfaceParams) -> None:
    """A non-flat surface needs a controller that works in the surface frame (before tracing)."""
    if surface.kind == "flat":
        return
    names = registry.names()
    if controller not in names or not registry.get(controller).supports_surface_frame:
        ok = [n for n in names if registry.get(n).supports_surface_frame]
        raise ValueError(
            f"controller {controller!r} does not support a non-flat surface (surface.kind = "
            f"{surface.kind!r}): allowed kind 'flat', or a controller with a surface frame: "
            f"{', '.join(ok)}"
        )


def _record_step(impl: Any, cstate: Any, cmd: Any, con: tuple, pre: tuple, meas: Measurement,
                 ref: Any, arm_t: ArmParams, surf_t: SurfaceParams, alive: Array,
                 bshape: tuple, n_w: int, n_t: int) -> dict[str, Array]:  # fmt: skip
    """One step of the recorded series (see `Trajectory`); NaN from a divergence on."""
    kin, x, _, f_e, f_s = con
    dtype = jnp.asarray(f_e).dtype

    def live(a):
        return jnp.where(alive.reshape(bshape + (1,) * (jnp.ndim(a) - len(bshape))), a, jnp.nan)

    def stack(xs):
        return jnp.stack(xs, axis=-1)

    w, theta = impl.flat_weights(cstate, n_w, n_t)
    s_cart = (cmd.s[0], cmd.s[1], -cmd.s[2])
    if isinstance(f_s, SurfaceContact):  # issue 14: s along the true tangents and normal
        s_cart = tuple(cmd.s[0] * f_s.t1[i] + cmd.s[1] * f_s.t2[i] - cmd.s[2] * f_s.normal[i]
                       for i in range(3))  # fmt: skip
    return {
        "x": live(stack(x)),
        "x_des": stack(desired_point(surf_t, ref)),
        "f_des": jnp.broadcast_to(ref.f_d, jnp.shape(f_e)),
        "f_e": live(f_e),
        "tau": live(stack(cmd.tau)),
        "x_meas": live(stack(pre[1])),
        "f_meas": live(meas.f_e),
        "f_s": live(stack(f_s[:2])),
        "f_s_hat": live(stack(cmd.f_s_hat)),
        "k_hat": live(cmd.k_hat),
        "stiffness": surf_t.stiffness,
        "s": live(stack(cmd.s)),
        "w": live(jnp.zeros(bshape + (3, n_w), dtype) if w is None else w),
        "theta": live(jnp.zeros(bshape + (2, n_t), dtype) if theta is None else theta),
        "V_s": live(cartesian_energy(arm_t, kin, s_cart)),
    }


def _scan_steps(step: Any, carry0: Any, n_steps: int, remat: str, segment_steps: int,
                truncate: bool) -> tuple[Any, Any]:  # fmt: skip
    """`lax.scan` of `step` over n_steps, flat or in (checkpointed, truncated) segments."""
    if remat == "step":
        step = jax.checkpoint(step)
    if not ((remat == "segment" or truncate) and n_steps > segment_steps):
        return jax.lax.scan(step, carry0, jnp.arange(n_steps))

    def segment(carry, start, length):
        if truncate:  # truncated backpropagation: the plant and controller state cut
            plant, cstate, acc, extra, *world = carry  # world: sensor/actuator state, if any
            carry = (jax.lax.stop_gradient(plant), jax.lax.stop_gradient(cstate), acc, extra,
                     *jax.lax.stop_gradient(world))  # fmt: skip
        return jax.lax.scan(step, carry, start + jnp.arange(length))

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
            records = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), records, rest)
    return carry, records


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
    tile: int | None = None,
) -> tuple[dict[str, Array], dict[str, Array] | None]:
    """The closed loop over n_steps (pure; jit/vmap/grad it). Returns (metrics, records).

    Each step: `sense`, the controller's scalar fast path (`controllers.anfc.flat_step`, the
    same as its `step`), `integrate`, `runaway_check` (the state is frozen from a divergence
    on), the in-scan metrics and, optionally, the loss terms and the recorded series.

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
    `tile` (a stacked batch of more members only) runs the batch as a sequence of tiles of that
    many members (`lax.map`), each through the whole horizon, so that one tile's per-step
    intermediates stay in a CPU core's cache (`default_tile`); the results are the same.
    """
    if tile is not None and batch_size(sc) is not None and batch_size(sc) > tile:
        return tiled(functools.partial(
            rollout, controller=controller, n_steps=n_steps, integrator=integrator,
            record=record, noisy=noisy, remat=remat, segment_steps=segment_steps,
            loss_terms=loss_terms, truncate=truncate,
        ), int(tile), sc, gains, key, dt, transient)  # fmt: skip
    if remat not in REMATS:
        raise ValueError(f"remat {remat!r} is unknown: allowed {', '.join(REMATS)}")
    if int(segment_steps) < 1:
        raise ValueError(f"segment_steps = {segment_steps} is out of range: allowed >= 1")
    impl = _fast(controller)
    _check_surface_frame(controller, sc.surface)
    generic = isinstance(impl, _Generic)
    bshape = () if batch_size(sc) is None else (batch_size(sc),)
    if bshape and generic:
        fn = functools.partial(
            rollout, controller=controller, n_steps=n_steps, integrator=integrator,
            record=record, noisy=noisy, remat=remat, segment_steps=segment_steps,
            loss_terms=loss_terms, truncate=truncate,
        )  # fmt: skip
        key_axis = 0 if jnp.ndim(key) == 2 else None
        return jax.vmap(fn, in_axes=(0, None, key_axis, None, None))(sc, gains, key, dt, transient)
    n_w = int(np.shape(getattr(gains, "w0", np.zeros((3, 9))))[-1])
    n_t = int(np.shape(getattr(gains, "theta0", np.zeros((2, 7))))[-1])
    if bshape:
        sc = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1) if a.ndim > 1 else a, sc)
    dtype = jnp.asarray(sc.radius).dtype
    if sc.surface.kind != "flat":  # issue 14: the controller works in its nominal surface frame
        impl = _Framed(impl, sc.nominal_surface())

    def batched(tree: Any) -> Any:  # per-scenario scalars -> (B,); unbatched: as they are
        if not bshape:
            return tree
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, bshape), tree)

    extra0 = batched((jnp.zeros((), dtype),) * len(LOSS_TERMS)) if loss_terms else ()
    carry0 = (batched(initial_state(sc)), batched(impl.flat_init(sc.arm, gains)),
              batched(init_metrics(dtype)), extra0)  # fmt: skip

    prepared = impl.prepare(gains, dt)  # gain-derived constants, once, outside the loop
    if not (sc.sensors.ideal and sc.actuators.ideal):  # issue 14: real sensors and actuators
        world_step, world0 = _world(sc, impl, gains, dt, key, noisy, record, bshape, dtype)
        carry0 = (*carry0, world0)

    def step(carry, i):
        plant, cstate, acc, extra, *world = carry
        t = i.astype(dtype) * dt
        arm_t, surf_t = sc.plant_at(t)
        con = contact(arm_t, surf_t, plant.q, plant.qd)
        x, f_e = con[1], con[3]
        if not world:
            meas, pre = sense(sc, plant, con, key, i, noisy)
        ref = reference(sc, t)  # the circle's `circle_reference` by default (anfc_jax.paths)
        if world:  # the torque the plant receives, `tau`, may differ from the command
            cmd, cstate_new, tau, meas, pre, world_new = world_step(world[0], cstate, plant,
                                                                    con, ref, i)  # fmt: skip
        else:
            cmd, cstate_new = impl.flat_step(cstate, meas, ref, gains, dt, sc.arm, pre, prepared)
            tau = cmd.tau
        plant_new = integrate(integrator, arm_t, surf_t, plant, tau, dt, con)

        ok, tau_max = runaway_check(cmd.tau, plant_new.qd, _height(con))
        if world:  # the runaway check on the command, the peak torque on what is applied
            tau_max = functools.reduce(jnp.maximum, [jnp.abs(a) for a in tau])
            cmd = cmd._replace(tau=tau)
        if generic:  # a user's controller state may go non-finite on its own
            leaves = jax.tree_util.tree_leaves((plant_new, cstate_new))
            ok = ok & functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a)) for a in leaves])
        keep = ok & acc.alive  # freeze the state from the divergence on
        plant_next = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), plant_new, plant)
        cstate_next = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), cstate_new, cstate)
        if world:
            world = [jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), world_new,
                                            world[0])]  # fmt: skip

        if isinstance(con[4], SurfaceContact):  # issue 14: tangential, to the true surface
            pos_sq = _tangential_error_sq(surf_t, con, ref)
        else:
            pos_sq = (x[0] - ref.x_d[0]) ** 2 + (x[1] - ref.x_d[1]) ** 2
        force_err = f_e - ref.f_d
        if loss_terms:  # the loss terms carry the gradient, the metrics none
            pos_sq_m, force_err_m = jax.lax.stop_gradient((pos_sq, force_err))
        else:
            pos_sq_m, force_err_m = pos_sq, force_err
        acc_new = update_metrics(acc, t, transient, jnp.sqrt(pos_sq_m), force_err_m, f_e > 0,
                                 tau_max, ok)  # fmt: skip
        if loss_terms:
            counted = acc_new.alive & (t >= transient)  # the metrics' window
            extra = _loss_step(extra, counted, pos_sq, force_err, cmd.tau, _height(con),
                               surf_t.stiffness)  # fmt: skip
        out = None
        if record:
            out = _record_step(impl, cstate, cmd, con, pre, meas, ref, arm_t, surf_t,
                               acc_new.alive, bshape, n_w, n_t)  # fmt: skip
        return (plant_next, cstate_next, acc_new, extra, *world), out

    carry, records = _scan_steps(step, carry0, n_steps, remat, segment_steps, truncate)
    acc, extra = carry[2], carry[3]
    if bshape and records is not None:  # (T, B, ...) -> (B, T, ...)
        records = jax.tree_util.tree_map(lambda r: jnp.moveaxis(r, 0, 1), records)
    metrics = finalize_metrics(acc)
    n_window = jnp.maximum(acc.n_window, 1.0)
    for name, total in zip(LOSS_TERMS if loss_terms else (), extra, strict=True):
        metrics[name] = total / n_window
    return metrics, records


def rollout_sharded(
    sc: Scenario, gains: Any, key: Array, dt: Array, transient: Array, **statics: Any
) -> tuple[dict[str, Array], dict[str, Array] | None]:
    """`rollout` of a stacked batch spread over every local device: each device runs its
    contiguous slice of the members (`shard_map`; no communication). The batch size must be a
    multiple of the device count (`shard_batch` pads it). One device: `rollout` itself."""
    devices = jax.local_devices()
    if len(devices) < 2:
        return rollout(sc, gains, key, dt, transient, **statics)
    mesh = Mesh(np.array(devices), ("batch",))
    rows, rep = PartitionSpec("batch"), PartitionSpec()

    def local(sc, gains, key, dt, transient):
        return rollout(sc, gains, key, dt, transient, **statics)

    key_spec = rows if jnp.ndim(key) == 2 else rep
    fn = jax.shard_map(local, mesh=mesh, in_specs=(rows, rep, key_spec, rep, rep),
                       out_specs=rows, check_vma=False)  # fmt: skip
    return fn(sc, gains, key, dt, transient)


# ------------------------------------------------------------------------ public entry


def default_transient(duration: float) -> float:
    """The default start of the metrics window (s): min(2 s, duration / 5), so that the paper's
    10 s runs skip its 2 s ramp-in and a shorter run still has a window."""
    return min(2.0, 0.2 * float(duration))


def _check_inputs(
    controller: str,
    gains: Any,
    dt: float,
    duration: float,
    integrator: str,
    dtype: str,
    transient: float,
) -> tuple[Any, int, float]:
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
    if transient is None:
        transient = default_transient(float(dur_c))
    tr_c = concrete(transient)
    if tr_c is None or tr_c.ndim or not (0 <= tr_c < dur_c):
        raise ValueError(f"transient = {transient} is out of range: allowed [0, duration) s")
    if controller in registry.names():  # else a user's `Controller` in CONTROLLERS
        gains = registry.check_gains(controller, gains)
    return gains, int(math.floor(float(dur_c) / float(dt_c) + 1e-9)), float(tr_c)


@functools.partial(
    jax.jit, static_argnames=("controller", "n_steps", "integrator", "record", "noisy", "dtype")
)
def _run(sc, gains, key, dt, transient, *, controller, n_steps, integrator, record, noisy, dtype):
    # cast inside the jit: eager casts would each compile a tiny computation on first use
    dt_ = jnp.float64 if dtype == "float64" else jnp.float32
    sc, gains = cast_floats(sc, dt_), cast_floats(gains, dt_)
    dt, transient = jnp.asarray(dt, dt_), jnp.asarray(transient, dt_)
    run = rollout_sharded if batch_size(sc) is not None else rollout
    metrics, records = run(
        sc, gains, key, dt, transient, controller=controller, n_steps=n_steps,
        integrator=integrator, record=record, noisy=noisy, tile=default_tile(),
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
    return {
        "t": jnp.arange(n_steps, dtype=dtype) * dt,
        "V_s_dot": jnp.gradient(V, dt, axis=-1),
        "sKs": sKs,
    }


def _finish(records: dict[str, Array], metrics: dict[str, Array], derived: dict[str, Array]
            ) -> Trajectory:  # fmt: skip
    return Trajectory(metrics=metrics, **derived, **records)


def _prepare(key: Any, sc: Scenario, n_steps: int, n_members: int | None = None) -> Array:
    from anfc_jax.keys import prepare_run  # the accepted key forms, the horizon checks

    return prepare_run(sc, key, n_steps, n_members)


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
    transient: float | None = None,
    record: bool = True,
) -> Trajectory:
    """Run one scenario in closed loop and return its trajectory and metrics.

    Args:
      sc: the scenario (unbatched). controller: a registered name (`controllers.registry`:
        "anfc", "ctm", ...).
      gains: that controller's gains (None: its default preset, `Gains.working()` for "anfc").
      dt: time step (s). duration: simulated time (s). key: PRNG key for sensor noise.
      integrator: "semi_implicit_euler" or "rk4". dtype: "float32" (default, fast) or "float64".
      transient: start of the metrics window (s); None: `default_transient(duration)`, the
        paper's 2 s for runs of 10 s and longer, a fifth of shorter runs.
      record: keep the time series (else only metrics; the Trajectory's series are then None).
    """
    if batch_size(sc) is not None:
        raise ValueError("simulate takes one scenario; use simulate_batch for a stack")
    gains, n_steps, transient = _check_inputs(controller, gains, dt, duration, integrator, dtype,
                                              transient)  # fmt: skip
    metrics, records, derived = export_cache.cached_call(
        _run, (sc, gains, _prepare(key, sc, n_steps), dt, transient),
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
    transient: float | None = None,
    record: bool = True,
) -> Trajectory:
    """Run a stack of scenarios (see `stack_scenarios`) in one compiled, natively batched loop.

    A single `key` is shared by every member (so the result equals a loop of `simulate` calls
    with that key); pass keys of shape (B, 2) (e.g. `jax.random.split(key, B)`) for independent
    noise. Other arguments as in `simulate`; every output has a leading batch axis.
    """
    if batch_size(batch) is None:
        raise ValueError("simulate_batch takes a stacked scenario; see stack_scenarios")
    gains, n_steps, transient = _check_inputs(controller, gains, dt, duration, integrator, dtype,
                                              transient)  # fmt: skip
    n = batch_size(batch)
    key = _prepare(key, batch, n_steps, n)
    if jnp.ndim(key) == 2 and jnp.shape(key)[0] != n:  # (n members)
        raise ValueError(
            f"key has shape {jnp.shape(key)}: allowed (2,) or ({n}, 2), one per member"
        )
    if jnp.ndim(key) == 2:  # keys travel with their members
        batch, key = shard_batch((batch, key))
    else:
        batch = shard_batch(batch)
    metrics, records, derived = export_cache.cached_call(
        _run, (batch, gains, key, dt, transient),
        dict(controller=controller, n_steps=n_steps, integrator=integrator, record=record,
             noisy=_is_noisy(batch), dtype=dtype),
    )  # fmt: skip
    metrics = {k: v[:n] for k, v in metrics.items()}  # the padding (see shard_batch) goes
    if not record:
        return _metrics_only(metrics)
    records = {k: v[:n] for k, v in records.items()}
    derived = {k: v if k == "t" else v[:n] for k, v in derived.items()}
    return _finish(records, metrics, derived)


def _metrics_only(metrics: dict[str, Array]) -> Trajectory:
    fields = {f.name: None for f in dataclasses.fields(Trajectory) if f.name != "metrics"}
    return Trajectory(metrics=metrics, **fields)
