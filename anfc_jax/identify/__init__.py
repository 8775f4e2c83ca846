"""System identification from logs: the log format, the fit and how sure it is.

`anfc_jax.identify.logs` holds the log format (a Parquet or CSV table and a JSON sidecar),
its checks and `synthetic_log`; `anfc_jax.identify.fit` the multiple-shooting
Levenberg-Marquardt fit (`identify`, `identify_each`), its intervals and report, a parametric
`bootstrap` and `draw` (plants from the fitted distribution);
`anfc_jax.identify.cli` the ``anfc identify CONFIG --out DIR`` command. See docs/identify.md.
"""

from __future__ import annotations

from anfc_jax.identify.fit import (
    DEFAULT_PARAMS,
    PARAMETERS,
    PlantModel,
    bootstrap,
    draw,
    identify,
    identify_each,
    paper_plant,
    report_markdown,
)
from anfc_jax.identify.logs import (
    Log,
    check_log,
    log_from_trajectory,
    read_log,
    synthetic_log,
    write_log,
)

__all__ = [
    "DEFAULT_PARAMS",
    "PARAMETERS",
    "Log",
    "PlantModel",
    "bootstrap",
    "check_log",
    "draw",
    "identify",
    "identify_each",
    "log_from_trajectory",
    "paper_plant",
    "read_log",
    "report_markdown",
    "synthetic_log",
    "write_log",
]
