"""Monte Carlo robustness sweeps: parameter spaces, configs, sharded resumable runs, reports.

Modules: `space` (what varies: distributions and grids over Scenario fields), `design` (how
the rows are drawn: random, quasi-random, Saltelli, importance), `config` (the sweep's TOML),
`run` (`run_sweep`: one compiled, sharded, vmapped rollout per controller, chunk by chunk),
`store` (the output directory, atomic writes, resume), `worst` (time series of the k worst
scenarios); the statistics of a results table, one concept each: `table` (its columns, a
finished directory's table), `intervals` (rate and quantile intervals), `sobol` (Sobol'
indices), `importance` (importance-sampling weights, estimates, the proposal fit), `dgsm`
(derivative-based measures, re-running rows through `jax.vjp`), `summary` (`analyse`: all of
them for a report); `report` (`write_report`: the Markdown page and figures), `cli`.

Command line::

    anfc sweep sweeps/smoke.toml --out runs/smoke                  # seconds (plus compiling)
    anfc sweep sweeps/robustness_100k.toml --out runs/r100k --set n=10000 --set seed=1
    anfc sweep sweeps/robustness_100k.toml --out runs/r100k --resume  # after a crash/kill -9
    anfc report runs/r100k                                          # rewrite runs/r100k/report

Python (notebooks, scripts)::

    from anfc_jax.sweep import run_sweep
    df = run_sweep("sweeps/smoke.toml", "runs/smoke", overrides=["n=128"])
    df.groupby("controller")["success"].mean()

Reading results without this package: ``pandas.read_parquet("runs/smoke/results.parquet")``
(or ``numpy.load`` for ``format = "npz"``). One row per (controller, scenario): ``index``,
``controller``, the space's values, every metric of `anfc_jax.metrics.METRIC_NAMES` and
``success``.

Determinism: scenario i's parameters and noise key come from ``fold_in(PRNGKey(seed), i)``,
and every device evaluates fixed-size tiles, so a row is bitwise the same for any chunk size,
device count or process count (same machine, dtype and `tile`).
"""

from __future__ import annotations

from anfc_jax._lazy import lazy_getattr
from anfc_jax.sweep.space import ParameterSpace, allowed_names

__all__ = ["ParameterSpace", "allowed_names", "load_config", "run_sweep", "write_report"]


# The runner, the config loader and the report load on first use, so that `anfc` (which imports
# every subcommand's module to build its parser, this package's `cli` among them) stays quick.
__getattr__ = lazy_getattr(
    __name__, {"run_sweep": "run", "load_config": "config", "write_report": "report"}
)
