"""Fitting plant parameters to logs: multiple shooting, Levenberg-Marquardt, how sure.

The problem. Each log (`anfc_jax.identify.logs.Log`) is cut into segments of `segment_steps`
steps (default 100: benchmarks/identify_segments.py measured 20, 50, 100 and 200). Each
segment restarts from its own start state (q, qd), fitted with the parameters (multiple
shooting); its first guess is a local quadratic fit of the log's angles over +-`smooth_steps`
rows (qd from the log's own rates if it has them). The plant model is driven open loop by the
logged torques under `lax.scan`, `vmap`ped over the segments (and over the logs in
`identify_each`). The residuals are predicted minus measured joint angles (the segment's first
row and the rows after each step) and force (the rows at each step, plus the fitted sensor
bias), each divided by its noise level (the sidecar's ``noise``, else estimated from the second
differences of the channel). The plant model is a `PlantModel`: a step function of the
parameter values, so the fitting code does not know the arm; `paper_plant` is the paper's arm
on its surface through `anfc_jax.plant.contact` and `anfc_jax.plant.integrate`, the functions
of the closed loop.

The fit. Positive parameters are fitted as their logarithms, the others (``force_bias``) as
they are, and every parameter is clipped to its box (`PARAMETERS`, or the caller's bounds). The
Jacobian is `jax.jacfwd` of the residuals (forward mode: parameters are few); each
Levenberg-Marquardt iteration is one jitted call (residuals and Jacobian at the trial point) and the
damped normal equations are solved on the host in float64, in a short Python loop (iterations
are few), with the segments' start states eliminated block by block (a Schur complement: 6
unknowns a segment cost a 6 x 6 solve each, not a dense system). ``loss = "huber"`` reweights
the residuals at each iteration (iteratively reweighted least squares, threshold 1.345 robust
standard deviations) so outliers weigh less.

How sure. At the optimum: the Gauss-Newton covariance s^2 (J^T J)^-1 in the parametrisation
(s^2 the residual variance; the start states eliminated, so their uncertainty is in it), the
95% intervals theta +- 1.96 sd mapped back (so a positive parameter's interval is positive and
asymmetric), the correlation matrix, the singular values of the column-scaled Jacobian with the
right singular vectors of the small ones named as parameter combinations (what the data cannot
see), and per channel the fit % (100 (1 - |r| / |y - mean y|)), the residual RMS against the
noise level and the lag-1 autocorrelation. A fit whose residuals are far above the noise
(`RMS_RATIO_LIMIT`) or strongly correlated (`WHITENESS_LIMIT`) is flagged not trustworthy, with
the reason.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.arm import ArmParams
from anfc_jax.identify.logs import SURFACE_PARAMETERS, Log, parameter_values
from anfc_jax.plant import PlantState, contact, integrate
from anfc_jax.surface import SurfaceParams
from anfc_jax.validate import check_choice, check_int

Array = jax.Array


class Parameter(NamedTuple):
    """A fittable parameter: positive ones are fitted as their logarithm; [lo, hi] its box."""

    name: str
    positive: bool
    lo: float
    hi: float
    doc: str


PARAMETERS: dict[str, Parameter] = {p.name: p for p in [
    Parameter("stiffness", True, 10.0, 1e8, "surface stiffness k_e of eq. (8), N/m"),
    Parameter("damping", True, 1e-3, 1e5, "surface damping b_e of eq. (8), N s/m"),
    Parameter("g0", True, 1e-4, 10.0, "Stribeck g0 of eq. (9): Coulomb level"),
    Parameter("g1", True, 1e-4, 10.0, "Stribeck g1 of eq. (9): stiction peak"),
    Parameter("g2", True, 1e-4, 10.0, "Stribeck g2 of eq. (9): viscous-like rise"),
    Parameter("b1", True, 1e-3, 1e4, "Stribeck b1 of eq. (9): stiction decay, s/m"),
    Parameter("b2", True, 1e-3, 1e4, "Stribeck b2 of eq. (9): rise rate, s/m"),
    Parameter("mass_factor", True, 0.05, 20.0, "factor on the link masses m1, m2, m3"),
    *(Parameter(f"viscous{j}", True, 1e-4, 1e4, f"joint {j} viscous friction, N m s/rad")
      for j in (1, 2, 3)),
    *(Parameter(f"coulomb{j}", True, 1e-4, 1e4, f"joint {j} Coulomb friction, N m")
      for j in (1, 2, 3)),
    Parameter("force_bias", False, -1e3, 1e3, "the force sensor's bias, N"),
]}  # fmt: skip
DEFAULT_PARAMS = ("stiffness", "damping", "g0", "mass_factor", "force_bias")
LOSSES = ("l2", "huber")
JACOBIANS = ("forward", "central")
CHANNELS = ("q1", "q2", "q3", "f_e")
HUBER_K = 1.345  # robust standard deviations
RMS_RATIO_LIMIT = 3.0  # residual RMS / noise level above which a channel is not explained
WHITENESS_LIMIT = 0.5  # |lag-1 autocorrelation| of a channel's residuals
SMALL_SINGULAR = 1e-2  # relative singular value of the scaled Jacobian: direction not seen
Z95 = 1.959963984540054

# A step of the plant: (values by parameter name, q (3,), qd (3,), tau (3,), dt) ->
# (q after the step, qd after the step, the force sensor's prediction at (q, qd)).
StepFn = Callable[[dict[str, Array], Array, Array, Array, Array], tuple[Array, Array, Array]]


class PlantModel(NamedTuple):
    """What the fit needs of a plant: the nominal value of every parameter it knows and its
    step function (`StepFn`); parameters not fitted stay at their nominal values."""

    nominal: dict[str, float]
    step: StepFn


def paper_plant(meta: dict[str, Any], integrator: str = "semi_implicit_euler") -> PlantModel:
    """The paper's arm on its surface (`anfc_jax.plant.contact`, `anfc_jax.plant.integrate`)
    with the sidecar's nominal arm and surface; every `PARAMETERS` name is known."""
    arm0, surf0 = ArmParams(**meta["arm"]), SurfaceParams(**meta["surface"])
    nominal = parameter_values(arm0, surf0)

    def step(values, q, qd, tau, dt):
        surf = dataclasses.replace(surf0, **{k: values[k] for k in SURFACE_PARAMETERS})
        visc = jnp.stack([values[f"viscous{j}"] for j in (1, 2, 3)])
        coul = jnp.stack([values[f"coulomb{j}"] for j in (1, 2, 3)])
        m = values["mass_factor"]
        arm = dataclasses.replace(arm0, m1=arm0.m1 * m, m2=arm0.m2 * m, m3=arm0.m3 * m,
                                  joint_viscous=visc, joint_coulomb=coul)  # fmt: skip
        qt, qdt, taut = (tuple(a[j] for j in range(3)) for a in (q, qd, tau))
        con = contact(arm, surf, qt, qdt)
        new = integrate(integrator, arm, surf, PlantState(q=qt, qd=qdt), taut, dt, con)
        return jnp.stack(new.q), jnp.stack(new.qd), con.f_e + values["force_bias"]

    return PlantModel(nominal=nominal, step=step)


# ------------------------------------------------------------------------------ segments


class Segments(NamedTuple):
    """The segments of one or more logs (S segments of L steps): the first guesses of the start
    states q0, qd0 (S, 3), torques tau (S, L, 3), measured angles at the start and after each
    step q (S, L + 1, 3), measured force at each step f (S, L)."""

    q0: np.ndarray
    qd0: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    f: np.ndarray


def _local_fit(t: np.ndarray, y: np.ndarray, k: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = max(0, k - h), min(len(t), k + h + 1)
    tt = t[lo:hi] - t[k]
    a = np.stack([np.ones_like(tt), tt, tt**2], axis=1)
    coef = np.linalg.lstsq(a, y[lo:hi], rcond=None)[0]
    return coef[0], coef[1]


def segments_of(log: Log, segment_steps: int, smooth_steps: int) -> Segments:
    """Cut `log` into (len - 1) // segment_steps segments (`Segments`)."""
    n_seg = (len(log.t) - 1) // segment_steps
    if n_seg < 1:
        raise ValueError(f"{log.name}: {len(log.t)} rows is too short for segments of "
                         f"{segment_steps} steps: allowed at least segment_steps + 1 = "
                         f"{segment_steps + 1} rows")  # fmt: skip
    starts = np.arange(n_seg) * segment_steps
    q = np.unwrap(log.q, axis=0)  # an angle wrapped at +-pi (a waist that turns) is continuous
    q0, qd0 = zip(*(_local_fit(log.t, q, int(k), smooth_steps) for k in starts), strict=True)
    qd0 = np.stack(qd0) if log.qd is None else log.qd[starts]
    idx = starts[:, None] + np.arange(segment_steps)[None, :]
    return Segments(q0=np.stack(q0), qd0=np.asarray(qd0), tau=log.tau[idx],
                    q=q[np.concatenate([idx[:, :1], idx + 1], axis=1)],
                    f=log.f_e[idx])  # fmt: skip


def noise_levels(log: Log) -> np.ndarray:
    """The noise standard deviations of q1, q2, q3 (rad) and f_e (N): the sidecar's, else the
    RMS of the channel's second differences / sqrt(6) (white noise on a smooth signal)."""
    noise = log.meta.get("noise")
    if noise is not None and noise.get("q", 0) > 0 and noise.get("f_e", 0) > 0:
        return np.array([noise["q"]] * 3 + [noise["f_e"]], np.float64)
    ys = [log.q[:, j] for j in range(3)] + [log.f_e]
    est = np.array([np.sqrt(np.mean(np.diff(y, 2) ** 2) / 6.0) for y in ys])
    return np.maximum(est, [1e-6, 1e-6, 1e-6, 1e-3])


# ----------------------------------------------------------------------------- the problem


@dataclasses.dataclass
class Problem:
    """A least-squares problem of N independent fits (N = 1 for `identify`), each in the
    parameters theta (P,) and the start states x0 (S, 6) of its S segments.

    `rj(theta, x0)` takes theta (N, P) in the parametrisation and x0 (N, S, 6) and returns the
    scaled residuals (N, S, R_s) and their Jacobians in theta (N, S, R_s, P) and in the
    segment's own start state (N, S, R_s, 6), one jitted call; `values(theta)` maps theta back.
    """

    names: tuple[str, ...]
    positive: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    theta0: np.ndarray
    x0: np.ndarray
    program: Callable[..., Any]
    sigma: np.ndarray  # (N, 4)
    segments: Segments  # leading axis N
    n_logs: int

    def rj(self, theta: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r (N, S, R_s), J_theta (N, S, R_s, P), J_x0 (N, S, R_s, 6)) at theta, x0."""
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
        seg = self.segments
        data = tuple(jnp.asarray(a, dtype) for a in (seg.tau, seg.q, seg.f))
        (jt, jx), r = self.program(jnp.asarray(theta, dtype), jnp.asarray(x0, dtype), *data,
                                   jnp.asarray(self.sigma, dtype))  # fmt: skip
        return tuple(np.asarray(a, np.float64) for a in (r, jt, jx))

    def values(self, theta: np.ndarray) -> np.ndarray:
        """Parameter values of theta (elementwise exp of the positive ones; inf beyond float64:
        the bound of an interval the data do not close)."""
        with np.errstate(over="ignore"):
            return np.where(self.positive, np.exp(np.where(self.positive, theta, 0.0)), theta)


def _to_theta(names: Sequence[str], v: np.ndarray) -> np.ndarray:
    pos = np.array([PARAMETERS[n].positive for n in names])
    return np.where(pos, np.log(np.where(pos, v, 1.0)), v)


def _check_params(params: Sequence[str], model: PlantModel) -> tuple[str, ...]:
    params = (params,) if isinstance(params, str) else tuple(params)
    if not params:
        raise ValueError(f"params is empty: allowed a list of {', '.join(model.nominal)}")
    for p in params:
        if p not in PARAMETERS or p not in model.nominal:
            raise ValueError(f"params: {p!r} is unknown: allowed {', '.join(model.nominal)}")
    if len(set(params)) != len(params):
        raise ValueError(f"params {list(params)} names a parameter twice")
    return params


def _program(model: PlantModel, names: tuple[str, ...], dt: float, dtype: Any,
             jacobian: str = "forward") -> Callable:  # fmt: skip
    """The jitted residuals and Jacobians of every fit (N) and segment (S): (theta (N, P),
    x0 (N, S, 6), tau, q, f, sigma (N, 4)) -> ((J_theta, J_x0), r); `jacobian` "forward"
    (`jax.jacfwd`) or "central" (central differences, every perturbation of theta and of the
    start states in one batched rollout, as a finite-difference identifier would)."""
    positive = np.array([PARAMETERS[n].positive for n in names])
    fixed = {k: v for k, v in model.nominal.items() if k not in names}

    def one(theta, x0, tau, q_m, f_m, sig):
        vals = jnp.where(positive, jnp.exp(jnp.where(positive, theta, 0.0)), theta)
        values = {**{k: jnp.asarray(v, dtype) for k, v in fixed.items()},
                  **{n: vals[i] for i, n in enumerate(names)}}  # fmt: skip

        def body(c, tau_j):
            q, qd, f = model.step(values, c[0], c[1], tau_j, jnp.asarray(dt, dtype))
            return (q, qd), (q, f)

        q_p, f_p = jax.lax.scan(body, (x0[:3], x0[3:]), tau)[1]
        q_p = jnp.concatenate([x0[None, :3], q_p])
        r = jnp.concatenate([((q_p - q_m) / sig[:3]).reshape(-1), (f_p - f_m) / sig[3]])
        return r, r

    if jacobian == "forward":
        jac = jax.jacfwd(one, argnums=(0, 1), has_aux=True)
        per_seg = jax.vmap(jac, in_axes=(None, 0, 0, 0, 0, None))
        return jax.jit(jax.vmap(per_seg))
    n_p = len(names)
    eye = jnp.eye(n_p + 6, dtype=dtype)
    h = 1e-6 if dtype == jnp.float64 else 1e-3

    def central(theta, x0, tau, q_m, f_m, sig):
        res = jax.vmap(lambda th, x: one(th, x, tau, q_m, f_m, sig)[0])
        d = jnp.concatenate([eye, -eye]) * h  # (2 (P + 6), P + 6)
        r_all = res(theta + d[:, :n_p], x0 + d[:, n_p:])
        jcols = (r_all[: n_p + 6] - r_all[n_p + 6:]) / (2 * h)  # (P + 6, R_s)
        return (jcols[:n_p].T, jcols[n_p:].T), one(theta, x0, tau, q_m, f_m, sig)[0]

    per_seg = jax.vmap(central, in_axes=(None, 0, 0, 0, 0, None))
    return jax.jit(jax.vmap(per_seg))


@functools.lru_cache(maxsize=16)
def _paper_program(arm: str, surface: str, integrator: str, names: tuple[str, ...], dt: float,
                   x64: bool, jacobian: str) -> Callable:  # fmt: skip
    meta = {"arm": json.loads(arm), "surface": json.loads(surface)}
    return _program(paper_plant(meta, integrator), names, dt, jnp.float64 if x64 else jnp.float32,
                    jacobian)


def build_problem(groups: Sequence[Sequence[Log]], params: Sequence[str], *,
                  segment_steps: int = 100, smooth_steps: int = 10,
                  integrator: str = "semi_implicit_euler", initial: dict[str, float] | None = None,
                  bounds: dict[str, tuple[float, float]] | None = None,
                  model: PlantModel | None = None, jacobian: str = "forward"
                  ) -> Problem:  # fmt: skip
    """The `Problem` of fitting one parameter set to each group of logs (every group cut into
    the same number of segments; the logs of a group share the sampling period and nominal
    plant); `jacobian`: "forward" (autodiff) or "central" (finite differences)."""
    check_choice("jacobian", jacobian, JACOBIANS)
    first = groups[0][0]
    paper = model is None
    model = paper_plant(first.meta, integrator) if paper else model
    names = _check_params(params, model)
    dt = first.dt
    for g in groups:
        for log in g:
            for key in ("sampling_period", "arm", "surface"):
                if log.meta[key] != first.meta[key]:
                    raise ValueError(f"{log.name}: sidecar {key} differs from {first.name}'s: "
                                     "allowed one nominal plant and sampling period per fit")
    segs, sigmas = [], []
    for g in groups:
        parts = [segments_of(log, segment_steps, smooth_steps) for log in g]
        segs.append(Segments(*(np.concatenate(a) for a in zip(*parts, strict=True))))
        sigmas.append(np.mean([noise_levels(log) for log in g], axis=0))
    if len({s.q0.shape[0] for s in segs}) != 1:
        raise ValueError("identify_each: every log must give the same number of segments "
                         "(logs of equal length)")  # fmt: skip
    seg = Segments(*(np.stack(a) for a in zip(*segs, strict=True)))
    sigma = np.stack(sigmas)
    start = dict(model.nominal, **(initial or {}))
    for k in initial or {}:
        if k not in names:
            raise ValueError(f"initial.{k}: not a fitted parameter: allowed {', '.join(names)}")
    box = {n: (PARAMETERS[n].lo, PARAMETERS[n].hi) for n in names}
    for k, v in (bounds or {}).items():
        if k not in names:
            raise ValueError(f"bounds.{k}: not a fitted parameter: allowed {', '.join(names)}")
        box[k] = tuple(float(x) for x in v)
    for n, (lo, hi) in box.items():
        if not lo < hi or (PARAMETERS[n].positive and lo <= 0):
            raise ValueError(f"bounds.{n} = [{lo:g}, {hi:g}]: allowed lo < hi"
                             + (", lo > 0" if PARAMETERS[n].positive else ""))  # fmt: skip
        if not lo <= start[n] <= hi:
            raise ValueError(f"initial.{n} = {start[n]:g} is out of range: allowed "
                             f"[{lo:g}, {hi:g}]")  # fmt: skip
    positive = np.array([PARAMETERS[n].positive for n in names])
    lo = _to_theta(names, np.array([box[n][0] for n in names]))
    hi = _to_theta(names, np.array([box[n][1] for n in names]))
    theta0 = np.tile(_to_theta(names, np.array([start[n] for n in names])), (len(groups), 1))
    x0 = np.concatenate([seg.q0, seg.qd0], axis=-1)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    if paper:  # one compiled program per nominal plant, parameter set and shape
        batched = _paper_program(json.dumps(first.meta["arm"], sort_keys=True),
                                 json.dumps(first.meta["surface"], sort_keys=True), integrator,
                                 names, dt, jax.config.jax_enable_x64, jacobian)  # fmt: skip
    else:
        batched = _program(model, names, dt, dtype, jacobian)
    return Problem(names=names, positive=positive, lo=lo, hi=hi, theta0=theta0, x0=x0,
                   program=batched, sigma=sigma, segments=seg, n_logs=len(groups))  # fmt: skip


# ------------------------------------------------------------------------ the LM iteration


def _scale(r: np.ndarray) -> np.ndarray:
    """Robust standard deviation of each fit's residuals (1.4826 MAD), shape (N,)."""
    flat = r.reshape(r.shape[0], -1)
    return np.maximum(1.4826 * np.median(np.abs(flat), axis=-1), 1e-12)


def _weights(r: np.ndarray, loss: str, s: np.ndarray) -> np.ndarray:
    if loss == "l2":
        return np.ones_like(r)
    a = np.abs(r) / (HUBER_K * s.reshape((-1,) + (1,) * (r.ndim - 1)))
    return np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-300))


def _cost(r: np.ndarray, loss: str, s: np.ndarray) -> np.ndarray:
    flat = r.reshape(r.shape[0], -1)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged trial: inf, rejected
        if loss == "l2":
            out = 0.5 * np.sum(flat**2, axis=-1)
        else:
            c = HUBER_K * s[:, None]
            a = np.abs(flat)
            out = np.sum(np.where(a <= c, 0.5 * flat**2, c * a - 0.5 * c**2), axis=-1)
    return np.where(np.all(np.isfinite(flat), axis=-1), out, np.inf)


class Normal(NamedTuple):
    """The normal equations with the segments' start states eliminated (Schur complement):
    reduced (N, P, P) and its right-hand side (N, P), and the blocks to back-substitute."""

    reduced: np.ndarray
    rhs: np.ndarray
    a_tx: np.ndarray
    a_xx: np.ndarray
    g_x: np.ndarray


def normal_equations(r: np.ndarray, jt: np.ndarray, jx: np.ndarray, w: np.ndarray,
                     lam: np.ndarray | float = 0.0) -> Normal:  # fmt: skip
    """`Normal` of the weighted residuals, with Marquardt's damping lam (N,) on the
    diagonals."""
    lam = np.broadcast_to(np.asarray(lam, np.float64), (r.shape[0],))
    sw = np.sqrt(w)
    jt, jx, r = jt * sw[..., None], jx * sw[..., None], r * sw
    a_tt = np.einsum("nsrp,nsrq->npq", jt, jt)
    a_tx = np.einsum("nsrp,nsrq->nspq", jt, jx)
    a_xx = np.einsum("nsrp,nsrq->nspq", jx, jx)
    g_t = np.einsum("nsrp,nsr->np", jt, r)
    g_x = np.einsum("nsrp,nsr->nsp", jx, r)
    eye_p, eye_x = np.eye(a_tt.shape[-1]), np.eye(6)
    a_tt = a_tt + lam[:, None, None] * (np.einsum("npp->np", a_tt)[..., None] * eye_p) \
        + 1e-12 * eye_p  # fmt: skip
    a_xx = a_xx + lam[:, None, None, None] * (np.einsum("nspp->nsp", a_xx)[..., None] * eye_x) \
        + 1e-12 * eye_x  # fmt: skip
    inv_xt = np.linalg.solve(a_xx, np.swapaxes(a_tx, -1, -2))  # (N, S, 6, P)
    inv_g = np.linalg.solve(a_xx, g_x[..., None])[..., 0]  # (N, S, 6)
    reduced = a_tt - np.einsum("nspx,nsxq->npq", a_tx, inv_xt)
    rhs = g_t - np.einsum("nspx,nsx->np", a_tx, inv_g)
    return Normal(reduced, rhs, a_tx, a_xx, g_x)


def levenberg_marquardt(problem: Problem, loss: str = "l2", max_iterations: int = 30,
                        tol: float = 1e-6) -> dict[str, Any]:  # fmt: skip
    """Minimise each of the problem's N fits from `problem.theta0` and the segments' first
    guesses (module docstring). Returns theta (N, P), x0 (N, S, 6), r (N, S, R_s), jt, jx,
    weights, iterations, converged (N,: the cost settled, or no step decreases it) and wall
    time."""
    t0 = time.perf_counter()
    theta = problem.theta0.astype(np.float64).copy()
    x0 = problem.x0.astype(np.float64).copy()
    r, jt, jx = problem.rj(theta, x0)
    t_first = time.perf_counter() - t0  # the first call compiles
    n = theta.shape[0]
    lam = np.full(n, 1e-3)
    done = np.zeros(n, bool)
    iters = 0
    for iters in range(1, max_iterations + 1):  # noqa: B007 (the count is returned)
        s = _scale(r)
        ne = normal_equations(r, jt, jx, _weights(r, loss, s), lam)
        d_t = np.linalg.solve(ne.reduced, -ne.rhs[..., None])[..., 0]
        d_x = np.linalg.solve(ne.a_xx, (-ne.g_x - np.einsum("nspx,np->nsx", ne.a_tx, d_t))
                              [..., None])[..., 0]  # fmt: skip
        trial = np.clip(theta + d_t, problem.lo, problem.hi)
        trial = np.where(done[:, None], theta, trial)
        x_trial = np.where(done[:, None, None], x0, x0 + d_x)
        r2, jt2, jx2 = problem.rj(trial, x_trial)
        c_old, c_new = _cost(r, loss, s), _cost(r2, loss, s)
        ok = (c_new < c_old) & ~done
        rel = (c_old - c_new) / np.maximum(c_old, 1e-300)
        theta = np.where(ok[:, None], trial, theta)
        x0 = np.where(ok[:, None, None], x_trial, x0)
        r = np.where(ok[:, None, None], r2, r)
        jt = np.where(ok[:, None, None, None], jt2, jt)
        jx = np.where(ok[:, None, None, None], jx2, jx)
        lam = np.where(ok, lam / 3.0, lam * 4.0)
        done |= (ok & (rel < tol)) | (lam > 1e10)
        if done.all():
            break
    s = _scale(r)
    return {"theta": theta, "x0": x0, "r": r, "jt": jt, "jx": jx,
            "weights": _weights(r, loss, s), "iterations": iters, "converged": done,
            "first_call_seconds": t_first,
            "seconds": time.perf_counter() - t0}  # fmt: skip


# ---------------------------------------------------------------------------- how sure


def _combination(names: Sequence[str], positive: np.ndarray, v: np.ndarray) -> str:
    order = np.argsort(-np.abs(v))
    terms = []
    for i in order:
        if abs(v[i]) < 0.1:
            break
        name = f"log({names[i]})" if positive[i] else names[i]
        terms.append(f"{'-' if v[i] < 0 else '+'} {abs(v[i]):.2f} {name}")
    text = " ".join(terms)
    return text[2:] if text.startswith("+ ") else text


def uncertainty(problem: Problem, fit: dict[str, Any], i: int = 0) -> dict[str, Any]:
    """The `result` dict of fit i: values, 95% intervals, correlation, unseen directions and
    the residual checks (module docstring)."""
    names, pos = problem.names, problem.positive
    sel = slice(i, i + 1)
    theta, r, w = fit["theta"][i], fit["r"][sel], fit["weights"][sel]
    ne = normal_equations(r, fit["jt"][sel], fit["jx"][sel], w)
    info = ne.reduced[0]  # the information on theta, the start states eliminated
    n_p = len(names)
    n_r = r.size
    dof = max(n_r - n_p - 6 * r.shape[1], 1)
    s2 = float(np.sum(w * r**2) / dof)
    cov = s2 * np.linalg.pinv(info)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    corr = cov / np.maximum(np.outer(sd, sd), 1e-300)
    at_bound = (np.isclose(theta, problem.lo) | np.isclose(theta, problem.hi))
    vals = problem.values(theta)
    lo_v, hi_v = problem.values(theta - Z95 * sd), problem.values(theta + Z95 * sd)
    col = np.sqrt(np.maximum(np.diag(info), 0.0))
    scaled = info / np.maximum(np.outer(col, col), 1e-300)
    ev, vecs = np.linalg.eigh(scaled)
    sv = np.sqrt(np.maximum(ev[::-1], 0.0))
    vt = vecs[:, ::-1].T
    rel = sv / max(sv[0], 1e-300)
    unseen = [{"relative_singular_value": float(rel[k]),
               "combination": _combination(names, pos, vt[k])}
              for k in range(len(sv)) if rel[k] < SMALL_SINGULAR]  # fmt: skip
    r = r[0]
    # residual checks per channel, in the channel's units
    seg = Segments(*(a[i] for a in problem.segments))
    l_n = seg.f.shape[1]
    sig = problem.sigma[i]
    rq = r[:, : (l_n + 1) * 3].reshape(-1, l_n + 1, 3) * sig[:3]
    rf = r[:, (l_n + 1) * 3:] * sig[3]
    channels, warnings = {}, []
    for c, res, y, sg in [(f"q{j + 1}", rq[..., j], seg.q[..., j], sig[j]) for j in range(3)] \
            + [("f_e", rf, seg.f, sig[3])]:  # fmt: skip
        spread = np.linalg.norm(y - y.mean())
        fit_pct = 100.0 * (1.0 - np.linalg.norm(res) / max(spread, 1e-300))
        rc = res - res.mean(axis=1, keepdims=True)
        lag1 = float(np.sum(rc[:, 1:] * rc[:, :-1]) / max(np.sum(rc**2), 1e-300))
        rms = float(np.sqrt(np.mean(res**2)))
        channels[c] = {"fit_percent": float(fit_pct), "rms": rms, "noise": float(sg),
                       "rms_over_noise": rms / float(sg), "lag1_autocorrelation": lag1}  # fmt: skip
        if rms / sg > RMS_RATIO_LIMIT:
            warnings.append(f"{c}: residual RMS {rms:.3g} is {rms / sg:.1f} times the noise "
                            f"level {sg:.3g}: the model does not explain this channel")
        if abs(lag1) > WHITENESS_LIMIT:
            warnings.append(f"{c}: residual lag-1 autocorrelation {lag1:.2f}: not white "
                            "(unmodelled dynamics or wrong noise levels)")  # fmt: skip
    if not fit["converged"][i]:
        warnings.append(f"the fit stopped at max_iterations = {fit['iterations']} before the "
                        "cost settled (relative decrease >= 1e-6): raise max_iterations")
    for k in np.flatnonzero(at_bound):
        warnings.append(f"{names[k]} stopped at its bound: its interval is not to be trusted")
    for d in unseen:
        warnings.append(f"the data hardly see {d['combination']} (relative singular value "
                        f"{d['relative_singular_value']:.1e})")  # fmt: skip
    params = {
        n: {"value": float(vals[k]), "low95": float(lo_v[k]), "high95": float(hi_v[k]),
            "parametrisation": "log" if pos[k] else "linear", "sd_parametrised": float(sd[k]),
            "at_bound": bool(at_bound[k])}
        for k, n in enumerate(names)
    }  # fmt: skip
    bad_fit = any(w.split(":")[0] in CHANNELS for w in warnings)  # not at the noise, not white
    return {"parameters": params, "names": list(names), "correlation": corr.tolist(),
            "covariance_parametrised": cov.tolist(),
            "singular_values_relative": rel.tolist(), "unseen": unseen, "channels": channels,
            "residual_variance": s2, "n_residuals": int(n_r), "iterations": fit["iterations"],
            "seconds": fit["seconds"], "first_call_seconds": fit["first_call_seconds"],
            "converged": bool(fit["converged"][i]), "trustworthy": not (bad_fit or at_bound.any()),
            "warnings": warnings}  # fmt: skip


# --------------------------------------------------------------------------- entry points


def _as_logs(logs: Log | Sequence[Log]) -> list[Log]:
    logs = [logs] if isinstance(logs, Log) else list(logs)
    if not logs:
        raise ValueError("logs is empty: allowed one or more logs")
    return logs


def _check_options(segment_steps: int, smooth_steps: int, loss: str, max_iterations: int) -> None:
    check_int("segment_steps", segment_steps, 2, 100000)
    check_int("smooth_steps", smooth_steps, 2, 10000)
    check_choice("loss", loss, LOSSES)
    check_int("max_iterations", max_iterations, 1, 1000)


def identify(logs: Log | Sequence[Log], params: Sequence[str] = DEFAULT_PARAMS, *,
             segment_steps: int = 100, smooth_steps: int = 10, loss: str = "l2",
             max_iterations: int = 30, integrator: str = "semi_implicit_euler",
             initial: dict[str, float] | None = None,
             bounds: dict[str, tuple[float, float]] | None = None,
             model: PlantModel | None = None, jacobian: str = "forward"
             ) -> dict[str, Any]:  # fmt: skip
    """Fit `params` (`PARAMETERS` names) to all `logs` at once (one parameter set); returns
    the `uncertainty` result dict plus the options. `initial`: start values (default the
    sidecar's nominal plant, bias 0); `bounds`: boxes replacing `PARAMETERS`' own; `model`: a
    `PlantModel` (default `paper_plant` of the first log's sidecar); `jacobian`: "forward"
    (`jax.jacfwd`) or "central" (finite differences, for comparison)."""
    logs = _as_logs(logs)
    _check_options(segment_steps, smooth_steps, loss, max_iterations)
    for log in logs:
        if len(log.t) < segment_steps + 1:
            segments_of(log, segment_steps, smooth_steps)  # its ValueError
    prob = build_problem([logs], params, segment_steps=segment_steps, smooth_steps=smooth_steps,
                         integrator=integrator, initial=initial, bounds=bounds, model=model,
                         jacobian=jacobian)  # fmt: skip
    fit = levenberg_marquardt(prob, loss, max_iterations)
    out = uncertainty(prob, fit, 0)
    out.update(logs=[log.name for log in logs], segment_steps=segment_steps,
               smooth_steps=smooth_steps, loss=loss, integrator=integrator,
               n_segments=int(prob.segments.q0.shape[1]))  # fmt: skip
    return out


def identify_each(logs: Sequence[Log], params: Sequence[str] = DEFAULT_PARAMS, *,
                  segment_steps: int = 100, smooth_steps: int = 10, loss: str = "l2",
                  max_iterations: int = 30, integrator: str = "semi_implicit_euler",
                  initial: dict[str, float] | None = None,
                  bounds: dict[str, tuple[float, float]] | None = None,
                  model: PlantModel | None = None, jacobian: str = "forward"
                  ) -> list[dict[str, Any]]:  # fmt: skip
    """Fit `params` to each log on its own, all fits in one vmapped problem (logs of equal
    length); returns one `uncertainty` result per log."""
    logs = _as_logs(logs)
    _check_options(segment_steps, smooth_steps, loss, max_iterations)
    prob = build_problem([[log] for log in logs], params, segment_steps=segment_steps,
                         smooth_steps=smooth_steps, integrator=integrator, initial=initial,
                         bounds=bounds, model=model, jacobian=jacobian)  # fmt: skip
    fit = levenberg_marquardt(prob, loss, max_iterations)
    return [uncertainty(prob, fit, i) for i in range(len(logs))]


def bootstrap(logs: Log | Sequence[Log], params: Sequence[str] = DEFAULT_PARAMS, n: int = 100,
              seed: int = 0, **options: Any) -> dict[str, Any]:  # fmt: skip
    """A parametric bootstrap of `identify`: the fitted model's predictions on every segment plus
    fresh Gaussian noise at the noise levels, refitted n times in one vmapped problem (from the
    fit, start states included). Returns the fit (`identify`'s result) and, per parameter, the
    bootstrap's 2.5% and 97.5% quantiles and its standard deviation in the parametrisation, to
    set beside the covariance's."""
    check_int("n", n, 1)
    logs = _as_logs(logs)
    loss, max_it = options.pop("loss", "l2"), options.pop("max_iterations", 30)
    prob = build_problem([logs], params, **options)
    fit = levenberg_marquardt(prob, loss, max_it)
    result = uncertainty(prob, fit, 0)
    sig = prob.sigma[0]
    seg = Segments(*(a[0] for a in prob.segments))
    l_n = seg.f.shape[1]
    r = fit["r"][0]
    pred_q = seg.q - r[:, : (l_n + 1) * 3].reshape(-1, l_n + 1, 3) * sig[:3]
    pred_f = seg.f - r[:, (l_n + 1) * 3:] * sig[3]
    rng = np.random.default_rng(seed)
    new = Segments(q0=np.repeat(seg.q0[None], n, 0), qd0=np.repeat(seg.qd0[None], n, 0),
                   tau=np.repeat(seg.tau[None], n, 0),
                   q=pred_q[None] + sig[:3] * rng.standard_normal((n, *pred_q.shape)),
                   f=pred_f[None] + sig[3] * rng.standard_normal((n, *pred_f.shape)))  # fmt: skip
    boot = dataclasses.replace(prob, segments=new, sigma=np.repeat(prob.sigma, n, 0),
                               theta0=np.repeat(fit["theta"], n, 0),
                               x0=np.repeat(fit["x0"], n, 0), n_logs=n)  # fmt: skip
    refit = levenberg_marquardt(boot, loss, max_it)
    th = refit["theta"]
    vals = boot.values(th)
    result["bootstrap"] = {
        name: {"low95": float(np.quantile(vals[:, k], 0.025)),
               "high95": float(np.quantile(vals[:, k], 0.975)),
               "sd_parametrised": float(np.std(th[:, k], ddof=1))}
        for k, name in enumerate(prob.names)
    }  # fmt: skip
    result["bootstrap_n"] = n
    return result


def draw(result: dict[str, Any], n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n plants drawn from an `identify` result's fitted distribution: theta ~ N(theta_hat,
    covariance) in the fit's own parametrisation (log for positive parameters), mapped back;
    a dict of (n,) arrays by parameter name, for a sweep over the plants the data allow."""
    check_int("n", n, 1)
    names = result["names"]
    pos = np.array([result["parameters"][k]["parametrisation"] == "log" for k in names])
    vals = np.array([result["parameters"][k]["value"] for k in names])
    theta = np.where(pos, np.log(np.where(pos, vals, 1.0)), vals)
    cov = np.asarray(result["covariance_parametrised"], np.float64)
    rng = np.random.default_rng(seed)
    z = rng.multivariate_normal(theta, cov, size=n, method="eigh")
    with np.errstate(over="ignore"):
        out = np.where(pos, np.exp(np.where(pos, z, 0.0)), z)
    return {k: out[:, i] for i, k in enumerate(names)}


def report_markdown(result: dict[str, Any]) -> str:
    """The report.md text of an `identify` result."""
    verdict = ("trustworthy: the residuals are at the noise level and the intervals stand"
               if result["trustworthy"] else "NOT trustworthy: see the warnings")
    lines = ["# System identification", "", f"Verdict: {verdict}.", "",
             f"Logs: {', '.join(result['logs'])}; {result['n_segments']} segments of "
             f"{result['segment_steps']} steps; loss {result['loss']}; "
             f"{result['iterations']} iterations "
             f"({'converged' if result['converged'] else 'stopped at max_iterations'}), "
             f"{result['seconds']:.2f} s.", "",
             "## Parameters (95% intervals from the Gauss-Newton covariance)", "",
             "| parameter | value | 95% low | 95% high | fitted as |", "|---|---|---|---|---|"]
    for n, p in result["parameters"].items():
        lines.append(f"| {n} | {p['value']:.6g} | {p['low95']:.6g} | {p['high95']:.6g} | "
                     f"{p['parametrisation']}{' (at bound)' if p['at_bound'] else ''} |")
    names = result["names"]
    lines += ["", "## Correlation", "", "| | " + " | ".join(names) + " |",
              "|---" * (len(names) + 1) + "|"]  # fmt: skip
    for n, row in zip(names, result["correlation"], strict=True):
        lines.append(f"| {n} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
    lines += ["", "## What the data cannot see", ""]
    if result["unseen"]:
        lines += [f"- {d['combination']} (relative singular value "
                  f"{d['relative_singular_value']:.1e})" for d in result["unseen"]]
    else:
        rel = result["singular_values_relative"]
        lines.append(f"Every direction is seen: smallest relative singular value {min(rel):.1e}.")
    lines += ["", "## Residual checks", "",
              "| channel | fit % | RMS | noise | RMS / noise | lag-1 autocorrelation |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for c, ch in result["channels"].items():
        lines.append(f"| {c} | {ch['fit_percent']:.1f} | {ch['rms']:.3g} | {ch['noise']:.3g} | "
                     f"{ch['rms_over_noise']:.2f} | {ch['lag1_autocorrelation']:+.2f} |")
    if result["warnings"]:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in result["warnings"]]
    return "\n".join(lines) + "\n"

