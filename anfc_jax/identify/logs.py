"""The log format of `anfc identify`: a table of samples and a JSON sidecar beside it.

The table (Parquet, ``NAME.parquet``, or CSV, ``NAME.csv``) has one row per sample, at a
constant sampling period, with the columns

======================  =====  ==============================================================
column                  unit   meaning
======================  =====  ==============================================================
``t``                   s      time, strictly increasing, steps of the sampling period
``q1``, ``q2``, ``q3``  rad    measured joint angles (waist, shoulder, elbow), in [-2 pi, 2 pi]
                               (wrapped at +-pi or not: the fit unwraps them)
``tau1`` .. ``tau3``    N m    the joint torques applied over the step that starts at ``t``
``f_e``                 N      the force sensor's reading of the normal force
``qd1`` .. ``qd3``      rad/s  optional: measured joint rates (else a local fit of q)
``x1`` .. ``x3``        m      optional: the measured tip position (read, not fitted)
======================  =====  ==============================================================

The sidecar ``NAME.json`` is an object with ``format`` = "anfc-log", ``version`` = 1,
``units`` (the table's units, as above: a log in other units is refused), ``sampling_period``
(s), ``arm`` (the nominal `anfc_jax.arm.ArmParams` fields), ``surface`` (the nominal
`anfc_jax.surface.SurfaceParams` fields, ``kind`` among them), optionally ``noise`` (the
standard deviations ``q`` (rad) and ``f_e`` (N) of the measurement noise) and ``truth`` (a
synthetic log's true parameter values, by `anfc_jax.identify.fit.PARAMETERS` name).

`synthetic_log` runs `anfc_jax.sim.simulate` with ``record=True`` and writes what the sensors
reported (the scenario's noise, quantisation, bias and delays: the record's ``x_meas`` and
``f_meas``; the joint angles are the measured tip position's inverse kinematics) and the torques
the plant received, so that a log with a known truth is one call. `read_log` checks a log
(`check_log`) and every refusal is one ValueError naming the column, the row and the allowed
range.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.arm import ArmParams, inverse_kinematics
from anfc_jax.sim import simulate
from anfc_jax.surface import SurfaceParams

REQUIRED = ("t", "q1", "q2", "q3", "tau1", "tau2", "tau3", "f_e")
OPTIONAL = ("qd1", "qd2", "qd3", "x1", "x2", "x3")
UNITS = {"t": "s", "q": "rad", "tau": "N m", "f_e": "N", "qd": "rad/s", "x": "m"}
FORMAT, VERSION = "anfc-log", 1
# What a value of each column may be: joint angles within one turn each way (a log in degrees
# breaks it), torques and forces below the plant's runaway torque.
RANGES = {"q": (-2 * math.pi, 2 * math.pi), "tau": (-1e5, 1e5), "f_e": (-1e5, 1e5),
          "qd": (-200.0, 200.0), "x": (-100.0, 100.0)}  # fmt: skip
PERIOD_TOLERANCE = 0.01  # relative: each time step and the sidecar's period against the median


@dataclasses.dataclass(frozen=True)
class Log:
    """One log in memory: arrays of T rows and the sidecar.

    Attributes:
      t (T,) s; q (T, 3) rad; tau (T, 3) N m; f_e (T,) N; qd (T, 3) rad/s or None;
      x (T, 3) m or None; meta: the sidecar (module docstring); name: where it came from.
    """

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    f_e: np.ndarray
    meta: dict[str, Any]
    qd: np.ndarray | None = None
    x: np.ndarray | None = None
    name: str = "log"

    @property
    def dt(self) -> float:
        """The sidecar's sampling period (s)."""
        return float(self.meta["sampling_period"])

    def columns(self) -> dict[str, np.ndarray]:
        """The table's columns by name."""
        cols = {"t": self.t}
        for base, arr in (("q", self.q), ("tau", self.tau), ("f_e", self.f_e), ("qd", self.qd),
                          ("x", self.x)):  # fmt: skip
            if arr is None:
                continue
            if arr.ndim == 1:
                cols[base] = arr
            else:
                cols.update({f"{base}{j + 1}": arr[:, j] for j in range(3)})
        return cols


def _plain(v: Any) -> Any:
    a = np.asarray(v)
    return a.item() if a.ndim == 0 else a.tolist()


def params_dict(obj: Any) -> dict[str, Any]:
    """The fields of an `ArmParams` or `SurfaceParams` as JSON values (the static ones too)."""
    return {f.name: (_plain(getattr(obj, f.name)) if not isinstance(getattr(obj, f.name), str |
                     bool) else getattr(obj, f.name))
            for f in dataclasses.fields(obj) if f.init}  # fmt: skip


def make_meta(dt: float, arm: Any, surface: Any, noise: dict[str, float] | None = None,
              truth: dict[str, float] | None = None) -> dict[str, Any]:  # fmt: skip
    """A sidecar for a log sampled every `dt` s from the nominal `arm` and `surface`."""
    meta: dict[str, Any] = {"format": FORMAT, "version": VERSION, "units": dict(UNITS),
                            "sampling_period": float(dt), "arm": params_dict(arm),
                            "surface": params_dict(surface)}  # fmt: skip
    if noise is not None:
        meta["noise"] = {k: float(v) for k, v in noise.items()}
    if truth is not None:
        meta["truth"] = {k: float(v) for k, v in truth.items()}
    return meta


def sidecar_path(path: str | Path) -> Path:
    """The JSON beside a table: ``NAME.json`` for ``NAME.parquet`` or ``NAME.csv``."""
    return Path(path).with_suffix(".json")


def write_log(path: str | Path, log: Log) -> Path:
    """Write `log` to `path` (``.parquet`` or ``.csv``) and its sidecar; returns the table path."""
    path = Path(path)
    cols = log.columns()
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({k: np.asarray(v, np.float64) for k, v in cols.items()}), path)
    elif path.suffix == ".csv":
        names = list(cols)
        data = np.stack([np.asarray(cols[k], np.float64) for k in names], axis=1)
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    else:
        raise ValueError(f"log {str(path)!r}: suffix {path.suffix!r} is unknown: allowed "
                         ".parquet or .csv")  # fmt: skip
    sidecar_path(path).write_text(json.dumps(log.meta, indent=2) + "\n")
    return path


def _read_table(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError as e:
            raise ImportError("reading a Parquet log needs pyarrow (pip install "
                              "'anfc-jax[sweep]'), or write the log as CSV") from e  # fmt: skip
        table = pq.read_table(path)
        return {n: table.column(n).to_numpy().astype(np.float64) for n in table.column_names}
    if path.suffix == ".csv":
        with path.open() as fh:
            names = [n.strip() for n in fh.readline().strip().split(",")]
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        if data.shape[1] != len(names):
            raise ValueError(f"log {str(path)!r}: {data.shape[1]} values a row for "
                             f"{len(names)} column names")  # fmt: skip
        return {n: data[:, i] for i, n in enumerate(names)}
    raise ValueError(f"log {str(path)!r}: suffix {path.suffix!r} is unknown: allowed .parquet "
                     "or .csv")  # fmt: skip


def read_log(path: str | Path, segment_steps: int | None = None) -> Log:
    """Read and check (`check_log`) the log at `path` (``.parquet`` or ``.csv``) and its
    sidecar; a missing file is a ValueError naming it."""
    path = Path(path)
    side = sidecar_path(path)
    for p in (path, side):
        if not p.is_file():
            raise ValueError(f"log {str(p)!r} does not exist (a log is NAME.parquet or "
                             "NAME.csv with NAME.json beside it)")  # fmt: skip
    try:
        meta = json.loads(side.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"log sidecar {str(side)!r} is not valid JSON: {e}") from None
    return check_log(_read_table(path), meta, name=str(path), segment_steps=segment_steps)


def _check_meta(meta: Any, name: str) -> dict[str, Any]:
    side = f"{name}: sidecar"
    if not isinstance(meta, dict):
        raise ValueError(f"{side} must be a JSON object")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{side} format = {meta.get('format')!r}, version = "
                         f"{meta.get('version')!r}: allowed {FORMAT!r}, {VERSION}")  # fmt: skip
    for key in ("sampling_period", "arm", "surface", "units"):
        if key not in meta:
            raise ValueError(f"{side} has no {key!r}: allowed keys format, version, units, "
                             "sampling_period, arm, surface, noise, truth")  # fmt: skip
    for key, unit in UNITS.items():
        got = meta["units"].get(key, unit) if isinstance(meta["units"], dict) else None
        if got != unit:
            raise ValueError(f"{side} units.{key} = {got!r}: allowed {unit!r}")
    dt = meta["sampling_period"]
    if not isinstance(dt, int | float) or not (0 < dt <= 0.1):
        raise ValueError(f"{side} sampling_period = {dt!r}: allowed (0, 0.1] s")
    for key, cls in (("arm", ArmParams), ("surface", SurfaceParams)):
        try:
            cls(**meta[key])
        except (TypeError, ValueError) as e:
            raise ValueError(f"{side} {key}: {e}") from None
    return meta


def check_log(cols: dict[str, np.ndarray], meta: Any, name: str = "log",
              segment_steps: int | None = None) -> Log:  # fmt: skip
    """A `Log` of the table's columns and the sidecar, or the ValueError of the first fault:
    a missing or unknown column, a non-finite value, a value out of its range (`RANGES`: joint
    angles in degrees), time not increasing, a gap, a sampling period that disagrees with the
    sidecar's, or fewer rows than one segment of `segment_steps` steps needs."""
    meta = _check_meta(meta, name)
    allowed = ", ".join(REQUIRED + OPTIONAL)
    for c in cols:
        if c not in REQUIRED + OPTIONAL:
            raise ValueError(f"{name}: column {c!r} is unknown: allowed {allowed}")
    for c in REQUIRED:
        if c not in cols:
            raise ValueError(f"{name}: column {c!r} is missing: required {', '.join(REQUIRED)}")
    for group in ("qd", "x"):
        have = [f"{group}{j}" in cols for j in (1, 2, 3)]
        if any(have) and not all(have):
            missing = [f"{group}{j}" for j in (1, 2, 3) if f"{group}{j}" not in cols]
            raise ValueError(f"{name}: column {missing[0]!r} is missing: {group}1..{group}3 "
                             "come together or not at all")  # fmt: skip
    n = len(cols["t"])
    for c, v in cols.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise ValueError(f"{name}: column {c!r} row {bad[0]} is {v[bad[0]]}: allowed "
                             "finite values")  # fmt: skip
        base = c.rstrip("123") if c != "f_e" else "f_e"
        if base in RANGES:
            lo, hi = RANGES[base]
            out = np.flatnonzero((v < lo) | (v > hi))
            if out.size:
                unit = UNITS[base]
                hint = " (degrees? the log is in radians)" if base == "q" else ""
                raise ValueError(f"{name}: column {c!r} row {out[0]} = {v[out[0]]:g} is out of "
                                 f"range: allowed [{lo:g}, {hi:g}] {unit}{hint}")  # fmt: skip
    t = cols["t"]
    if n < 2:
        raise ValueError(f"{name}: {n} rows: allowed at least 2")
    steps = np.diff(t)
    back = np.flatnonzero(steps <= 0)
    if back.size:
        r = back[0] + 1
        raise ValueError(f"{name}: column 't' row {r} = {t[r]:g} s is not after row {r - 1} = "
                         f"{t[r - 1]:g} s: allowed strictly increasing")  # fmt: skip
    dt = float(meta["sampling_period"])
    median = float(np.median(steps))
    if abs(median - dt) > PERIOD_TOLERANCE * dt:
        raise ValueError(f"{name}: column 't' steps by {median:.4g} s (median) but the sidecar's "
                         f"sampling_period is {dt:g} s: allowed within {PERIOD_TOLERANCE:.0%}")
    gap = np.flatnonzero(np.abs(steps - dt) > PERIOD_TOLERANCE * dt)
    if gap.size:
        r = gap[0] + 1
        raise ValueError(f"{name}: column 't' row {r} = {t[r]:g} s follows row {r - 1} = "
                         f"{t[r - 1]:g} s, a step of {steps[r - 1]:.4g} s (a gap?): allowed "
                         f"{dt:g} s +- {PERIOD_TOLERANCE:.0%}")  # fmt: skip
    if segment_steps is not None and n < segment_steps + 1:
        raise ValueError(f"{name}: {n} rows is too short for segments of {segment_steps} steps: "
                         f"allowed at least segment_steps + 1 = {segment_steps + 1} rows")

    def stack(base: str) -> np.ndarray | None:
        if f"{base}1" not in cols:
            return None
        return np.stack([cols[f"{base}{j}"] for j in (1, 2, 3)], axis=1)

    return Log(t=t, q=stack("q"), tau=stack("tau"), f_e=cols["f_e"], meta=meta,
               qd=stack("qd"), x=stack("x"), name=name)  # fmt: skip


SURFACE_PARAMETERS = ("stiffness", "damping", "g0", "g1", "g2", "b1", "b2")


def parameter_values(arm: Any, surface: Any, force_bias: float = 0.0) -> dict[str, float]:
    """The values, by `anfc_jax.identify.fit.PARAMETERS` name, of an arm (joint friction; its
    masses are the reference, mass_factor 1), a surface (stiffness N/m, damping N s/m, the
    Stribeck coefficients of eq. (9)) and a force sensor's bias (N)."""
    out = {k: float(getattr(surface, k)) for k in SURFACE_PARAMETERS}
    out["mass_factor"] = 1.0
    for j in range(3):
        out[f"viscous{j + 1}"] = float(np.broadcast_to(arm.joint_viscous, (3,))[j])
        out[f"coulomb{j + 1}"] = float(np.broadcast_to(arm.joint_coulomb, (3,))[j])
    out["force_bias"] = float(force_bias)
    return out


def truth_of(sc: Any) -> dict[str, float]:
    """The true values, by `anfc_jax.identify.fit.PARAMETERS` name, of scenario `sc`'s plant
    (at t = 0) and force sensor, with the sidecar's arm as the nominal (mass_factor 1)."""
    return parameter_values(sc.arm, sc.surface, sc.sensors.force_bias)


def log_from_trajectory(traj: Any, sc: Any, dt: float, nominal_arm: Any = None,
                        nominal_surface: Any = None, name: str = "synthetic",
                        member: int | None = None) -> Log:  # fmt: skip
    """The `Log` of a recorded run (`simulate(..., record=True)`) of the unbatched scenario
    `sc` at time step `dt` (or of member `member` of a `simulate_batch` run of a stack whose
    members are all `sc`, each with its own noise key): the measured tip position's joint
    angles (elbow up), the torques the plant received and the force sensor's reading; the
    sidecar names the nominal arm and surface (default: the scenario's own, i.e. the truth),
    the Gaussian noise levels and the truth (`truth_of`)."""
    if traj.x_meas is None:
        raise ValueError("log_from_trajectory needs a recorded run: simulate(..., record=True)")
    pick = (lambda a: np.asarray(a, np.float64)) if member is None else \
        (lambda a: np.asarray(a, np.float64)[member])  # fmt: skip
    x_meas = pick(traj.x_meas)
    arm = sc.arm if nominal_arm is None else nominal_arm
    q = np.asarray(inverse_kinematics(sc.arm, x_meas.T)).T.astype(np.float64)
    noise = {"q": float(sc.noise * sc.angle_noise_scale), "f_e": float(sc.noise * sc.force)}
    meta = make_meta(dt, arm, sc.surface if nominal_surface is None else nominal_surface,
                     noise=noise, truth=truth_of(sc))  # fmt: skip
    return Log(t=np.arange(len(x_meas)) * float(dt), q=q, tau=pick(traj.tau), f_e=pick(traj.f_meas),
               meta=meta, x=x_meas, name=name)  # fmt: skip


def synthetic_log(sc: Any, controller: str = "anfc", gains: Any = None, dt: float = 1e-3,
                  duration: float = 1.0, key: Any = None, path: str | Path | None = None,
                  **kwargs: Any) -> Log:  # fmt: skip
    """Simulate `sc` in closed loop (`anfc_jax.sim.simulate`, ``record=True``; `kwargs` go to
    it) and return its `Log` (`log_from_trajectory`), written to `path` too if given."""
    traj = simulate(sc, controller, gains, dt=dt, duration=duration, key=key, record=True,
                    **kwargs)  # fmt: skip
    log = log_from_trajectory(traj, sc, dt, name=str(path) if path else "synthetic")
    if path is not None:
        write_log(path, log)
    return log
