"""An independent NumPy implementation of the closed loop, vectorised over the batch.

Written from the paper (eqs 3-14, 24-30, 46, 58) as `docs/model.md` states it, following the
conventions that `anfc_jax` documents (signs, the guarded stiffness estimate, the smooth signs, the
membership clipping, the circle reference, the divergence rule and the metrics), but calling none
of its functions: it is the cross-check of `tests/test_numpy_reference.py` and the side-by-side
baseline of `anfc bench`.

It is the loop a competent NumPy user writes, so that the JAX / NumPy ratio is an honest one:

- one Python iteration per time step, every quantity an array with the batch as its last axis
  (scalars as (B,), the Jacobian as (3, 3, B), the rule weights as (3, 9, B)), so that every
  NumPy call works on contiguous rows of B numbers;
- the arithmetic in the dtype of the parameters (float32 stays float32: the constants are cast
  once, Python scalars are weak under NEP 50, the noise samples are cast before the loop);
- every work array allocated once, before the loop, in small workspace objects (`_Kinematics`,
  `_Dynamics`, `_Plant`, `_Reference`, `_Sets`, `_Anfc`, `_Ctm`); the loop body only writes into
  them (`out=` arguments and in-place operators), and the new state is swapped in, not copied,
  while every scenario is alive (`tests/test_numpy_reference.py` checks that the loop allocates
  no arrays; what remains is NumPy's own iterator scratch for broadcast operands);
- what does not change within the run hoisted out of the loop: the eq. (7) coefficients before
  and after the plant change (copied in where a scenario's change time has come, at the steps
  where one comes, so the change costs nothing otherwise), 0.5 T, w T, the estimator gain
  dt / (T_f + dt), the gains and the membership constants spelt out over the batch (`_full`);
- masked copies (slow in NumPy) only where some scenario needs one: out of contact, off the
  ramp, an invalid stiffness estimate, a diverged scenario;
- the ufuncs and their reduce methods called directly (np.add.reduce, np.maximum / np.minimum
  for clip), not through the Python wrappers np.sum, np.max, np.clip;
- the mass matrix solved in closed form through its block structure (M12 = M13 = 0), and the
  computed-torque Jacobian solve through J = Rz(q1) [[0, -z, -l3 s23], [rho, 0, 0],
  [0, rho, l3 c23]] (a tangential row and a 2 x 2 block) instead of a batched LU.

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
    """The numeric data fields (static choices, such as a surface or path kind, are left out)."""
    return {
        f.name: getattr(obj, f.name)
        for f in dataclasses.fields(obj)
        if not f.metadata.get("static", False)
    }


def scenario_arrays(scenarios: list[Any], dtype: Any = np.float64) -> dict[str, np.ndarray]:
    """Scenario parameters as a dict of (B,) arrays ((B, 3) for the joint friction vectors)."""
    rows: list[dict[str, np.ndarray]] = []
    for sc in scenarios:
        # the reference implements the paper's world only: the richer world's nested options
        # (sensors, actuators, paths, force profiles) are not read, so they must be defaults
        d = {k: v for k, v in _fields(sc).items()
             if k not in ("arm", "surface") and not dataclasses.is_dataclass(v)}  # fmt: skip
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


# ------------------------------------------------------------------ plant constants
#
# Layout: the batch is the last axis everywhere (q is (3, B), J is (3, 3, B), the weights are
# (3, 9, B)), so that every NumPy call works on contiguous rows of B numbers and the small sums
# (J q, w . eta) are additions of rows.


def _plant_after_change(p: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The parameters in force from change_time on: each factor applied to what it scales."""
    q = dict(p)
    for name in ("arm_m1", "arm_m2", "arm_m3", "arm_waist_inertia"):
        q[name] = p[name] * p["mass_factor"]
    q["arm_joint_viscous"] = p["arm_joint_viscous"] * p["joint_friction_factor"]
    q["arm_joint_coulomb"] = p["arm_joint_coulomb"] * p["joint_friction_factor"]
    q["surf_stiffness"] = p["surf_stiffness"] * p["stiffness_factor"]
    for name in ("surf_g0", "surf_g1", "surf_g2"):
        q[name] = p[name] * p["surface_friction_factor"]
    return q


def _constants(p: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the loop needs of one parameter set, computed once: the eq. (7) coefficients (with the
    corrected M11 of docs/model.md), the joint friction (3, B) and the eqs (8)-(9) surface."""
    m1, m2, m3 = p["arm_m1"], p["arm_m2"], p["arm_m3"]
    l1, l2, l3, g = p["arm_l1"], p["arm_l2"], p["arm_l3"], p["arm_g"]
    a = (m3 + m2 / 3.0) * l2**2
    b = m3 * l2 * l3
    c = {
        "l2": l2,
        "l3": l3,
        "a": a,
        "b": b,
        "half_b": 0.5 * b,
        "d": m3 * l3**2 / 3.0,
        "m11_0": 2.0 / 3.0 * m1 * l1**2 + p["arm_waist_inertia"],
        # G = (0, grav_c2 c2 + grav_c23 c23, grav_c23 c23)
        "grav_c2": g * (m3 * l2 + 0.5 * m2 * l2),
        "grav_c23": g * (0.5 * m3 * l3),
        "viscous": p["arm_joint_viscous"],
        "coulomb": p["arm_joint_coulomb"],
        "coulomb_width": _full(p["arm_coulomb_width"], p["arm_joint_coulomb"].shape),
        "k_e": p["surf_stiffness"],
        "b_e": p["surf_damping"],
        "g0": p["surf_g0"],
        "g1": p["surf_g1"],
        "g2": p["surf_g2"],
        "minus_beta": -np.stack([p["surf_b1"], p["surf_b2"]]),  # (2, B)
        "vw2": p["surf_velocity_width"] ** 2,
    }
    return {k: np.ascontiguousarray(v) for k, v in c.items()}


# ---------------------------------------------------------------------------- the arm


class _Kinematics:
    """Eqs (3)-(4) and (8)-(9) at one state, into preallocated rows: the trig of (q1, q2, q3,
    q2 + q3), rho (horizontal reach) and z, the tip x, J = dx/dq (3, 3, B), the tip velocity
    J qd, the normal force f_e and the Stribeck friction f_s (2, B) there."""

    def __init__(self, B: int, dtype: Any) -> None:
        def e(*shape: int) -> np.ndarray:
            return np.zeros(shape + (B,), dtype)

        self.ang, self.trig = e(4), e(2, 4)  # trig[0] cos, trig[1] sin of ang
        self.l2cs, self.l3cs = e(2), e(2)  # l2 (c2, s2), l3 (c23, s23)
        self.rz = e(2)  # (rho, z)
        self.x, self.J, self.v = e(3), e(3, 3), e(3)  # J[2, 0] = 0 is never written
        self.f_e, self.f_s = e(), e(2)
        self._t2, self._t2b, self._t, self._speed = e(2), e(2), e(), e()
        self._contactless = np.zeros(B, bool)

    def update(self, c: dict[str, np.ndarray], q: np.ndarray, qd: np.ndarray) -> None:
        ang, cos, sin = self.ang, self.trig[0], self.trig[1]
        np.copyto(ang[:3], q)
        np.add(q[1], q[2], out=ang[3])
        np.cos(ang, out=cos)
        np.sin(ang, out=sin)
        cs1 = self.trig[:, 0]  # (c1, s1)
        # eq. (3): rho = l2 c2 + l3 c23, z = l2 s2 + l3 s23, x = (rho c1, rho s1, z)
        np.multiply(c["l2"], self.trig[:, 1], out=self.l2cs)
        np.multiply(c["l3"], self.trig[:, 3], out=self.l3cs)
        np.add(self.l2cs, self.l3cs, out=self.rz)
        rho, z = self.rz
        x, J = self.x, self.J
        np.multiply(rho, cs1, out=x[:2])
        np.copyto(x[2], z)
        # eq. (4): columns rho (-s1, c1, 0), (-z c1, -z s1, rho), (-l3 s23 c1, -l3 s23 s1, l3 c23)
        np.negative(x[1], out=J[0, 0])
        np.copyto(J[1, 0], x[0])
        np.negative(z, out=self._t)
        np.multiply(self._t, cs1, out=J[:2, 1])
        np.copyto(J[2, 1], rho)
        np.negative(self.l3cs[1], out=self._t)
        np.multiply(self._t, cs1, out=J[:2, 2])
        np.copyto(J[2, 2], self.l3cs[0])
        np.einsum("ijb,jb->ib", J, qd, out=self.v)  # xdot = J qd

    def forces(self, c: dict[str, np.ndarray]) -> None:
        """Eqs (8)-(9): f_e = max(0, k_e delta - b_e xdot3) in contact; Stribeck friction."""
        x, v, f_e, t = self.x, self.v, self.f_e, self._t
        np.multiply(c["k_e"], x[2], out=f_e)
        np.negative(f_e, out=f_e)  # k_e (-x3)
        np.multiply(c["b_e"], v[2], out=t)
        f_e -= t
        np.maximum(f_e, 0.0, out=f_e)
        np.greater_equal(x[2], 0.0, out=self._contactless)
        if self._contactless.any():  # (a masked copy costs ten multiplications)
            np.copyto(f_e, 0.0, where=self._contactless)
        # f_s = -(g0 + g1 exp(-b1 |v|) + g2 (1 - exp(-b2 |v|))) f_e v / sqrt(|v|^2 + vw^2)
        v2, speed, ex = t, self._speed, self._t2b
        np.square(v[:2], out=self._t2)
        np.add(self._t2[0], self._t2[1], out=v2)
        np.add(v2, 1e-30, out=speed)
        np.sqrt(speed, out=speed)
        np.add(v2, c["vw2"], out=v2)
        np.sqrt(v2, out=v2)
        np.divide(v[:2], v2, out=self.f_s)  # the smoothed direction
        np.multiply(c["minus_beta"], speed, out=ex)
        np.exp(ex, out=ex)
        coef = speed
        np.multiply(c["g1"], ex[0], out=coef)
        coef += c["g0"]
        np.subtract(1.0, ex[1], out=ex[1])
        ex[1] *= c["g2"]
        coef += ex[1]
        coef *= f_e  # f_e >= 0, so |f_e| = f_e
        self.f_s *= coef


class _Dynamics:
    """Eq. (7): the mass matrix entries (m11, m22, m23, m33) (M12 = M13 = 0) and the bias
    C qd + G + D (the Christoffel C of docs/model.md), into preallocated rows."""

    def __init__(self, B: int, dtype: Any) -> None:
        def e(*shape: int) -> np.ndarray:
            return np.zeros(shape + (B,), dtype)

        self.m, self.bias, self.th = e(4), e(3), e(3)
        self._A, self._t, self._u, self._qd1sq, self._t3, self._t3b = (
            e(2),
            e(),
            e(),
            e(),
            e(3),
            e(3),
        )
        self._det = e()

    def terms(self, c: dict[str, np.ndarray], kin: _Kinematics, qd: np.ndarray) -> None:
        cos, sin = kin.trig
        c2, c3, c23, s2, s3, s23 = cos[1], cos[2], cos[3], sin[1], sin[2], sin[3]
        m11, m22, m23, m33 = self.m
        t, u = self._t, self._u
        # m11 = 2/3 m1 l1^2 + I_w + a c2^2 + b c2 c23 + d c23^2
        np.square(c2, out=t)
        np.multiply(c["a"], t, out=m11)
        m11 += c["m11_0"]
        np.multiply(c["b"], c2, out=t)
        t *= c23
        m11 += t
        np.square(c23, out=t)
        t *= c["d"]
        m11 += t
        # m22 = a + b c3 + d, m23 = b c3 / 2 + d, m33 = d
        np.multiply(c["b"], c3, out=m22)
        m22 += c["a"]
        m22 += c["d"]
        np.multiply(c["half_b"], c3, out=m23)
        m23 += c["d"]
        np.copyto(m33, c["d"])
        # C qd: A2 = -[a sin 2q2 + b sin(2q2 + q3) + d sin 2q23], A3 = -[b c2 s23 + d sin 2q23]
        A2, A3 = self._A
        np.multiply(s23, c23, out=u)
        u *= 2.0  # sin 2q23
        np.multiply(s2, c2, out=A2)
        A2 *= 2.0  # sin 2q2
        A2 *= c["a"]
        np.multiply(s2, c23, out=t)
        np.multiply(c2, s23, out=A3)
        t += A3  # sin(2q2 + q3)
        t *= c["b"]
        A2 += t
        np.multiply(c["d"], u, out=t)
        A2 += t
        np.negative(A2, out=A2)
        np.multiply(c["b"], c2, out=A3)
        A3 *= s23
        A3 += t
        np.negative(A3, out=A3)
        qd1, qd2, qd3 = qd
        b0, b1, b2 = self.bias
        qd1sq = self._qd1sq
        np.square(qd1, out=qd1sq)
        # (C qd)_1 = qd1 (A2 qd2 + A3 qd3)
        np.multiply(A2, qd2, out=b0)
        np.multiply(A3, qd3, out=t)
        b0 += t
        b0 *= qd1
        # (C qd)_2 = -A2 qd1^2 / 2 - b s3 (qd2 qd3 + qd3^2 / 2)
        np.multiply(A2, -0.5, out=b1)
        b1 *= qd1sq
        np.multiply(qd2, qd3, out=t)
        np.square(qd3, out=u)
        u *= 0.5
        t += u
        np.multiply(c["b"], s3, out=u)
        u *= t
        b1 -= u
        # (C qd)_3 = -A3 qd1^2 / 2 + b s3 qd2^2 / 2
        np.multiply(A3, -0.5, out=b2)
        b2 *= qd1sq
        np.multiply(c["half_b"], s3, out=t)
        np.square(qd2, out=u)
        t *= u
        b2 += t
        # + G
        np.multiply(c["grav_c23"], c23, out=t)
        b2 += t
        np.multiply(c["grav_c2"], c2, out=u)
        u += t
        b1 += u
        # + D = viscous qd + coulomb tanh(qd / width)
        np.divide(qd, c["coulomb_width"], out=self.th)
        np.tanh(self.th, out=self.th)
        np.multiply(c["viscous"], qd, out=self._t3)
        np.multiply(c["coulomb"], self.th, out=self._t3b)
        self._t3 += self._t3b
        self.bias += self._t3

    def implicit(self, c: dict[str, np.ndarray], dt: Any) -> None:
        """M + dt dD/dqd (after `terms`): joint friction linearly implicit over the step."""
        slope = self._t3
        np.square(self.th, out=slope)
        np.subtract(1.0, slope, out=slope)
        slope *= c["coulomb"]
        slope /= c["coulomb_width"]
        slope += c["viscous"]
        slope *= dt
        self.m[0] += slope[0]
        self.m[1] += slope[1]
        self.m[3] += slope[2]

    def solve(self, r: np.ndarray, out: np.ndarray) -> None:
        """out = M^{-1} r with M = [[m11, 0, 0], [0, m22, m23], [0, m23, m33]] (out is not r)."""
        m11, m22, m23, m33 = self.m
        det, t = self._det, self._t
        np.multiply(m22, m33, out=det)
        np.square(m23, out=t)
        det -= t
        np.divide(r[0], m11, out=out[0])
        np.multiply(m33, r[1], out=out[1])
        np.multiply(m23, r[2], out=t)
        out[1] -= t
        out[1] /= det
        np.multiply(m22, r[2], out=out[2])
        np.multiply(m23, r[1], out=t)
        out[2] -= t
        out[2] /= det


class _Plant:
    """qdd of the arm on the surface (eq. 1 in joint space): M qdd = tau + J^T f_tip - C qd - G - D,
    f_tip = (-f_s, f_e)."""

    def __init__(self, dyn: _Dynamics, B: int, dtype: Any) -> None:
        self.dyn = dyn
        self._f_tip, self._r = np.zeros((3, B), dtype), np.zeros((3, B), dtype)

    def acceleration(self, c, kin: _Kinematics, qd, tau, out, implicit_dt=None) -> None:
        """kin: `update` and `forces` done at (q, qd). implicit_dt: solve with M + dt dD/dqd."""
        self.dyn.terms(c, kin, qd)
        if implicit_dt is not None:
            self.dyn.implicit(c, implicit_dt)
        f_tip, r = self._f_tip, self._r
        np.negative(kin.f_s, out=f_tip[:2])
        np.copyto(f_tip[2], kin.f_e)
        np.einsum("jib,jb->ib", kin.J, f_tip, out=r)  # J^T f_tip
        r += tau
        r -= self.dyn.bias
        self.dyn.solve(r, out)


# ---------------------------------------------------------------------- reference path


class _Reference:
    """Circle of radius R at the ramped angular speed (smoothstep over ramp_time): x_d, its first
    and second derivatives (each (2, B)) and f_d, into preallocated rows."""

    def __init__(self, p: dict[str, np.ndarray], B: int, dtype: Any) -> None:
        def e(*shape: int) -> np.ndarray:
            return np.zeros(shape + (B,), dtype)

        self.R, self.minus_R = _full(p["radius"], (2, B)), _full(-p["radius"], (2, B))
        self.w_max = p["angular_speed"]
        self.T = np.maximum(p["ramp_time"], 1e-9)
        self.half_T, self.wT = 0.5 * self.T, self.w_max * self.T
        self.f_d = p["force"]
        self.x_d, self.xd_d, self.xdd_d, self._cs, self._t2 = e(2), e(2), e(2), e(2), e(2)
        self.phi, self.omega, self.alpha = e(), e(), e()
        self._u, self._u2, self._u3, self._t = e(), e(), e(), e()
        self._on_ramp = (e(), e(), e())  # phi, omega, alpha while only some scenarios ramp
        self._ramping = np.zeros(B, bool)

    def _ramp(self, t: Any, phi: np.ndarray, omega: np.ndarray, alpha: np.ndarray) -> None:
        """On the ramp (u = t / T): phi = w T (u^3 - u^4 / 2), omega = w (3u^2 - 2u^3),
        alpha = w (6u - 6u^2) / T."""
        u, u2, u3, s = self._u, self._u2, self._u3, self._t
        np.divide(t, self.T, out=u)
        np.maximum(u, 0.0, out=u)
        np.minimum(u, 1.0, out=u)
        np.square(u, out=u2)
        np.multiply(u2, u, out=u3)
        np.square(u2, out=phi)
        phi *= -0.5
        phi += u3
        phi *= self.wT
        np.multiply(u3, -2.0, out=omega)
        np.multiply(u2, 3.0, out=s)
        omega += s
        omega *= self.w_max
        np.multiply(u2, -6.0, out=alpha)
        np.multiply(u, 6.0, out=s)
        alpha += s
        alpha /= self.T
        alpha *= self.w_max

    def at(self, t: Any) -> None:
        phi, omega, alpha, ramping = self.phi, self.omega, self.alpha, self._ramping
        np.less(t, self.T, out=ramping)
        if ramping.all():
            self._ramp(t, phi, omega, alpha)
        else:  # after the ramp: phi = w (t - T / 2), omega = w, alpha = 0
            np.subtract(t, self.half_T, out=phi)
            phi *= self.w_max
            np.copyto(omega, self.w_max)
            alpha.fill(0.0)
            if ramping.any():
                self._ramp(t, *self._on_ramp)
                for dst, src in zip((phi, omega, alpha), self._on_ramp, strict=True):
                    np.copyto(dst, src, where=ramping)
        cs, x_d, xd_d, xdd_d, t2 = self._cs, self.x_d, self.xd_d, self.xdd_d, self._t2
        np.cos(phi, out=cs[0])
        np.sin(phi, out=cs[1])
        np.multiply(self.R, cs, out=x_d)
        np.negative(x_d[1], out=xd_d[0])
        np.copyto(xd_d[1], x_d[0])
        xd_d *= omega
        # xdd_d = -R (c omega^2 + s alpha, s omega^2 - c alpha)
        np.square(omega, out=self._t)
        np.multiply(cs, self._t, out=xdd_d)
        np.multiply(cs, alpha, out=t2)
        xdd_d[0] += t2[1]
        xdd_d[1] -= t2[0]
        xdd_d *= self.minus_R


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


def _full(a: np.ndarray, shape: tuple) -> np.ndarray:
    """a broadcast to shape, as its own contiguous array: an operand that NumPy must broadcast
    along the batch costs a hidden iterator buffer per call and about twice the time."""
    return np.ascontiguousarray(np.broadcast_to(a, shape))


class _Sets:
    """Gaussian sets along the last axis of (centres, widths) ((n,) or (channels, n)), clipped
    inputs: the normalised memberships of an input of shape lead + (B,) as lead + (n, B)."""

    def __init__(self, centres: np.ndarray, widths: np.ndarray, lead: tuple, B: int) -> None:
        reach = 1e3 * widths.max(axis=-1, keepdims=True)
        shape = lead + (centres.shape[-1], B)
        self.lo = _full((centres.min(axis=-1, keepdims=True) - reach)[..., None], lead + (1, B))
        self.hi = _full((centres.max(axis=-1, keepdims=True) + reach)[..., None], lead + (1, B))
        # log mu = -(k (x - c))^2; c and k spelt out over the batch (see `_full`)
        self.c = _full(centres[..., None], shape)
        self.k = _full((0.5**0.5 / widths[..., None]).astype(centres.dtype), shape)
        self.mu = np.zeros(shape, centres.dtype)
        self._x = np.zeros(lead + (1, B), centres.dtype)
        self._red = np.zeros(lead + (1, B), centres.dtype)

    def normalised(self, x: np.ndarray) -> np.ndarray:
        """Eq. (25): mu_j(x) / sum_k mu_k(x), a softmax of log-memberships over the sets."""
        mu, red = self.mu, self._red
        np.maximum(x[..., None, :], self.lo, out=self._x)  # clipped to the sets' reach
        np.minimum(self._x, self.hi, out=self._x)
        np.subtract(self._x, self.c, out=mu)
        mu *= self.k
        np.square(mu, out=mu)  # -log mu_j
        np.minimum.reduce(mu, axis=-2, keepdims=True, out=red)
        np.subtract(red, mu, out=mu)  # log mu_j - max_k log mu_k
        np.exp(mu, out=mu)
        np.add.reduce(mu, axis=-2, keepdims=True, out=red)
        mu /= red
        return mu


class _Anfc:
    """The ANFC (eq. 10 estimate, eqs 13-14, 25, 28, 58, 46): its gains as columns, its state
    (w (3, 9, B), theta (2, 7, B), k_hat (B,)), the next state, and its work rows."""

    def __init__(self, gains: dict[str, np.ndarray], B: int, dtype: Any, dt: Any) -> None:
        def e(*shape: int) -> np.ndarray:
            return np.zeros(shape + (B,), dtype)

        g = {k: np.asarray(v).astype(dtype, copy=False) for k, v in gains.items()}
        self.dt = dt
        # the gains spelt out over the batch (see `_full`)
        self.K, self.Lambda, self.Q = (_full(g[k][:, None], (3, B)) for k in ("K", "Lambda", "Q"))
        # eqs (28), (58) with a leak: a' = dt rate - dt leak (a - a0), stepped as
        # a (1 - dt leak) + dt leak a0 + dt rate (the pull dt leak a0 spelt out over the batch, so
        # that adding it is a contiguous pass)
        self.dt_Gamma = _full(dt * g["Gamma"][:, None], (3, B))
        self.dt_Phi = _full(dt * g["Phi"][:, None], (2, B))
        self.leaks = {}
        for name, a0 in (("leak_w", g["w0"]), ("leak_theta", g["theta0"])):
            if np.any(g[name]):
                dt_leak = dt * g[name][:, None, None]
                pull = np.broadcast_to(dt_leak * a0[..., None], a0.shape + (B,)).copy()
                self.leaks[name] = (1 - dt_leak, pull)
        self.width = g["boundary_layer"][:, None]
        self.sharp = self.width <= 0  # sign(s) where the boundary layer is zero
        self.width_safe = _full(np.where(self.sharp, 1.0, self.width).astype(dtype), (3, B))
        self.any_sharp = bool(self.sharp.any())
        n_s = g["mf_s_centres"].shape[-1]
        self.norm = _Sets(g["mf_norm_centres"], g["mf_norm_widths"], (), B)
        self.s_sets = _Sets(
            np.broadcast_to(g["mf_s_centres"], (3, n_s)),
            np.broadcast_to(g["mf_s_widths"], (3, n_s)),
            (3,),
            B,
        )
        self.v_sets = _Sets(g["mf_velocity_centres"], g["mf_velocity_widths"], (2,), B)
        self.w0, self.theta0 = g["w0"][..., None], g["theta0"][..., None]
        self.est = {k[4:]: g[k] for k in g if k.startswith("est_")}
        self.est_gain = dt / (self.est["time_constant"] + dt)
        # state and next state
        self.w = np.broadcast_to(self.w0, g["w0"].shape + (B,)).copy()
        self.theta = np.broadcast_to(self.theta0, g["theta0"].shape + (B,)).copy()
        self.k_hat = np.full(B, g["est_k0"], dtype)
        self.w_new, self.theta_new, self.k_hat_new = (
            np.empty_like(a) for a in (self.w, self.theta, self.k_hat)
        )
        # work rows
        n_n, n_v = g["mf_norm_centres"].shape[-1], g["mf_velocity_centres"].shape[-1]
        self.tau = e(3)
        self.e, self.e_dot, self.s, self.f_h, self._t3, self._sign = (e(3) for _ in range(6))
        self.n_s, self.n_n = n_s, n_n
        self._gs_sets = e(3, n_s)
        self._dw = e(3, n_s * n_n)
        self._dw4 = self._dw.reshape(3, n_s, n_n, B)
        self._dtheta = e(2, n_v)
        self._f_s_hat, self._t2 = e(2), e(2)
        self._pen, self._den, self._raw, self._r = e(), e(), e(), e()
        self._valid, self._invalid, self._b = (np.zeros(B, bool) for _ in range(3))

    def leaves(self) -> tuple[np.ndarray, ...]:
        return self.w_new, self.theta_new, self.k_hat_new

    def accept(self, keep: np.ndarray | None) -> None:
        """The next state becomes the state: swapped (keep None: every scenario) or copied where
        keep."""
        if keep is None:
            self.w, self.w_new = self.w_new, self.w
            self.theta, self.theta_new = self.theta_new, self.theta
            self.k_hat, self.k_hat_new = self.k_hat_new, self.k_hat
        else:
            np.copyto(self.w, self.w_new, where=keep)
            np.copyto(self.theta, self.theta_new, where=keep)
            np.copyto(self.k_hat, self.k_hat_new, where=keep)

    def _step(self, a: np.ndarray, da: np.ndarray, leak: str, out: np.ndarray) -> None:
        """out = a + da - dt leak (a - a0)."""
        if leak in self.leaks:
            decay, pull = self.leaks[leak]
            np.multiply(a, decay, out=out)
            out += pull
            out += da
        else:
            np.add(a, da, out=out)

    def _smooth_sign(self, s: np.ndarray, out: np.ndarray) -> None:
        np.divide(s, self.width_safe, out=out)
        np.tanh(out, out=out)
        if self.any_sharp:
            np.sign(s, out=self._sign)
            np.copyto(out, self._sign, where=self.sharp)

    def torque(self, kin: _Kinematics, f_m: np.ndarray, ref: _Reference) -> np.ndarray:
        """One ANFC period at the measured kinematics and force: tau (3, B) and the next state."""
        est, x, v, J = self.est, kin.x, kin.v, kin.J
        k_hat = self.k_hat_new
        # eq. (10), held unless the measured penetration and force are clearly positive
        pen, valid, invalid, raw = self._pen, self._valid, self._invalid, self._raw
        np.negative(x[2], out=pen)
        np.greater(pen, est["min_penetration"], out=valid)
        np.greater(f_m, est["min_force"], out=self._b)
        valid &= self._b
        if valid.all():  # in contact everywhere: no masked copies
            np.divide(f_m, pen, out=raw)
            np.maximum(raw, est["k_min"], out=raw)
            np.minimum(raw, est["k_max"], out=raw)
        else:
            np.logical_not(valid, out=invalid)
            np.copyto(self._den, pen)
            np.copyto(self._den, 1.0, where=invalid)
            np.divide(f_m, self._den, out=raw)
            np.maximum(raw, est["k_min"], out=raw)
            np.minimum(raw, est["k_max"], out=raw)
            np.copyto(raw, self.k_hat, where=invalid)
        raw -= self.k_hat
        raw *= self.est_gain
        np.add(self.k_hat, raw, out=k_hat)
        # eqs (13)-(14): e = (x_d - x, (f_d - f_m) / k_hat), s = e_dot + Lambda e
        e, e_dot, s = self.e, self.e_dot, self.s
        np.subtract(ref.x_d, x[:2], out=e[:2])
        np.subtract(ref.f_d, f_m, out=e[2])
        e[2] /= k_hat
        np.subtract(ref.xd_d, v[:2], out=e_dot[:2])
        np.copyto(e_dot[2], v[2])
        np.multiply(self.Lambda, e, out=s)
        s += e_dot
        # eq. (25): rule strengths eta = s-set x |x|-set (3 channels, 3 x 3 rules, B)
        r = self._r
        np.square(x, out=self._t3)
        np.add.reduce(self._t3, axis=0, out=r)
        np.sqrt(r, out=r)
        n_sets = self.norm.normalised(r)  # (3, B)
        s_sets = self.s_sets.normalised(s)  # (3 channels, 3 sets, B)
        w4 = self.w.reshape(3, self.n_s, self.n_n, -1)
        # eq. (46): f_h = w . eta + K s + Q sgn(s) + (theta . xi f_m, f_m), the force row negated
        f_h = self.f_h
        np.einsum("cijb,cib,jb->cb", w4, s_sets, n_sets, out=f_h)  # w . eta
        xi = self.v_sets.normalised(v[:2])  # (2, 7, B)
        np.einsum("crb,crb->cb", self.theta, xi, out=self._f_s_hat)
        self._f_s_hat *= f_m
        np.multiply(self.K, s, out=self._t3)
        f_h += self._t3
        self._smooth_sign(s, self._t3)
        self._t3 *= self.Q
        f_h += self._t3
        f_h[:2] += self._f_s_hat
        f_h[2] += f_m
        np.negative(f_h[2], out=f_h[2])  # the force channel pushes down (-x3)
        np.einsum("jib,jb->ib", J, f_h, out=self.tau)  # J^T f_h
        # eq. (28): w += dt (Gamma s eta - leak_w (w - w0))
        np.multiply(self.dt_Gamma, s, out=self._t3)
        np.multiply(s_sets, self._t3[:, None], out=self._gs_sets)
        np.multiply(self._gs_sets[:, :, None, :], n_sets, out=self._dw4)  # dt Gamma s eta
        self._step(self.w, self._dw, "leak_w", self.w_new)
        # eq. (58): theta += dt (Phi s_{1,2} f_m xi - leak_theta (theta - theta0))
        np.multiply(s[:2], f_m, out=self._t2)
        self._t2 *= self.dt_Phi
        np.multiply(self._t2[:, None], xi, out=self._dtheta)
        self._step(self.theta, self._dtheta, "leak_theta", self.theta_new)
        return self.tau


class _Ctm:
    """Computed torque on the nominal model with the measured contact force cancelled."""

    def __init__(
        self, gains: dict[str, np.ndarray], nominal: dict, dyn: _Dynamics, B: int, dtype: Any
    ):
        def e(*shape: int) -> np.ndarray:
            return np.zeros(shape + (B,), dtype)

        g = {k: np.asarray(v).astype(dtype, copy=False) for k, v in gains.items()}
        self.kp, self.kd, self.k_nominal = g["Kp"], g["Kd"], g["k_nominal"]
        self.kp12, self.kd12 = _full(self.kp[:2, None], (2, B)), _full(self.kd[:2, None], (2, B))
        self.nominal, self.dyn = nominal, dyn
        self.tau, self.a, self.jdqd, self.qdd = e(3), e(3), e(3), e(3)
        self._A, self._t2, self._t, self._u, self._rho_d = e(2), e(2), e(), e(), e()
        self._q2sq, self._q23sq, self._r_rad, self._r_tan, self._det = e(), e(), e(), e(), e()

    def leaves(self) -> tuple[np.ndarray, ...]:
        return ()

    def accept(self, keep: np.ndarray | None) -> None:
        pass

    def torque(self, kin: _Kinematics, qd: np.ndarray, f_m: np.ndarray, ref: _Reference):
        """kin: at the measured angles and rates (the link lengths never change)."""
        x, v, a, jd = kin.x, kin.v, self.a, self.jdqd
        t, t2, u = self._t, self._t2, self._u
        # a = xdd_d + Kd (xd_d - v) + Kp (x_d - x) in the plane; Kp e3 - Kd v3 along the normal
        np.subtract(ref.xd_d, v[:2], out=t2)
        t2 *= self.kd12
        np.add(ref.xdd_d, t2, out=a[:2])
        np.subtract(ref.x_d, x[:2], out=t2)
        t2 *= self.kp12
        a[:2] += t2
        np.subtract(f_m, ref.f_d, out=a[2])  # e3 = -(f_d - f_m) / k_nominal
        a[2] /= self.k_nominal
        a[2] *= self.kp[2]
        np.multiply(self.kd[2], v[2], out=t)
        a[2] -= t
        # Jdot qd = d/dt (J qd) at qdd = 0, from x = (rho c1, rho s1, z)
        qd1, qd2, qd3 = qd
        cs1 = kin.trig[:, 0]
        rho, z = kin.rz
        np.square(qd2, out=self._q2sq)
        np.add(qd2, qd3, out=t)
        np.square(t, out=self._q23sq)
        # (a_rho, a_z) = -l2 (c2, s2) qd2^2 - l3 (c23, s23) (qd2 + qd3)^2
        A = self._A
        np.multiply(kin.l2cs, self._q2sq, out=A)
        np.multiply(kin.l3cs, self._q23sq, out=t2)
        A += t2
        np.negative(A, out=A)
        # rho_d = -z qd2 - l3 s23 qd3
        rho_d = self._rho_d
        np.multiply(z, qd2, out=rho_d)
        np.multiply(kin.l3cs[1], qd3, out=t)
        rho_d += t
        np.negative(rho_d, out=rho_d)
        # (a_rho c1 - 2 rho_d qd1 s1 - rho qd1^2 c1, a_rho s1 + 2 rho_d qd1 c1 - rho qd1^2 s1, a_z)
        np.multiply(A[0], cs1, out=jd[:2])
        np.multiply(rho_d, qd1, out=t)
        t *= 2.0
        np.multiply(t, cs1[1], out=u)
        jd[0] -= u
        np.multiply(t, cs1[0], out=u)
        jd[1] += u
        np.square(qd1, out=t)
        t *= rho
        np.multiply(t, cs1, out=t2)
        jd[:2] -= t2
        np.copyto(jd[2], A[1])
        # J qdd = a - Jdot qd, with J = Rz(q1) [[0, -z, -l3 s23], [rho, 0, 0], [0, rho, l3 c23]]
        r = a
        r -= jd
        r_rad, r_tan, det, qdd = self._r_rad, self._r_tan, self._det, self.qdd
        l3c23, l3s23 = kin.l3cs
        np.multiply(cs1[0], r[0], out=r_rad)
        np.multiply(cs1[1], r[1], out=t)
        r_rad += t
        np.multiply(cs1[0], r[1], out=r_tan)
        np.multiply(cs1[1], r[0], out=t)
        r_tan -= t
        np.divide(r_tan, rho, out=qdd[0])
        np.multiply(rho, l3s23, out=det)  # det [[-z, -l3 s23], [rho, l3 c23]]
        np.multiply(z, l3c23, out=t)
        det -= t
        np.multiply(l3c23, r_rad, out=qdd[1])
        np.multiply(l3s23, r[2], out=t)
        qdd[1] += t
        qdd[1] /= det
        np.multiply(rho, r_rad, out=qdd[2])
        np.multiply(z, r[2], out=t)
        qdd[2] += t
        qdd[2] /= det
        np.negative(qdd[2], out=qdd[2])
        # tau = M qdd + C qd + G + D + J^T (0, 0, -f_m), on the nominal model
        dyn, tau = self.dyn, self.tau
        dyn.terms(self.nominal, kin, qd)
        m11, m22, m23, m33 = dyn.m
        np.multiply(m11, qdd[0], out=tau[0])
        np.multiply(m22, qdd[1], out=tau[1])
        np.multiply(m23, qdd[2], out=t)
        tau[1] += t
        np.multiply(m23, qdd[1], out=tau[2])
        np.multiply(m33, qdd[2], out=t)
        tau[2] += t
        tau += dyn.bias
        np.multiply(rho, f_m, out=t)  # J[2] = (0, rho, l3 c23)
        tau[1] -= t
        np.multiply(l3c23, f_m, out=t)
        tau[2] -= t
        return tau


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
    if controller not in ("anfc", "ctm"):
        raise ValueError(f"controller {controller!r} is unknown: allowed anfc, ctm")
    if integrator not in ("semi_implicit_euler", "rk4"):
        raise ValueError(f"integrator {integrator!r} is unknown")
    dtype = p["radius"].dtype
    dt = dtype.type(dt)
    B = p["radius"].shape[0]
    p = {k: np.ascontiguousarray(v.T if v.ndim == 2 else v, dtype) for k, v in p.items()}
    q, qd = initial_state(p)
    q_new, qd_new = np.empty_like(q), np.empty_like(qd)

    # the plant: constants before the change, switched to those after where change_time has come
    nominal = _constants(p)
    changed = _constants(_plant_after_change(p))
    plant = {k: v.copy() for k, v in nominal.items()}
    changes = sorted(set(p["change_time"].tolist()))  # the times at which some scenario changes
    after = np.zeros(B, bool)

    kin, dyn = _Kinematics(B, dtype), _Dynamics(B, dtype)
    arm, ref = _Plant(dyn, B, dtype), _Reference(p, B, dtype)
    ctrl = (
        _Anfc(gains, B, dtype, dt) if controller == "anfc" else _Ctm(gains, nominal, dyn, B, dtype)
    )
    if noise is not None:
        noise = np.asarray(noise, dtype)
        # (n_steps, 4, 1) or (n_steps, 4, B): step i's sample rows broadcast against (B,)
        noise = (
            noise[:, :, None] if noise.ndim == 2 else np.ascontiguousarray(noise.transpose(0, 2, 1))
        )
        angle_noise = p["noise"] * p["angle_noise_scale"]
        force_noise = p["noise"] * p["force"]
        kin_m, q_m, f_m = _Kinematics(B, dtype), np.empty_like(q), np.empty(B, dtype)
    if integrator == "rk4":
        kin_s, acc = _Kinematics(B, dtype), np.empty_like(q)
        q_s, qd_s, sum_qd, sum_a = (np.empty_like(q) for _ in range(4))
        half, sixth = dt / 2, dt / 6
    acc1 = np.empty_like(q)

    def e(*shape: int) -> np.ndarray:
        return np.zeros(shape + (B,), dtype)

    sum_pos, max_pos, sum_f, max_f, n_win, n_lost, peak = (e() for _ in range(7))
    tau_max, check, pos_err, force_err, tmp, t2, t3 = e(), e(), e(), e(), e(), e(2), e(3)
    alive, wgt = np.ones(B, bool), np.ones(B, dtype)
    ok, keep, b = (np.zeros(B, bool) for _ in range(3))
    t_div = np.full(B, np.inf, dtype)

    with np.errstate(invalid="ignore"):
        for i in range(n_steps):
            t = dtype.type(i) * dt
            if changes and t >= changes[0]:
                np.greater_equal(t, p["change_time"], out=after)
                for k, v in plant.items():
                    np.copyto(v, changed[k], where=after)
                while changes and t >= changes[0]:
                    changes.pop(0)
            kin.update(plant, q, qd)
            kin.forces(plant)
            if noise is not None:
                n = noise[i]
                np.multiply(angle_noise, n[:3], out=q_m)
                q_m += q
                np.multiply(force_noise, n[3], out=f_m)
                f_m += kin.f_e
                kin_m.update(nominal, q_m, qd)
                sensed = kin_m
            else:
                f_m, sensed = kin.f_e, kin
            ref.at(t)
            if controller == "anfc":
                tau = ctrl.torque(sensed, f_m, ref)
            else:
                tau = ctrl.torque(sensed, qd, f_m, ref)
            if integrator == "semi_implicit_euler":
                arm.acceleration(plant, kin, qd, tau, acc1, implicit_dt=dt)
                np.multiply(acc1, dt, out=qd_new)
                qd_new += qd
                np.multiply(qd_new, dt, out=q_new)
                q_new += q
            else:  # rk4: x_{i+1} = x + dt/6 (k1 + 2 k2 + 2 k3 + k4), the stages on kin_s
                arm.acceleration(plant, kin, qd, tau, acc1)
                np.copyto(sum_qd, qd)
                np.copyto(sum_a, acc1)
                np.copyto(qd_s, qd)
                np.copyto(acc, acc1)
                for h, wt in ((half, 2.0), (half, 2.0), (dt, 1.0)):
                    np.multiply(qd_s, h, out=q_s)
                    q_s += q
                    np.multiply(acc, h, out=qd_s)
                    qd_s += qd
                    kin_s.update(plant, q_s, qd_s)
                    kin_s.forces(plant)
                    arm.acceleration(plant, kin_s, qd_s, tau, acc)
                    np.multiply(qd_s, wt, out=t3)
                    sum_qd += t3
                    np.multiply(acc, wt, out=t3)
                    sum_a += t3
                sum_qd *= sixth
                np.add(q, sum_qd, out=q_new)
                sum_a *= sixth
                np.add(qd, sum_a, out=qd_new)

            # divergence: non-finite or runaway, then the state is frozen
            np.abs(tau, out=t3)
            np.maximum.reduce(t3, axis=0, out=tau_max)
            # a sum of finite numbers is finite unless it overflows: the exact test only then
            np.add.reduce(q_new, axis=0, out=check)
            np.add.reduce(qd_new, axis=0, out=tmp)
            check += tmp
            for leaf in ctrl.leaves():
                if leaf.ndim > 1:
                    np.add.reduce(leaf, axis=tuple(range(leaf.ndim - 1)), out=tmp)
                    check += tmp
                else:
                    check += leaf
            np.isfinite(check, out=ok)
            if not ok.all():
                ok[:] = True  # (allocates, but only on a step where some sum is not finite)
                for leaf in (q_new, qd_new, *ctrl.leaves()):
                    ok &= np.isfinite(leaf.reshape(-1, B)).all(axis=0)
            np.abs(qd_new, out=t3)
            np.maximum.reduce(t3, axis=0, out=tmp)
            np.less(tmp, RUNAWAY["joint_rate"], out=b)
            ok &= b
            np.greater(kin.x[2], -RUNAWAY["penetration"], out=b)  # -x3 < 0.2
            ok &= b
            np.less(tau_max, RUNAWAY["torque"], out=b)
            ok &= b
            np.logical_and(ok, alive, out=keep)
            keep_all = bool(keep.all())
            if keep_all:
                q, q_new, qd, qd_new = q_new, q, qd_new, qd
                ctrl.accept(None)
            else:
                np.copyto(q, q_new, where=keep)
                np.copyto(qd, qd_new, where=keep)
                ctrl.accept(keep)
                np.logical_not(ok, out=b)
                b &= alive
                np.copyto(t_div, t, where=b)
                np.copyto(alive, keep)
                np.copyto(wgt, alive)
            # metrics over t >= transient, before any divergence
            all_alive = keep_all or alive.all()
            if t >= transient:
                np.subtract(kin.x[:2], ref.x_d, out=t2)
                np.square(t2, out=t2)
                np.add(t2[0], t2[1], out=pos_err)
                np.sqrt(pos_err, out=pos_err)
                np.subtract(kin.f_e, ref.f_d, out=force_err)
                np.square(pos_err, out=tmp)
                tmp *= wgt
                sum_pos += tmp
                np.square(force_err, out=tmp)
                tmp *= wgt
                sum_f += tmp
                np.abs(force_err, out=force_err)
                n_win += wgt
                np.less_equal(kin.f_e, 0.0, out=b)
                if b.any():  # (wgt * b would cast b through a hidden buffer)
                    np.add(n_lost, wgt, out=n_lost, where=b)
                if all_alive:
                    np.maximum(max_pos, pos_err, out=max_pos)
                    np.maximum(max_f, force_err, out=max_f)
                else:
                    np.maximum(max_pos, pos_err, out=tmp)
                    np.copyto(max_pos, tmp, where=alive)
                    np.maximum(max_f, force_err, out=tmp)
                    np.copyto(max_f, tmp, where=alive)
            if all_alive:
                np.maximum(peak, tau_max, out=peak)
            else:
                np.maximum(peak, tau_max, out=tmp)
                np.copyto(peak, tmp, where=alive)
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
