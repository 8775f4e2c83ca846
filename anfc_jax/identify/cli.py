"""`anfc identify CONFIG --out DIR [--overwrite] [--quiet] [--set KEY=VALUE ...]`.

The config (TOML) names the logs and the fit::

    logs = ["run1.parquet", "run2.csv"]   # relative to the config's directory
    params = ["stiffness", "damping", "g0", "mass_factor", "force_bias"]
    segment_steps = 100        # multiple-shooting segment length (steps)
    smooth_steps = 10          # half-width of the local fit giving each segment's first guess
    loss = "l2"                # or "huber"
    max_iterations = 30
    integrator = "semi_implicit_euler"
    jacobian = "forward"       # jax.jacfwd; "central": finite differences (for comparison)
    [initial]                  # optional start values (default: the sidecar's nominal plant)
    stiffness = 8000.0
    [bounds]                   # optional boxes [lo, hi] replacing the built-in ones
    stiffness = [1e3, 1e6]

Every log is fitted at once with one parameter set (`anfc_jax.identify.fit.identify`); DIR
receives ``result.json`` and ``report.md``. DIR is claimed as an "identification" run
(`anfc_jax.run_dir.claim`, the kind registered here): another command's directory is refused,
and a previous identification unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from anfc_jax import run_dir

run_dir.add_kind(run_dir.Kind("identification", "an identification", "anfc identify",
                              ("result.json:trustworthy",), "report.md", resumable=False))
KEYS = ("logs", "params", "segment_steps", "smooth_steps", "loss", "max_iterations",
        "integrator", "jacobian", "initial", "bounds")  # fmt: skip


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `identify` subcommand."""
    p = subparsers.add_parser(
        "identify",
        help="fit plant parameters to logs, with intervals (system identification)",
        description="Fit plant parameters to the logs a TOML config names; write DIR/report.md "
        "and DIR/result.json.",
    )
    p.add_argument("config", type=Path, help="identify config (TOML), see docs/identify.md")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    run_dir.add_overwrite_argument(p)
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (dotted key, TOML value), e.g. "
                   "--set segment_steps=100; repeatable")  # fmt: skip
    p.set_defaults(run=_run)


def load_config(source: str | Path | Mapping[str, Any], overrides: list[str] = ()
                ) -> dict[str, Any]:  # fmt: skip
    """The checked config: every key validated, the log paths resolved against the config's
    directory; a ValueError names the first bad key and what it allows."""
    # the tool is imported when its subcommand runs: `anfc --help` and the other subcommands
    # do not load it
    from anfc_jax.experiment import apply_overrides, read_source
    from anfc_jax.identify.fit import DEFAULT_PARAMS, JACOBIANS, LOSSES, PARAMETERS
    from anfc_jax.plant import INTEGRATORS
    from anfc_jax.validate import check_choice, check_int

    raw, root, _ = read_source(source, "identify")
    raw = apply_overrides(raw, overrides)
    for k in raw:
        if k not in KEYS:
            raise ValueError(f"{k} is unknown: allowed {', '.join(KEYS)}")
    logs = raw.get("logs")
    if isinstance(logs, str):
        logs = [logs]
    if not isinstance(logs, list) or not logs or not all(isinstance(x, str) for x in logs):
        raise ValueError(f"logs = {logs!r}: allowed a non-empty list of log paths "
                         "(.parquet or .csv)")  # fmt: skip
    params = raw.get("params", list(DEFAULT_PARAMS))
    if isinstance(params, str):
        params = [params]
    if not isinstance(params, list) or not params:
        raise ValueError(f"params = {params!r}: allowed a non-empty list of "
                         f"{', '.join(PARAMETERS)}")  # fmt: skip
    for p in params:
        if p not in PARAMETERS:
            raise ValueError(f"params: {p!r} is unknown: allowed {', '.join(PARAMETERS)}")
    cfg = {
        "logs": [str(p if (p := Path(x)).is_absolute() else root / p) for x in logs],
        "params": params,
        "segment_steps": check_int("segment_steps", raw.get("segment_steps", 100), 2, 100000),
        "smooth_steps": check_int("smooth_steps", raw.get("smooth_steps", 10), 2, 10000),
        "loss": check_choice("loss", raw.get("loss", "l2"), LOSSES),
        "max_iterations": check_int("max_iterations", raw.get("max_iterations", 30), 1, 1000),
        "integrator": check_choice("integrator", raw.get("integrator", "semi_implicit_euler"),
                                   INTEGRATORS),  # fmt: skip
        "jacobian": check_choice("jacobian", raw.get("jacobian", "forward"), JACOBIANS),
    }
    for table in ("initial", "bounds"):
        t = raw.get(table, {})
        if not isinstance(t, dict):
            raise ValueError(f"{table} = {t!r} must be a table: allowed keys {', '.join(params)}")
        for k, v in t.items():
            if k not in params:
                raise ValueError(f"{table}.{k} is unknown: allowed the fitted parameters "
                                 f"{', '.join(params)}")  # fmt: skip
            ok = (isinstance(v, int | float) and not isinstance(v, bool)) if table == "initial" \
                else (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float)
                                                                   for x in v))  # fmt: skip
            if not ok:
                allowed = "a number" if table == "initial" else "[lo, hi], two numbers"
                raise ValueError(f"{table}.{k} = {v!r}: allowed {allowed}")
        cfg[table] = {k: (float(v) if table == "initial" else tuple(map(float, v)))
                      for k, v in t.items()}  # fmt: skip
    return cfg


def run_identify(source: str | Path | Mapping[str, Any], out: Path, overrides: list[str] = (),
                 overwrite: bool = False) -> dict[str, Any]:  # fmt: skip
    """Load the config, read and check the logs, fit, and write DIR/result.json and
    DIR/report.md; returns the result."""
    # loaded when the subcommand runs, as above
    from anfc_jax.identify.fit import identify, report_markdown
    from anfc_jax.identify.logs import read_log
    from anfc_jax.jsonio import dump_json

    cfg = load_config(source, list(overrides))
    run_dir.check(out, "identification", overwrite=overwrite)  # refused before the fit, if taken
    logs = [read_log(p, segment_steps=cfg["segment_steps"]) for p in cfg["logs"]]
    result = identify(logs, cfg["params"], segment_steps=cfg["segment_steps"],
                      smooth_steps=cfg["smooth_steps"], loss=cfg["loss"],
                      max_iterations=cfg["max_iterations"], integrator=cfg["integrator"],
                      initial=cfg["initial"], bounds=cfg["bounds"],
                      jacobian=cfg["jacobian"])  # fmt: skip
    out = Path(out)
    run_dir.claim(out, "identification", overwrite=overwrite)
    dump_json(out / "result.json", {"config": cfg, **result})
    (out / "report.md").write_text(report_markdown(result))
    return result


def _run(args: argparse.Namespace) -> int:
    try:
        result = run_identify(args.config, args.out, args.overrides, args.overwrite)
    except (ValueError, ImportError, OSError) as e:
        print(f"anfc identify: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        for n, p in result["parameters"].items():
            print(f"{n:>12}: {p['value']:.6g}  95% [{p['low95']:.6g}, {p['high95']:.6g}]")
        verdict = "trustworthy" if result["trustworthy"] else "NOT trustworthy (see warnings)"
        print(f"fit: {verdict}; report: {args.out / 'report.md'}")
    return 0
