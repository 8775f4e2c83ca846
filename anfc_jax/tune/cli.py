"""`anfc tune CONFIG --out DIR [--resume | --overwrite] [--quiet] [--set KEY=VALUE ...]`."""

from __future__ import annotations

import argparse

from anfc_jax.cli import add_run_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `tune` subcommand."""
    p = subparsers.add_parser(
        "tune",
        help="tune controller gains by gradient descent through the closed loop",
        description=(
            "Tune the ANFC (or computed-torque) gains with optax over a batch of plant "
            "variations, following the config's horizon curriculum, then evaluate them with "
            "the exact model on held-out plants and the paper's six cases. Writes "
            "tuned_gains.json (for `anfc paper --gains`), tables and figures to --out."
        ),
    )
    add_run_arguments(
        p,
        config="tuning config (TOML), e.g. sweeps/tune_smoke.toml",
        resume="continue from DIR/checkpoint.npz",
        example="--set batch.train=8 --set stages.0.steps=5",
    )
    p.add_argument("--no-evaluate", action="store_true", help="skip the held-out evaluation")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run `anfc tune`; config errors are reported as one line, exit status 2."""
    import sys

    import jax

    # the tool is imported when its subcommand runs: `anfc --help` and the other
    # subcommands do not load it
    from anfc_jax.tune.config import load_config
    from anfc_jax.tune.run import run_tuning

    try:
        cfg = load_config(args.config, args.overrides)
    except (ValueError, OSError) as e:
        print(f"anfc tune: error: {e}", file=sys.stderr)
        return 2
    if cfg["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    try:
        result = run_tuning(
            cfg,
            args.out,
            resume=args.resume,
            quiet=args.quiet,
            overrides=args.overrides,
            evaluate=not args.no_evaluate,
            overwrite=args.overwrite,
        )
    except ValueError as e:
        print(f"anfc tune: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"tuned gains: {args.out / 'tuned_gains.json'}")
    del result
    return 0
