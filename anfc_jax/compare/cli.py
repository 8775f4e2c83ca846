"""`anfc compare --out DIR [--resume | --overwrite] [--controllers LIST] [--parts paper,mc,worst]
...`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from anfc_jax import run_dir, switches
from anfc_jax.compare.entries import default_specs, known_controllers, parse_entries
from anfc_jax.scenario import PAPER_CASES

PARTS = ("paper", "mc", "worst")

EXAMPLE = """examples:
  anfc compare --out runs/cmp --controllers anfc,anfc:robust,slotine_li:tuned
  anfc compare --out runs/cmp --controllers anfc,ctm --parts paper,mc --mc-plants 2000
  anfc compare --out runs/cmp --resume                       # after an interruption
  anfc compare --out runs/cmp --mc-config sweeps/smoke.toml --set mc.seed=1 \\
      --worst-config sweeps/falsify_smoke.toml --set worst.falsify.screen=8

A controller is NAME (its default preset), NAME:PRESET or NAME:GAINS_FILE; its label in the
outputs is the spec as written. Each finished (controller, part) is saved in DIR/parts at once:
--resume skips the finished ones.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `compare` subcommand."""
    p = subparsers.add_parser(
        "compare",
        help="rank controllers on the paper cases, a Monte Carlo sweep and a worst-case search",
        description=(
            "Run each controller on the paper's cases, on the first N plants of a sweep "
            "config's space (success and divergence with Wilson 95%% intervals) and in a "
            "fixed-budget worst-case search on a falsify config's box; write table.md, "
            "results.json and figures/ to DIR."
        ),
        epilog=EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--controllers",
        action="append",
        default=None,
        metavar="LIST",
        help=f"comma-separated controllers: {known_controllers()}; repeatable. Default: "
        + ",".join(default_specs()),
    )
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"comma-separated parts to run (default {','.join(PARTS)})")  # fmt: skip
    p.add_argument("--cases", default=",".join(PAPER_CASES),
                   help="comma-separated paper cases (default all)")  # fmt: skip
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time (s) of the paper cases and the Monte Carlo plants "
                   "(default 10 s and the sweep config's)")  # fmt: skip
    p.add_argument("--mc-config", type=Path, default=Path("sweeps/robustness_100k.toml"),
                   help="sweep config whose space and spec the Monte Carlo part uses "
                   "(default %(default)s)")  # fmt: skip
    p.add_argument(
        "--mc-plants",
        type=int,
        default=20000,
        metavar="N",
        help="Monte Carlo on the config's first N plants (default %(default)s)",
    )
    p.add_argument("--worst-config", type=Path, default=Path("sweeps/falsify_working.toml"),
                   help="falsify config whose box, horizon and spec the worst-case search "
                   "uses (default %(default)s)")  # fmt: skip
    p.add_argument(
        "--budget",
        type=int,
        default=300,
        help="simulations per worst-case trial (default %(default)s)",
    )
    p.add_argument(
        "--trials", type=int, default=5, help="seeded worst-case trials (default %(default)s)"
    )
    p.add_argument(
        "--work",
        type=Path,
        default=None,
        help="where the sweeps and searches behind the parts run (default DIR/work)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the comparison in DIR: finished results are not recomputed",
    )
    run_dir.add_overwrite_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress lines or bars")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a value of the sweep config (mc.KEY) or the falsify config (worst.KEY), "
        "dotted key, TOML value, e.g. --set mc.seed=1 --set worst.falsify.screen=8; repeatable",
    )
    p.set_defaults(run=_run)


def _list(option: str, text: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in allowed]
    if bad or not items:
        raise ValueError(f"{option} {text!r}: allowed a comma-separated list of "
                         f"{', '.join(allowed)}")  # fmt: skip
    return items


def _positive(option: str, v: int | float) -> None:
    if not v > 0:
        raise ValueError(f"{option} = {v}: allowed > 0")


def split_overrides(items: list[str]) -> dict[str, tuple[str, ...]]:
    """{"mc": (...), "worst": (...)}: each --set mc.KEY=VALUE / worst.KEY=VALUE, unprefixed."""
    out: dict[str, list[str]] = {"mc": [], "worst": []}
    for item in items:
        prefix, dot, rest = item.partition(".")
        if prefix not in out or not dot:
            raise ValueError(f"--set {item!r}: KEY must start with mc. (the sweep config) or "
                             "worst. (the falsify config)")  # fmt: skip
        out[prefix].append(rest)
    return {k: tuple(v) for k, v in out.items()}


def build_parts(args: argparse.Namespace) -> list[Any]:
    """The parts the arguments ask for, in the order paper, mc, worst."""
    # the simulator and the sweep / falsify machinery load when the command runs, not with
    # every `anfc` parser
    from anfc_jax.compare.parts import MonteCarloPart, PaperPart, WorstPart

    names = _list("--parts", args.parts, PARTS)
    sets = split_overrides(args.overrides)
    for option in ("mc_plants", "budget", "trials", "duration"):
        if getattr(args, option) is not None:
            _positive("--" + option.replace("_", "-"), getattr(args, option))
    parts: list[Any] = []
    if "paper" in names:
        parts.append(PaperPart(_list("--cases", args.cases, PAPER_CASES),
                               10.0 if args.duration is None else args.duration))  # fmt: skip
    if "mc" in names:
        parts.append(MonteCarloPart(args.mc_config, args.mc_plants, sets["mc"], args.duration))
    if "worst" in names:
        parts.append(WorstPart(args.worst_config, args.budget, args.trials, sets["worst"]))
    return parts


def _run(args: argparse.Namespace) -> int:
    from anfc_jax.compare.run import run_compare  # loaded when the command runs, as above

    try:
        entries = parse_entries(args.controllers or ",".join(default_specs()))
        parts = build_parts(args)
        settings = {
            "parts": [p.name for p in parts],
            "cases": args.cases,
            "duration": args.duration,
            "mc_config": str(args.mc_config),
            "mc_plants": args.mc_plants,
            "worst_config": str(args.worst_config),
            "budget": args.budget,
            "trials": args.trials,
            "overrides": list(args.overrides),
        }
        run_dir.check(args.out, "compare", resume=args.resume, overwrite=args.overwrite)
        if not args.quiet:
            print(f"compare: {', '.join(e.label for e in entries)}; parts "
                  f"{', '.join(p.name for p in parts)} -> {args.out}", file=sys.stderr)  # fmt: skip
        run_compare(entries, parts, args.out, work=args.work, resume=args.resume,
                    quiet=args.quiet, settings=settings, overwrite=args.overwrite)  # fmt: skip
    except (ValueError, ImportError) as e:
        if switches.flag("ANFC_DEBUG", False) or getattr(args, "traceback", False):
            raise  # asked for the traceback (`anfc --traceback`)
        print(f"anfc compare: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        print((args.out / "table.md").read_text())
    print(f"results: {args.out / 'table.md'}, {args.out / 'results.json'}, "
          f"{args.out / 'figures'}")  # fmt: skip
    return 0
