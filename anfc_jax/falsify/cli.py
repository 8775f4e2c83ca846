"""`anfc falsify CONFIG --out DIR [--resume | --overwrite] [--quiet] [--set KEY=VALUE ...]
[--margin | --probability]`.

Multi-process: add ``--coordinator HOST:PORT --num-processes P --process-id p`` on each
process (or ``--distributed``), as for `anfc sweep`; see `anfc_jax.falsify.run`.
"""

from __future__ import annotations

import argparse
import sys

from anfc_jax import run_dir
from anfc_jax.cli import add_distributed_arguments, add_run_arguments, init_distributed

EXAMPLE = """example:
  anfc falsify sweeps/falsify_smoke.toml --out runs/falsify_smoke
  anfc falsify sweeps/falsify_ctm_50pct.toml --out runs/margin_ctm --margin
  anfc falsify sweeps/falsify_rare_tail.toml --out runs/p_tail --probability \
      --set falsify.subset_n=1000 --set falsify.trials=10   # P(failure) of the box, +/- interval
  anfc --host-devices 2 falsify sweeps/falsify_working.toml --out runs/fw --set falsify.trials=5
  # two processes (on two hosts, or twice here), sharing DIR; process 0 writes the report:
  anfc falsify sweeps/falsify_smoke.toml --out runs/fs2 --coordinator HOST0:12345 \\
      --num-processes 2 --process-id 0   # and --process-id 1 on the other
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `falsify` subcommand."""
    p = subparsers.add_parser(
        "falsify",
        help="search a box of plants for the worst spec violation (or the robustness margin)",
        description=(
            "Run seeded trials of each search method on a box of plant variations and write "
            "the worst plants, their time series and a report to DIR; with --margin, bisect on "
            "the box scale around the nominal plant instead."
        ),
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_arguments(
        p,
        config="falsify config (TOML), e.g. sweeps/falsify_smoke.toml",
        resume="continue the search in DIR",
        example="--set falsify.budget=100",
    )
    p.add_argument(
        "--margin",
        action="store_true",
        help="find the robustness margin (bisection on the box scale) instead; writes "
        "DIR/margin.json and the witness",
    )
    p.add_argument(
        "--probability",
        action="store_true",
        help="estimate the probability that a plant drawn uniformly from the box (log-uniformly "
        "on loguniform entries) violates the spec, by subset simulation on the margin: "
        "falsify.trials independent runs of falsify.subset_n plants per level at conditional "
        "probability falsify.subset_p0, seeded by falsify.seed; writes DIR/probability.json "
        "(the estimate, its coefficient of variation and a 95%% log-normal interval; where no "
        "failure is found, the one-sided 95%% Clopper-Pearson bound)",
    )
    add_distributed_arguments(p)
    p.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    import jax

    # the tool is imported when its subcommand runs: `anfc --help` and the other
    # subcommands do not load it
    from anfc_jax.falsify.config import load_config

    init_distributed(args)
    try:
        cfg = load_config(args.config, args.overrides)
        if cfg.sweep.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        if args.margin and args.probability:
            raise ValueError("--margin and --probability: choose one")
        if args.probability:
            return _probability(args, cfg)
        if args.margin:
            # loaded when the subcommand runs, as above
            from anfc_jax.falsify.margin import robustness_margin

            if jax.process_count() > 1:
                raise ValueError(
                    "--margin runs in one process: drop --coordinator/--num-processes/--distributed"
                )
            # a margin is not resumable: --resume computes it again in place
            run_dir.claim(args.out, "margin", resume=args.resume, overwrite=args.overwrite)
            res = robustness_margin(cfg, args.out, quiet=args.quiet)
        else:
            # loaded when the subcommand runs, as above
            from anfc_jax.falsify.run import find_worst

            summary = find_worst(
                cfg, args.out, resume=args.resume, quiet=args.quiet, overwrite=args.overwrite
            )
    except (ValueError, ImportError) as e:
        print(f"anfc falsify: error: {e}", file=sys.stderr)
        return 2
    if args.margin:
        fail = res["alpha_fail"]
        print(
            f"margin: alpha = {res['alpha_margin']:.4g} (first violation found at "
            f"{'none up to alpha_max' if fail is None else f'alpha = {fail:.4g}'})"
        )
        print(f"note: {res['note']}")
        print(f"results: {args.out / 'margin.json'}")
        return 0
    if jax.process_index() != 0:
        return 0
    if not args.quiet:
        for m, s in summary["methods"].items():
            med = s["median_sims_to_falsify"]
            print(
                f"{m:>9}: falsified {100 * s['falsification_rate']:5.1f}% of trials, median "
                f"{'-' if med is None else f'{med:.0f}'} sims to the first violation, worst rho "
                f"{s['worst_value']:.3g}"
            )
    print(f"report: {args.out / 'report.md'}")
    return 0


def _probability(args: argparse.Namespace, cfg: object) -> int:
    """`--probability`: subset simulation on the config's box, written to DIR/probability.json."""
    import jax

    # loaded when the option is used, as above
    from anfc_jax.falsify.probability import describe, failure_probability
    from anfc_jax.jsonio import dump_json

    if jax.process_count() > 1:
        raise ValueError(
            "--probability runs in one process: drop --coordinator/--num-processes/--distributed"
        )
    path = args.out / "probability.json"
    # an estimate is not resumable: --resume computes it again in place
    run_dir.claim(args.out, "probability", resume=args.resume, overwrite=args.overwrite)
    s, sub = cfg.search, cfg.search.of("subset")
    res = failure_probability(cfg, n=sub.n, p0=sub.p0, runs=s.trials, seed=s.seed)
    dump_json(path, {
        "method": "subset simulation on the spec margin rho (failure: rho < 0)",
        "samples_per_level": sub.n, "level_probability": sub.p0, "runs": s.trials,
        "seed": s.seed, "interval_level": 0.95, "config": cfg.canonical, "summary": describe(res),
        **{k: res[k] for k in ("p", "cov", "low", "high", "interval", "first_level",
                               "first_level_failed", "evaluations")},
        "per_run": res["per_run"],
    })  # fmt: skip
    print(describe(res))
    print(f"results: {path}")
    return 0
