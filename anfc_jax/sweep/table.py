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


# what a report reads from a sweep's manifest.json
MANIFEST_KEYS = ("config", "controllers", "varied", "config_hash", "package_version", "jax_version")


def load_results(out_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(manifest, results table) of a finished sweep directory.

    Raises:
      ValueError: if the directory holds no sweep (another command's run: naming the command
        that reads it, `anfc_jax.run_dir.require`), its manifest is not a sweep's (not JSON,
        or without the keys a report reads), or its sweep has not finished.
    """
    root = Path(out_dir)
    run_dir.require(root, "sweep", "anfc report")
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise ValueError(f"{root} holds no sweep (no manifest.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{mpath} is not JSON ({e}): not a sweep's manifest") from None
    missing = [k for k in MANIFEST_KEYS if not isinstance(manifest, dict) or k not in manifest]
    if not missing and not isinstance(manifest["config"], dict):
        missing = ["config"]
    if not missing and "format" not in manifest["config"]:
        missing = ["config.format"]
    if missing:
        raise ValueError(
            f"{mpath} is not a sweep's manifest: no {', '.join(missing)} (written by anfc sweep: "
            "is this a sweep's directory?)"
        )
    fmt = manifest["config"]["format"]
    rpath = root / f"results.{fmt}"
    if not rpath.is_file():
        raise ValueError(f"{root} holds no results.{fmt}: the sweep has not finished (--resume)")
    return manifest, read_table(rpath)
