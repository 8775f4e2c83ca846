"""A sweep's results table: its columns, its controllers, and the table of a finished directory.

The table is a dict of numpy columns or a pandas DataFrame (as `anfc_jax.sweep.run_sweep`
returns it), one row per (controller, scenario); every statistic of `anfc_jax.sweep.summary`,
`anfc_jax.sweep.sobol` and `anfc_jax.sweep.importance` reads it through `as_columns`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax import run_dir
from anfc_jax.sweep.store import read_table

__all__ = ["as_columns", "controllers_of", "load_results"]


def as_columns(table: Any) -> dict[str, np.ndarray]:
    """A results table (dict of arrays or pandas DataFrame) as a dict of numpy columns."""
    if hasattr(table, "to_dict") and hasattr(table, "columns"):
        return {str(c): table[c].to_numpy() for c in table.columns}
    return {k: np.asarray(v) for k, v in table.items()}


def controllers_of(table: Any) -> list[str]:
    """The controller labels of a results table, in the order of their first row."""
    return list(dict.fromkeys(as_columns(table)["controller"].tolist()))


def load_results(out_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(manifest, results table) of a finished sweep directory.

    Raises:
      ValueError: if the directory holds no sweep (another command's run: naming the command
        that reads it, `anfc_jax.run_dir.require`), or its sweep has not finished.
    """
    root = Path(out_dir)
    run_dir.require(root, "sweep", "anfc report")
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise ValueError(f"{root} holds no sweep (no manifest.json)")
    manifest = json.loads(mpath.read_text())
    fmt = manifest["config"]["format"]
    rpath = root / f"results.{fmt}"
    if not rpath.is_file():
        raise ValueError(f"{root} holds no results.{fmt}: the sweep has not finished (--resume)")
    return manifest, read_table(rpath)
