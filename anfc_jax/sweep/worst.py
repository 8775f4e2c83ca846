"""The k worst scenarios per controller, re-simulated with their full time series.

"Worst" ranks by the config's `worst_by` metric, largest first (a diverged row's +inf ranks
first; ties by scenario index). Each is re-simulated from (seed, index) with ``record=True``
and saved to ``worst/<controller>.npz``: ``index`` (k,), ``t`` (T,) s, every recorded series
(k, T, ...) as named in `anfc_jax.loop.rollout` (x, x_des, f_e, tau, ...; NaN after a
divergence), and the sweep's metrics of those rows as ``sweep_<metric>``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.atomic import atomic_file
from anfc_jax.loop import LoopSpec, rollout
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.sweep.config import SweepConfig


def worst_rows(table: dict[str, np.ndarray], label: str, metric: str, k: int) -> np.ndarray:
    """Row positions (into `table`) of the k worst rows of controller `label`."""
    rows = np.nonzero(table["controller"] == label)[0]
    score = np.nan_to_num(table[metric][rows], nan=np.inf)
    order = np.lexsort((table["index"][rows], -score))
    return rows[order[:k]]


_RECORDERS: dict[Any, Any] = {}


def _recorder(kind: str, n_steps: int, integrator: str, noisy: bool) -> Any:
    key = (kind, n_steps, integrator, noisy)
    if key not in _RECORDERS:
        spec = LoopSpec(kind, n_steps, integrator=integrator, noisy=noisy, record=True)
        one = functools.partial(rollout, spec=spec)
        _RECORDERS[key] = jax.jit(jax.vmap(one, in_axes=(0, None, 0, None, None)))
    return _RECORDERS[key]


def keep_worst(cfg: SweepConfig, table: dict[str, np.ndarray], out: Path) -> None:
    """Re-simulate and save the `cfg.worst_k` worst scenarios of every controller."""
    dtype = cfg.jax_dtype
    for spec in cfg.controllers:
        pos = worst_rows(table, spec.label, cfg.worst_by, cfg.worst_k)
        if len(pos) == 0:
            continue
        idx = table["index"][pos].astype(np.int64)
        sc, _, keys = cfg.space.sample_with_keys(cfg.seed, idx)
        fn = _recorder(spec.kind, cfg.n_steps, cfg.integrator, cfg.space.may_be_noisy)
        _, rec = fn(
            cast_floats(sc, dtype),
            spec.gains_in(dtype),
            jnp.asarray(keys),
            jnp.asarray(cfg.dt, dtype),
            jnp.asarray(cfg.transient, dtype),
        )
        arrays = {k: np.asarray(v) for k, v in rec.items()}
        arrays["index"] = idx
        arrays["t"] = np.arange(cfg.n_steps) * cfg.dt
        for m in METRIC_NAMES:
            arrays[f"sweep_{m}"] = table[m][pos]
        with atomic_file(out / f"{spec.label}.npz") as f:
            np.savez_compressed(f, **arrays)
