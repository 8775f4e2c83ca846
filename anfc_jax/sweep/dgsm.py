"""Derivative-based global sensitivity measures (DGSM): the one statistic that re-runs the
simulator.

`metric_gradients` re-runs rows of a sweep through `jax.vjp` (the rollout's smooth loss terms:
log10 of an RMS error is 0.5 log10 of its mean square) for the gradient of log10 of each RMS
error with respect to each continuous factor; `dgsm` summarises them: the mean squared
gradient, normalised by the factor's range and the output's variance (an upper bound on the
total Sobol' index). `write_dgsm` computes them for a finished sweep directory into
``DIR/dgsm.json``, and `read_dgsm` reads that file back when it belongs to the same config.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.experiment import set_fields
from anfc_jax.jsonio import nan_for_null
from anfc_jax.loop import Checkpoint, LoopSpec, rollout
from anfc_jax.sweep.config import config_from_manifest
from anfc_jax.sweep.store import write_json
from anfc_jax.sweep.table import load_results
from anfc_jax.validate import check_int

__all__ = [
    "SMOOTH",
    "SWITCHING",
    "dgsm",
    "gradient_factors",
    "gradient_indices",
    "metric_gradients",
    "read_dgsm",
    "write_dgsm",
]


# The smooth twin of each RMS metric that the rollout's loss terms carry (its square's mean).
SMOOTH = {
    "rms_position_error": "mean_square_position_error",  # m^2
    "rms_force_error": "mean_square_force_error",  # N^2
}
_CONTINUOUS = ("uniform", "loguniform", "normal")
# Switching times: a discrete-time rollout's metrics are piecewise constant in them (the change
# lands on a step), so their gradient is 0 almost everywhere and a DGSM would be blind to them.
SWITCHING = ("change_time",)


def gradient_factors(space: Any) -> tuple[str, ...]:
    """The names a gradient is taken with respect to: varied, continuous, not switching times."""
    return tuple(
        n
        for n in space.random_names
        if n in space.varied and space.dists[n].kind in _CONTINUOUS and n not in SWITCHING
    )


def _with_factors(sc: Any, names: Sequence[str], x: Any) -> Any:
    """The stacked Scenario with each name set to its column of x (B, d); traceable."""
    return set_fields(sc, {n: x[:, k] for k, n in enumerate(names)})


_PROGRAMS: dict[Any, Any] = {}


def _program(kind: str, n_steps: int, integrator: str, noisy: bool, names: tuple, smooth: tuple):
    """jit of x -> (log10 RMS metrics (B, M), their gradients (B, M, d), metrics)."""
    key = (kind, n_steps, integrator, noisy, names, smooth)
    if key in _PROGRAMS:
        return _PROGRAMS[key]

    def run(x, sc, gains, keys, dt, transient):
        def obj(x):
            checkpoint = Checkpoint(remat="segment", segment_steps=100)
            loop_spec = LoopSpec(kind, n_steps, integrator=integrator, noisy=noisy,
                                 loss_terms=True, checkpoint=checkpoint)  # fmt: skip
            m, _ = rollout(_with_factors(sc, names, x), gains, keys, dt, transient, loop_spec)
            # log10 of the RMS error: 0.5 log10 of its mean square (finite before divergence)
            y = jnp.stack([0.5 * jnp.log10(m[s]) for s in smooth], axis=-1)
            return y, m

        y, pullback, m = jax.vjp(obj, x, has_aux=True)
        eye = jnp.eye(len(smooth), dtype=y.dtype)
        grads = [pullback(jnp.broadcast_to(eye[j], y.shape))[0] for j in range(len(smooth))]
        return y, jnp.stack(grads, axis=1), m

    _PROGRAMS[key] = jax.jit(run)
    return _PROGRAMS[key]


def metric_gradients(
    cfg: Any,
    indices: np.ndarray,
    label: str | None = None,
    metrics: Sequence[str] = tuple(SMOOTH),
    x: np.ndarray | None = None,
) -> dict[str, Any]:
    """Gradients of log10 RMS error metrics w.r.t. the factors, rows of a sweep, via jax.vjp.

    Re-runs scenarios `indices` of the sweep `cfg` (a `anfc_jax.sweep.config.SweepConfig`) with
    controller `label` (default: the first) through `anfc_jax.loop.rollout` with its smooth loss
    terms, batched, in one compiled program (cached per layout); log10 RMS = 0.5 log10 of the
    mean square, whose gradient is exact (the RMS's sqrt is not differentiable at 0).

    Args:
      x: (B, d) factor values to use instead of the sampled ones (finite differences).

    Returns:
      ``names`` (the d factors, `gradient_factors`), ``x`` (B, d), ``metrics`` (M names),
      ``y`` (B, M) log10 RMS errors (log10 m, log10 N), ``grad`` (B, M, d) their gradients
      (per unit of each factor), ``diverged`` (B,).
    """
    spec = cfg.controllers[0] if label is None else {s.label: s for s in cfg.controllers}[label]
    for m in metrics:
        if m not in SMOOTH:
            raise ValueError(f"metrics: {m!r} has no smooth twin: allowed {', '.join(SMOOTH)}")
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    names = gradient_factors(cfg.space)
    sc, values, keys = cfg.space.sample_with_keys(cfg.seed, np.asarray(indices, np.int64))
    if x is None:
        x = np.stack([np.asarray(values[n], float) for n in names], axis=-1)
    gains = spec.gains_in(dtype)
    fn = _program(
        spec.kind, cfg.n_steps, cfg.integrator, cfg.space.may_be_noisy, names,
        tuple(SMOOTH[m] for m in metrics),
    )  # fmt: skip
    y, g, out = fn(
        jnp.asarray(x, dtype), cast_floats(sc, dtype), cast_floats(gains, dtype),
        jnp.asarray(keys), jnp.asarray(cfg.dt, dtype), jnp.asarray(cfg.transient, dtype),
    )  # fmt: skip
    jax.block_until_ready(g)
    return {
        "names": names,
        "x": np.asarray(x, float),
        "metrics": tuple(metrics),
        "y": np.asarray(y, float),
        "grad": np.asarray(g, float),
        "diverged": np.asarray(out["diverged"], bool),
    }


def dgsm(
    grads: Mapping[str, Any], space: Any, rows: np.ndarray | None = None, level: float = 0.95
) -> dict[str, dict[str, Any]]:
    """Derivative-based global sensitivity measures from `metric_gradients`' output.

    Per metric and factor: nu = mean of the squared gradient over the rows kept, and the
    normalised measure nu C / V, with V the variance of the output over those rows and
    C = (b - a)^2 / pi^2 for a uniform factor on [a, b] (then nu C / V bounds the total Sobol'
    index of the output restricted to those rows from above, Sobol' & Kucherenko 2009), else
    the factor's sample variance.

    Args:
      grads: `metric_gradients`' output.
      space: the sweep's `anfc_jax.sweep.space.ParameterSpace`.
      rows: (B,) bool, the rows to keep (the report keeps the rows that met the specs: near
        the stability boundary the gradient of a 10 s closed loop explodes, by orders of
        magnitude, and would swamp the mean); rows that diverged or have a non-finite
        gradient are always left out. ``_max_left_out`` is the largest |gradient| x range of
        the rows left out, per factor.
      level: level of the percentile-bootstrap intervals ``nu_lo``, ``nu_hi`` (over rows) and
        ``normalised_lo``, ``normalised_hi``.
    """
    ok = ~np.asarray(grads["diverged"], bool)
    ok &= np.isfinite(grads["grad"]).all(axis=(1, 2)) & np.isfinite(grads["y"]).all(axis=1)
    if rows is not None:
        ok &= np.asarray(rows, bool)
    span = np.array([np.ptp(space.dists[n].support) for n in grads["names"]], float)
    out: dict[str, dict[str, Any]] = {}
    for j, m in enumerate(grads["metrics"]):
        g = grads["grad"][ok, j, :]
        y = grads["y"][ok, j]
        v = float(np.var(y)) if ok.sum() > 1 else float("nan")
        left = np.nan_to_num(np.abs(grads["grad"][~ok, j, :]) * span, nan=np.inf)
        res: dict[str, Any] = {
            "_rows": int(ok.sum()),
            "_left_out": int((~ok).sum()),
            "_variance": v,
            "_max_left_out": dict(
                zip(grads["names"], left.max(axis=0, initial=0.0).tolist(), strict=True)
            ),
        }
        if not v > 0:
            res["_note"] = (
                f"{int(ok.sum())} rows kept, output variance {v:g}: the normalised measures "
                "are undefined" + ("" if len(g) else ", and so is nu")
            )
        if np.isinf(left).any():
            res["_note_left_out"] = "_max_left_out +inf: a left-out row has a non-finite gradient"
        boot = _boot_mean_square(g, level).T  # (d, 2)
        for k, n in enumerate(grads["names"]):
            d = space.dists[n]
            if d.kind == "uniform":
                c = (d.params["high"] - d.params["low"]) ** 2 / math.pi**2
            else:
                c = float(np.var(grads["x"][ok, k]))
            nu = float(np.mean(g[:, k] ** 2)) if len(g) else float("nan")
            lo, hi = boot[k]
            scale = c / v if v > 0 else float("nan")
            res[n] = {
                "nu": nu,
                "nu_lo": float(lo),
                "nu_hi": float(hi),
                "rms_effect": math.sqrt(nu) * span[k],
                "normalised": nu * scale,
                "normalised_lo": float(lo) * scale,
                "normalised_hi": float(hi) * scale,
            }
        out[f"log10 {m}"] = res
    return out


def _boot_mean_square(g: np.ndarray, level: float, n_boot: int = 500) -> np.ndarray:
    """(2, d) percentile-bootstrap interval of the mean of g**2 over the rows of g (N, d)."""
    if not len(g):
        return np.full((2, g.shape[1]), np.nan)
    rng = np.random.default_rng(0)
    reps = np.stack(
        [np.mean(g[rng.integers(0, len(g), len(g))] ** 2, axis=0) for _ in range(n_boot)]
    )
    a = (1 - level) / 2
    return np.quantile(reps, [a, 1 - a], axis=0)


# ------------------------------------------------------------ a sweep directory's DGSM


def gradient_indices(space: Any, rows: int, n: int) -> np.ndarray:
    """The rows whose gradients the DGSM uses: the A rows of a Saltelli design, else the first."""
    block = space.design.block(len(space.random_names))
    return np.arange(min(rows, n // block), dtype=np.int64) * block


def write_dgsm(out_dir: str | Path, rows: int) -> Path:
    """Compute the DGSM of `rows` rows (an integer >= 1) per controller of a finished sweep
    into DIR/dgsm.json."""
    check_int("rows", rows, 1)
    root = Path(out_dir)
    manifest, table = load_results(root)
    cfg = config_from_manifest(manifest)
    if cfg.space.design.kind == "importance":
        raise ValueError("DGSM needs rows drawn from the nominal distribution, not a proposal")
    idx = gradient_indices(cfg.space, int(rows), cfg.n)
    res: dict[str, Any] = {}
    per_row: dict[str, Any] = {}
    for spec in cfg.controllers:
        g = metric_gradients(cfg, idx, spec.label)
        mine = table["controller"] == spec.label
        ok = dict(zip(table["index"][mine].tolist(), table["success"][mine].tolist(), strict=True))
        met = np.array([ok[int(i)] for i in idx], bool)
        res[spec.label] = dgsm(g, cfg.space, rows=met)
        keep = ("names", "metrics", "x", "y", "grad", "diverged")
        per_row[spec.label] = {**{k: g[k] for k in keep}, "success": met}
    path = root / "dgsm.json"
    write_json(
        path,
        {"config_hash": manifest["config_hash"], "indices": idx, "dgsm": res, "rows": per_row},
    )
    return path


def read_dgsm(out_dir: str | Path, config_hash: str) -> dict[str, Any] | None:
    """The DGSM of DIR/dgsm.json (per controller, as `dgsm` returns it) if the file exists and
    was computed for the config of hash `config_hash`, else None."""
    path = Path(out_dir) / "dgsm.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    if saved.get("config_hash") != config_hash:
        return None
    return nan_for_null(saved["dgsm"])  # undefined measures are null in the file
