"""An independent NumPy implementation of the closed loop, vectorised over the batch.

Written from the paper (eqs 3-14, 24-30, 46, 58) and `../shared/paper/NOTES.md`, following the
conventions that `anfc_jax` documents (signs, the guarded stiffness estimate, the smooth signs, the
membership clipping, the circle reference, the divergence rule and the metrics), but calling none
of its functions: it is the cross-check of `tests/test_numpy_reference.py` and the side-by-side
baseline of `anfc bench`.

It is the loop a competent NumPy user writes: one Python iteration per time step, every quantity an
array with the batch as its last axis (scalars as (B,), the Jacobian as (3, 3, B), the rule weights
as (3, 9, B)), the mass matrix solved in closed form through its block structure (M12 = M13 = 0).

Parameters come in as plain dicts of arrays (`scenario_arrays`, `anfc_gains_arrays`,
`ctm_gains_arrays` read them off the `anfc_jax` dataclasses, field by field, without calling any
of their methods).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

RUNAWAY = {"joint_rate": 200.0, "penetration": 0.2, "torque": 1.0e5}
METRIC_NAMES = (
    "rms_position_error",
    "max_position_error",
    "rms_force_error",
    "max_force_error",
    "contact_loss_fraction",
    "peak_torque",
    "diverged",
    "divergence_time",
)


# ------------------------------------------------------------------------- parameters


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def scenario_arrays(scenarios: list[Any], dtype: Any = np.float64) -> dict[str, np.ndarray]:
    """Scenario parameters as a dict of (B,) arrays ((B, 3) for the joint friction vectors)."""
    rows: list[dict[str, np.ndarray]] = []
    for sc in scenarios:
        d = {k: v for k, v in _fields(sc).items() if k not in ("arm", "surface")}
        d.update({f"arm_{k}": v for k, v in _fields(sc.arm).items()})
        d.update({f"surf_{k}": v for k, v in _fields(sc.surface).items()})
        rows.append({k: np.asarray(v, dtype=np.float64) for k, v in d.items()})
    return {k: np.stack([r[k] for r in rows]).astype(dtype) for k in rows[0]}


def anfc_gains_arrays(gains: Any, dtype: Any = np.float64) -> dict[str, np.ndarray]:
    """ANFC gains as arrays: K, Lambda, Gamma, Q, boundary_layer, leak_w (3,); Phi, leak_theta
    (2,); w0 (3, 9); theta0 (2, 7); the membership sets and the estimator settings."""
    d = {k: v for k, v in _fields(gains).items() if k not in ("memberships", "estimator")}
    d.update({f"mf_{k}": v for k, v in _fields(gains.memberships).items()})
    d.update({f"est_{k}": v for k, v in _fields(gains.estimator).items()})
    out = {k: np.asarray(v, dtype=np.float64).astype(dtype) for k, v in d.items()}
    for k in ("K", "Lambda", "Gamma", "Q", "boundary_layer", "leak_w"):
        out[k] = np.broadcast_to(out[k], (3,)).copy()
    for k in ("Phi", "leak_theta"):
        out[k] = np.broadcast_to(out[k], (2,)).copy()
    return out


def ctm_gains_arrays(gains: Any, dtype: Any = np.float64) -> dict[str, np.ndarray]:
    """Computed-torque gains: Kp, Kd (3,) and k_nominal."""
    return {k: np.asarray(v, dtype=np.float64).astype(dtype) for k, v in _fields(gains).items()}


# ---------------------------------------------------------------------------- the arm
#
# Layout: the batch is the last axis everywhere (q is (3, B), J is (3, 3, B), the weights are
# (3, 9, B)), so that every NumPy call works on contiguous rows of B numbers and the small sums
# (J q, w . eta) are additions of rows.


def _kin(p: dict[str, np.ndarray], q: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. (3) terms for joint angles q (3, B): trig, rho (horizontal reach), tip position."""
    c, s = np.cos(q), np.sin(q)
    q23 = q[1] + q[2]
    c23, s23 = np.cos(q23), np.sin(q23)
    rho = p["arm_l2"] * c[1] + p["arm_l3"] * c23
    z = p["arm_l2"] * s[1] + p["arm_l3"] * s23
    x = np.stack([rho * c[0], rho * s[0], z])
    return {"c": c, "s": s, "c23": c23, "s23": s23, "rho": rho, "z": z, "x": x}


def _jacobian(p: dict[str, np.ndarray], k: dict[str, np.ndarray]) -> np.ndarray:
    """Eq. (4): J = dx/dq, (3, 3, B)."""
    c1, s1 = k["c"][0], k["s"][0]
    rho, z, l3 = k["rho"], k["z"], p["arm_l3"]
    J = np.empty((3, 3) + rho.shape, rho.dtype)
    J[0, 0], J[0, 1], J[0, 2] = -rho * s1, -z * c1, -l3 * k["s23"] * c1
    J[1, 0], J[1, 1], J[1, 2] = rho * c1, -z * s1, -l3 * k["s23"] * s1
    J[2, 0], J[2, 1], J[2, 2] = 0.0, rho, l3 * k["c23"]
    return J


def _dynamics_terms(p: dict[str, np.ndarray], k: dict[str, np.ndarray], qd: np.ndarray):
    """Eq. (7) with the corrected M11 and the Christoffel C of NOTES.md: M entries, C qd + G + D."""
    m1, m2, m3 = p["arm_m1"], p["arm_m2"], p["arm_m3"]
    l1, l2, l3 = p["arm_l1"], p["arm_l2"], p["arm_l3"]
    a = (m3 + m2 / 3.0) * l2**2
    b = m3 * l2 * l3
    d = m3 * l3**2 / 3.0
    c2, s2, c3, s3 = k["c"][1], k["s"][1], k["c"][2], k["s"][2]
    c23, s23 = k["c23"], k["s23"]
    m11 = 2.0 / 3.0 * m1 * l1**2 + p["arm_waist_inertia"] + a * c2**2 + b * c2 * c23 + d * c23**2
    m22 = a + b * c3 + d
    m23 = 0.5 * b * c3 + d
    m33 = d
    # C qd: A2 = -[a sin 2q2 + b sin(2q2 + q3) + d sin(2q2 + 2q3)], A3 = -[b c2 s23 + d sin 2q23]
    sin_2q2 = 2.0 * s2 * c2
    sin_2q23 = 2.0 * s23 * c23
    sin_2q2q3 = s2 * c23 + c2 * s23
    A2 = -(a * sin_2q2 + b * sin_2q2q3 + d * sin_2q23)
    A3 = -(b * c2 * s23 + d * sin_2q23)
    qd1, qd2, qd3 = qd
    cq = np.stack(
        [
            qd1 * (A2 * qd2 + A3 * qd3),
            -0.5 * A2 * qd1**2 - b * s3 * (qd2 * qd3 + 0.5 * qd3**2),
            -0.5 * A3 * qd1**2 + 0.5 * b * s3 * qd2**2,
        ]
    )
    g = p["arm_g"]
    gq = np.stack(
        [
            np.zeros_like(c2),
            g * (m3 * (0.5 * l3 * c23 + l2 * c2) + 0.5 * m2 * l2 * c2),
            g * 0.5 * m3 * l3 * c23,
        ]
    )
    dq = p["arm_joint_viscous"] * qd + p["arm_joint_coulomb"] * np.tanh(qd / p["arm_coulomb_width"])
    return (m11, m22, m23, m33), cq + gq + dq


def _solve_mass(m: tuple, r: np.ndarray) -> np.ndarray:
    """M^{-1} r with M = [[m11, 0, 0], [0, m22, m23], [0, m23, m33]]."""
    m11, m22, m23, m33 = m
    det = m22 * m33 - m23**2
    return np.stack([r[0] / m11, (m33 * r[1] - m23 * r[2]) / det, (m22 * r[2] - m23 * r[1]) / det])


def _plant_at(p: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
    """Parameters in force at time t: each factor applies from change_time on."""
    after = t >= p["change_time"]
    fm = np.where(after, p["mass_factor"], 1.0)
    fj = np.where(after, p["joint_friction_factor"], 1.0)
    fs = np.where(after, p["surface_friction_factor"], 1.0)
    q = dict(p)
    for name in ("arm_m1", "arm_m2", "arm_m3", "arm_waist_inertia"):
        q[name] = p[name] * fm
    q["arm_joint_viscous"] = p["arm_joint_viscous"] * fj
    q["arm_joint_coulomb"] = p["arm_joint_coulomb"] * fj
    q["surf_stiffness"] = p["surf_stiffness"] * np.where(after, p["stiffness_factor"], 1.0)
    for name in ("surf_g0", "surf_g1", "surf_g2"):
        q[name] = p[name] * fs
    return q


def _surface_forces(p: dict[str, np.ndarray], x: np.ndarray, v: np.ndarray):
    """Eqs (8)-(9): f_e = max(0, k_e delta - b_e xdot3) in contact; Stribeck friction (2, B)."""
    spring = p["surf_stiffness"] * (-x[2]) - p["surf_damping"] * v[2]
    f_e = np.where(x[2] < 0.0, np.maximum(spring, 0.0), 0.0)
    v2 = v[0] ** 2 + v[1] ** 2
    speed = np.sqrt(v2 + 1e-30)
    direction = v[:2] / np.sqrt(v2 + p["surf_velocity_width"] ** 2)
    coef = (
        p["surf_g0"]
        + p["surf_g1"] * np.exp(-p["surf_b1"] * speed)
        + p["surf_g2"] * (1.0 - np.exp(-p["surf_b2"] * speed))
    )
    return f_e, coef * np.abs(f_e) * direction


def _kin_jac_vel(p, q, qd):
    k = _kin(p, q)
    J = _jacobian(p, k)
    return k, J, _matvec(J, qd)


def _matvec(J: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (J * v[None]).sum(axis=1)


def _matvec_t(J: np.ndarray, f: np.ndarray) -> np.ndarray:
    return (J * f[:, None]).sum(axis=0)


def _acceleration(p, q, qd, tau, pre=None, implicit_dt=None):
    """qdd of the arm on the surface (eq. 1 in joint space): M qdd = tau + J^T f_tip - C qd - G - D.

    pre: (kinematics, J, xdot) at (q, qd) if already known. implicit_dt: solve with
    M + dt dD/dqd instead of M (joint friction linearly implicit over the step)."""
    k, J, v = pre if pre is not None else _kin_jac_vel(p, q, qd)
    f_e, f_s = _surface_forces(p, k["x"], v)
    f_tip = np.stack([-f_s[0], -f_s[1], f_e])
    m, bias = _dynamics_terms(p, k, qd)
    if implicit_dt is not None:
        th = np.tanh(qd / p["arm_coulomb_width"])
        slope = (
            p["arm_joint_viscous"] + p["arm_joint_coulomb"] * (1 - th**2) / p["arm_coulomb_width"]
        )
        m = (
            m[0] + implicit_dt * slope[0],
            m[1] + implicit_dt * slope[1],
            m[2],
            m[3] + implicit_dt * slope[2],
        )
    return _solve_mass(m, tau + _matvec_t(J, f_tip) - bias)


# ---------------------------------------------------------------------- reference path


def _reference(p: dict[str, np.ndarray], t: float):
    """Circle of radius R at the ramped angular speed (smoothstep over ramp_time)."""
    R, w_max = p["radius"], p["angular_speed"]
    T = np.maximum(p["ramp_time"], 1e-9)
    u = np.clip(t / T, 0.0, 1.0)
    ramping = t < T
    phi = np.where(ramping, w_max * T * (u**3 - 0.5 * u**4), w_max * (t - 0.5 * T))
    omega = w_max * np.where(ramping, 3 * u**2 - 2 * u**3, 1.0)
    alpha = w_max * np.where(ramping, (6 * u - 6 * u**2) / T, 0.0)
    c, s = np.cos(phi), np.sin(phi)
    x_d = np.stack([R * c, R * s])
    xd_d = np.stack([-R * s * omega, R * c * omega])
    xdd_d = np.stack([-R * (c * omega**2 + s * alpha), -R * (s * omega**2 - c * alpha)])
    return x_d, xd_d, xdd_d, p["force"]


def initial_state(p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """At rest at (R, 0, -f_d / k_e), elbow up (q3 < 0): q, qd of shape (3, B)."""
    l2, l3 = p["arm_l2"], p["arm_l3"]
    rho, z = p["radius"], -p["force"] / p["surf_stiffness"]
    c3 = (rho**2 + z**2 - l2**2 - l3**2) / (2 * l2 * l3)
    q3 = -np.arccos(np.clip(c3, -1.0, 1.0))
    q2 = np.arctan2(z, rho) - np.arctan2(l3 * np.sin(q3), l2 + l3 * np.cos(q3))
    q = np.stack([np.zeros_like(rho), q2, q3])
    return q, np.zeros_like(q)


# -------------------------------------------------------------------------- controllers


class _Sets:
    """Gaussian sets along the first axis (centres, widths (n,) or (channels, n)), clipped
    inputs: memberships of an input x (B,) or (channels, B) as (n, B) or (channels, n, B)."""

    def __init__(self, centres: np.ndarray, widths: np.ndarray) -> None:
        reach = 1e3 * widths.max(axis=-1, keepdims=True)
        self.lo = centres.min(axis=-1, keepdims=True) - reach
        self.hi = centres.max(axis=-1, keepdims=True) + reach
        self.c = centres[..., None]
        self.inv_w = 1.0 / widths[..., None]

    def normalised(self, x: np.ndarray) -> np.ndarray:
        """Eq. (25): mu_j(x) / sum_k mu_k(x), a softmax of log-memberships over the sets."""
        xc = np.clip(x[..., None, :], self.lo[..., None], self.hi[..., None])
        u = (xc - self.c) * self.inv_w
        logm = -0.5 * u * u
        e = np.exp(logm - logm.max(axis=-2, keepdims=True))
        return e / e.sum(axis=-2, keepdims=True)


def _smooth_sign(x: np.ndarray, width: np.ndarray) -> np.ndarray:
    if np.all(width > 0):
        return np.tanh(x / width)
    return np.where(width > 0, np.tanh(x / np.where(width > 0, width, 1.0)), np.sign(x))


def _anfc_setup(g: dict[str, np.ndarray]) -> dict[str, Any]:
    col = {k: g[k][:, None] for k in ("K", "Lambda", "Gamma", "Q", "boundary_layer", "leak_w")}
    col.update({k: g[k][:, None] for k in ("Phi", "leak_theta")})
    return {
        **col,
        "norm": _Sets(g["mf_norm_centres"], g["mf_norm_widths"]),
        "s": _Sets(
            np.broadcast_to(g["mf_s_centres"], (3, g["mf_s_centres"].shape[-1])),
            np.broadcast_to(g["mf_s_widths"], (3, g["mf_s_widths"].shape[-1])),
        ),
        "v": _Sets(g["mf_velocity_centres"], g["mf_velocity_widths"]),
        "w0": g["w0"][..., None],
        "theta0": g["theta0"][..., None],
        "est": {k[4:]: g[k] for k in g if k.startswith("est_")},
    }


def _anfc(state, p, g, pre, f_m, ref, dt):
    """One ANFC period: eq. (10) estimate, eqs (13)-(14), (25), (28), (58), (46).

    pre: (kinematics, J, xdot) at the measured angles and rates."""
    w, theta, k_hat = state
    est = g["est"]
    k, J, v = pre
    x = k["x"]
    # eq. (10), held unless the measured penetration and force are clearly positive
    pen = -x[2]
    valid = (pen > est["min_penetration"]) & (f_m > est["min_force"])
    raw = np.clip(f_m / np.where(valid, pen, 1.0), est["k_min"], est["k_max"])
    alpha = dt / (est["time_constant"] + dt)
    k_hat = k_hat + alpha * (np.where(valid, raw, k_hat) - k_hat)
    x_d, xd_d, _, f_d = ref
    e = np.stack([x_d[0] - x[0], x_d[1] - x[1], (f_d - f_m) / k_hat])
    e_dot = np.stack([xd_d[0] - v[0], xd_d[1] - v[1], v[2]])
    s = e_dot + g["Lambda"] * e  # (3, B)
    n_sets = g["norm"].normalised(np.sqrt((x**2).sum(axis=0)))  # (3, B)
    s_sets = g["s"].normalised(s)  # (3 channels, 3 sets, B)
    eta = (s_sets[:, :, None, :] * n_sets[None, None, :, :]).reshape(3, -1, s.shape[-1])
    u = (w * eta).sum(axis=1)
    xi = g["v"].normalised(v[:2])  # (2, 7, B)
    f_s_hat = (theta * xi).sum(axis=1) * f_m
    extra = np.concatenate([f_s_hat, f_m[None]])
    f_h = u + g["K"] * s + g["Q"] * _smooth_sign(s, g["boundary_layer"]) + extra
    f_h[2] = -f_h[2]  # the force channel pushes down (-x3)
    tau = _matvec_t(J, f_h)
    w = w + dt * (g["Gamma"][:, None] * s[:, None] * eta - g["leak_w"][:, None] * (w - g["w0"]))
    theta = theta + dt * (
        g["Phi"][:, None] * (s[:2] * f_m)[:, None] * xi
        - g["leak_theta"][:, None] * (theta - g["theta0"])
    )
    return tau, (w, theta, k_hat)


def _ctm(p_nominal, g, pre, qd, f_m, ref):
    """Computed torque on the nominal model with the measured contact force cancelled.

    pre: (kinematics, J, xdot) at the measured angles and rates (the link lengths never change)."""
    p = p_nominal
    k, J, v = pre
    x = k["x"]
    x_d, xd_d, xdd_d, f_d = ref
    kp, kd = g["Kp"], g["Kd"]
    e3 = -(f_d - f_m) / g["k_nominal"]
    a = np.stack(
        [
            xdd_d[0] + kd[0] * (xd_d[0] - v[0]) + kp[0] * (x_d[0] - x[0]),
            xdd_d[1] + kd[1] * (xd_d[1] - v[1]) + kp[1] * (x_d[1] - x[1]),
            kp[2] * e3 - kd[2] * v[2],
        ]
    )
    # Jdot qd = d/dt (J qd) at qdd = 0, from x = (rho c1, rho s1, z)
    qd1, qd2, qd3 = qd
    c1, s1 = k["c"][0], k["s"][0]
    rho, z, l2, l3 = k["rho"], k["z"], p["arm_l2"], p["arm_l3"]
    rho_d = -z * qd2 - l3 * k["s23"] * qd3
    a_rho = -l2 * k["c"][1] * qd2**2 - l3 * k["c23"] * (qd2 + qd3) ** 2
    a_z = -l2 * k["s"][1] * qd2**2 - l3 * k["s23"] * (qd2 + qd3) ** 2
    jdqd = np.stack(
        [
            a_rho * c1 - 2 * rho_d * s1 * qd1 - rho * c1 * qd1**2,
            a_rho * s1 + 2 * rho_d * c1 * qd1 - rho * s1 * qd1**2,
            a_z,
        ]
    )
    qdd = np.linalg.solve(np.moveaxis(J, -1, 0), np.moveaxis(a - jdqd, -1, 0)[..., None])
    qdd = np.moveaxis(qdd[..., 0], 0, -1)
    (m11, m22, m23, m33), bias = _dynamics_terms(p, k, qd)
    inertial = np.stack([m11 * qdd[0], m22 * qdd[1] + m23 * qdd[2], m23 * qdd[1] + m33 * qdd[2]])
    return inertial + bias - J[2] * f_m  # J^T [0, 0, -f_e] cancels the measured contact force


# ------------------------------------------------------------------------ closed loop


def simulate(
    p: dict[str, np.ndarray],
    gains: dict[str, np.ndarray],
    *,
    controller: str = "anfc",
    dt: float = 1e-3,
    n_steps: int = 10_000,
    transient: float = 2.0,
    integrator: str = "semi_implicit_euler",
    noise: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Run the batch `p` (see `scenario_arrays`) and return the metrics, each of shape (B,).

    noise: standard normal samples of shape (n_steps, 4) (shared by the batch) or
    (n_steps, B, 4): columns 0-2 for the joint angles, 3 for the force sensor; None: no noise.
    The dtype of `p` sets the arithmetic (float32 or float64).
    """
    dtype = p["radius"].dtype
    dt = dtype.type(dt)
    B = p["radius"].shape[0]
    p = {k: (v.T.copy() if v.ndim == 2 else v) for k, v in p.items()}  # batch last
    q, qd = initial_state(p)
    if controller == "anfc":
        g = _anfc_setup(gains)
        cstate = (
            np.broadcast_to(g["w0"], gains["w0"].shape + (B,)).copy(),
            np.broadcast_to(g["theta0"], gains["theta0"].shape + (B,)).copy(),
            np.full(B, gains["est_k0"], dtype),
        )
    elif controller == "ctm":
        g = gains
    else:
        raise ValueError(f"controller {controller!r} is unknown: allowed anfc, ctm")
    z = np.zeros(B, dtype)
    sum_pos, max_pos, sum_f, max_f, n_win, n_lost, peak = (z.copy() for _ in range(7))
    alive = np.ones(B, bool)
    t_div = np.full(B, np.inf, dtype)
    for i in range(n_steps):
        t = dtype.type(i) * dt
        pt = _plant_at(p, t)
        pre = _kin_jac_vel(pt, q, qd)
        x = pre[0]["x"]
        f_e, _ = _surface_forces(pt, x, pre[2])
        if noise is not None:
            n = noise[i].T if noise[i].ndim == 2 else noise[i][:, None]
            q_m = q + p["noise"] * p["angle_noise_scale"] * n[:3]
            f_m = f_e + p["noise"] * p["force"] * n[3]
            pre_m = _kin_jac_vel(p, q_m, qd)
        else:
            f_m, pre_m = f_e, pre
        ref = _reference(p, t)
        if controller == "anfc":
            tau, new_cstate = _anfc(cstate, p, g, pre_m, f_m, ref, dt)
        else:
            tau = _ctm(p, g, pre_m, qd, f_m, ref)
        if integrator == "semi_implicit_euler":
            qd_new = qd + dt * _acceleration(pt, q, qd, tau, pre, implicit_dt=dt)
            q_new = q + dt * qd_new
        elif integrator == "rk4":
            a1 = _acceleration(pt, q, qd, tau, pre)
            q2, qd2 = q + dt / 2 * qd, qd + dt / 2 * a1
            a2 = _acceleration(pt, q2, qd2, tau)
            q3, qd3 = q + dt / 2 * qd2, qd + dt / 2 * a2
            a3 = _acceleration(pt, q3, qd3, tau)
            q4, qd4 = q + dt * qd3, qd + dt * a3
            a4 = _acceleration(pt, q4, qd4, tau)
            q_new = q + dt / 6 * (qd + 2 * qd2 + 2 * qd3 + qd4)
            qd_new = qd + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        else:
            raise ValueError(f"integrator {integrator!r} is unknown")
        # divergence: non-finite or runaway, then the state is frozen
        tau_max = np.abs(tau).max(axis=0)
        new_leaves = [q_new, qd_new] + (list(new_cstate) if controller == "anfc" else [])
        finite = np.ones(B, bool)
        for a in new_leaves:
            finite &= np.isfinite(a.reshape(-1, B)).all(axis=0)
        with np.errstate(invalid="ignore"):
            ok = (
                finite
                & (np.abs(qd_new).max(axis=0) < RUNAWAY["joint_rate"])
                & (-x[2] < RUNAWAY["penetration"])
                & (tau_max < RUNAWAY["torque"])
            )
        keep = ok & alive
        q = np.where(keep, q_new, q)
        qd = np.where(keep, qd_new, qd)
        if controller == "anfc":
            cstate = tuple(np.where(keep, a, b) for a, b in zip(new_cstate, cstate, strict=True))
        # metrics over t >= transient, before any divergence
        x_d, _, _, f_d = ref
        pos_err = np.hypot(x[0] - x_d[0], x[1] - x_d[1])
        force_err = f_e - f_d
        t_div = np.where(alive & ~ok, t, t_div)
        alive = alive & ok
        counted = alive & (t >= transient)
        wgt = counted.astype(dtype)
        sum_pos += wgt * pos_err**2
        max_pos = np.where(counted, np.maximum(max_pos, pos_err), max_pos)
        sum_f += wgt * force_err**2
        max_f = np.where(counted, np.maximum(max_f, np.abs(force_err)), max_f)
        n_win += wgt
        n_lost += wgt * (f_e <= 0)
        peak = np.where(alive, np.maximum(peak, tau_max), peak)
    n = np.maximum(n_win, 1.0)
    inf = np.asarray(np.inf, dtype)
    return {
        "rms_position_error": np.where(alive, np.sqrt(sum_pos / n), inf),
        "max_position_error": np.where(alive, max_pos, inf),
        "rms_force_error": np.where(alive, np.sqrt(sum_f / n), inf),
        "max_force_error": np.where(alive, max_f, inf),
        "contact_loss_fraction": n_lost / n,
        "peak_torque": peak,
        "diverged": ~alive,
        "divergence_time": t_div,
    }
