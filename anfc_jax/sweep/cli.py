"""`anfc sweep CONFIG --out DIR [--resume | --overwrite] [--quiet] [--set KEY=VALUE ...]` and
`anfc report DIR`.

Multi-process: add ``--coordinator HOST:PORT --num-processes P --process-id p`` on each
process (or ``--distributed`` to let `jax.distributed.initialize()` detect the cluster); see
`anfc_jax.sweep.run`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from anfc_jax.cli import add_distributed_arguments, add_run_arguments, init_distributed


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `sweep` and `report` subcommands."""
    p = subparsers.add_parser(
        "sweep",
        help="run a Monte Carlo robustness sweep from a TOML config",
        description="Run (or --resume) a sweep: results stream to DIR chunk by chunk.",
    )
    add_run_arguments(
        p,
        config="sweep config (TOML), e.g. sweeps/smoke.toml",
        resume="continue the sweep in DIR",
        example="--set n=1000",
    )
    add_distributed_arguments(p)
    p.set_defaults(run=_run_sweep)

    r = subparsers.add_parser(
        "report", help="write the report of a sweep directory", description="Write DIR/report/."
    )
    r.add_argument("dir", type=Path, help="sweep output directory")
    r.add_argument(
        "--gradient-rows",
        type=int,
        default=None,
        metavar="K",
        help="also the derivative-based sensitivity (DGSM) of K >= 1 rows per controller, "
        "through jax.grad of the closed loop (about a minute per controller for K = 256 at "
        "10 s)",
    )
    r.set_defaults(run=_run_report)


def _run_sweep(args: argparse.Namespace) -> int:
    import jax

    init_distributed(args)
    # the tool is imported when its subcommand runs: `anfc --help` and the other
    # subcommands do not load it
    from anfc_jax import run_dir
    from anfc_jax.sweep.config import load_config
    from anfc_jax.sweep.run import run_sweep
    from anfc_jax.sweep.store import MANIFEST

    try:
        cfg = load_config(args.config, args.overrides)
        if jax.process_index() == 0:  # (the others find process 0's run there)
            # another command's directory is named as such, before "nothing to resume"
            run_dir.check(args.out, "sweep", resume=args.resume, overwrite=args.overwrite)
        if args.resume and not (args.out / MANIFEST).is_file():
            raise ValueError(
                f"--resume: {args.out} holds no sweep to resume (no {MANIFEST}): drop --resume "
                "to start one"
            )
        if cfg.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        table = run_sweep(
            args.config,
            args.out,
            resume=args.resume,
            overrides=args.overrides,
            quiet=args.quiet,
            overwrite=args.overwrite,
        )
    except (ValueError, ImportError) as e:
        print(f"anfc sweep: error: {e}", file=sys.stderr)
        return 2
    if jax.process_index() == 0 and not args.quiet:
        _print_summary(args.out, table)
    return 0


def _print_summary(out: Path, table: object) -> None:
    import json

    stats = out / "report" / "stats.json"
    if stats.is_file():
        st = json.loads(stats.read_text())["controllers"]
        for c, s in st.items():
            # a null quantile is +inf: at least half the runs diverged (see the "note" beside it)
            force, pos = (
                float("inf") if s[m]["q50"] is None else s[m]["q50"]
                for m in ("rms_force_error", "rms_position_error")
            )
            print(
                f"{c:>12}: success {100 * s['success_rate']:6.2f}%  diverged "
                f"{100 * s['divergence_rate']:6.2f}%  median RMS force error "
                f"{force:.3g} N, position {1e3 * pos:.3g} mm"
            )
        print(f"report: {out / 'report' / 'report.md'}")
    else:
        print(f"results: {out}")


def _run_report(args: argparse.Namespace) -> int:
    # loaded when the subcommand runs, as above
    from anfc_jax.sweep.report import write_report
    from anfc_jax.validate import check_int

    try:
        if args.gradient_rows is not None:
            check_int("--gradient-rows", args.gradient_rows, 1)
        path = write_report(args.dir, gradient_rows=args.gradient_rows)
    except ValueError as e:
        print(f"anfc report: error: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0
