"""Monte Carlo robustness sweeps: parameter spaces, configs, sharded resumable runs, reports.

`ParameterSpace` (space.py) describes what varies; `load_config` (config.py) reads a sweep's
TOML; `run_sweep` (run.py) runs it into a directory (store.py) and `write_report` (report.py)
summarises it. The CLI (`anfc sweep`, `anfc report`) is in cli.py.
"""

from __future__ import annotations

from typing import Any

from anfc_jax.sweep.space import ParameterSpace, allowed_names

__all__ = ["ParameterSpace", "allowed_names", "load_config", "run_sweep", "write_report"]


def __getattr__(name: str) -> Any:
    if name == "run_sweep":
        from anfc_jax.sweep.run import run_sweep

        return run_sweep
    if name == "load_config":
        from anfc_jax.sweep.config import load_config

        return load_config
    if name == "write_report":
        from anfc_jax.sweep.report import write_report

        return write_report
    raise AttributeError(name)
