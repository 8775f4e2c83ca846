"""The `anfc` command. Each subcommand lives in its own module, which exposes
`register(subparsers)` adding its parser with `set_defaults(run=callable(args) -> int)`.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from anfc_jax import export_cache, run_dir, switches, xla_flags
from anfc_jax.controllers.errors import explain

# Modules that provide subcommands, in the order `anfc --help` lists them.
SUBCOMMAND_MODULES = (
    "anfc_jax.study",
    "anfc_jax.tune.cli",
    "anfc_jax.sweep.cli",
    "anfc_jax.falsify.cli",
    "anfc_jax.bench",
    "anfc_jax.compare.cli",
    "anfc_jax.identify.cli",
)


def default_cache_dir() -> Path:
    """User-level directory for JAX's persistent compilation cache ($ANFC_CACHE_DIR overrides)."""
    env = os.environ.get("ANFC_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "anfc-jax" / "jax"


def enable_compilation_cache(cache_dir: Path | None) -> None:
    """Turn on JAX's persistent compilation cache so a second run does not compile again, and
    the cache of exported closed-loop programs (`anfc_jax.export_cache`, in `cache_dir/exports`)
    so that it does not trace and lower them again either."""
    import jax

    if cache_dir is None:
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    export_cache.enable(cache_dir / "exports")


# Subcommands whose batches (plants, candidates, gradients) are sharded over every local
# device: on CPU they get one forced host device per core by default (see
# `configure_host_devices`); the others (paper, report, bench's own workers) run on one.
SHARDED_COMMANDS = ("sweep", "compare", "tune", "falsify")


def configure_host_devices(n: int) -> bool:
    """Split the CPU backend into n host devices, each running its kernels on one thread.

    Must run before JAX initialises its backends. One device per core roughly doubles a sharded
    sweep's throughput on 2 cores against one device with XLA's intra-op threads (see
    benchmarks/RESULTS.md). No-op (returns False) when n < 2 or XLA_FLAGS already sets a device
    count, or JAX's backends started; only the CPU backend is affected (GPU and TPU devices are
    not). The flags added are `xla_flags`'s to take out again (`without_added_host_devices`:
    what `anfc bench` gives its workers, each of which sets its own count).
    """
    return xla_flags.configure_host_devices(n)


def add_run_arguments(p: argparse.ArgumentParser, *, config: str, resume: str, example: str
                      ) -> None:  # fmt: skip
    """The arguments every config-driven subcommand shares: CONFIG, --out, --resume,
    --overwrite, --quiet and repeatable --set KEY=VALUE overrides."""
    p.add_argument("config", type=Path, help=config)
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--resume", action="store_true", help=resume)
    run_dir.add_overwrite_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a config value (dotted key, TOML value), e.g. {example}; repeatable",
    )


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    """The multi-process arguments (`jax.distributed`) of the subcommands that split their work
    over processes: --coordinator HOST:PORT --num-processes P --process-id p, or --distributed."""
    p.add_argument("--coordinator", help="jax.distributed coordinator HOST:PORT")
    p.add_argument("--num-processes", type=int, help="jax.distributed process count")
    p.add_argument("--process-id", type=int, help="jax.distributed index of this process")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() with cluster auto-detection",
    )


def init_distributed(args: argparse.Namespace) -> None:
    """Call `jax.distributed.initialize` if `add_distributed_arguments`' flags ask for it."""
    if args.coordinator or args.distributed:
        import jax

        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="anfc",
        description=(
            "Simulate an adaptive neuro-fuzzy hybrid position/force controller (ANFC) and a "
            "computed-torque baseline on a 3-DoF arm pressing on and sliding over a surface."
        ),
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="persistent JAX compilation cache directory (default: $ANFC_CACHE_DIR or "
        "~/.cache/anfc-jax/jax)",
    )
    parser.add_argument(
        "--no-cache", action="store_true", help="do not use the persistent compilation cache"
    )
    parser.add_argument(
        "--x64", action="store_true", help="enable 64-bit JAX (needed for --dtype float64)"
    )
    parser.add_argument(
        "--no-fusion",
        action="store_true",
        help="turn off XLA:CPU multi-output fusion and 512-bit vectors (on by default; see "
        "anfc_jax.xla_flags)",
    )
    parser.add_argument(
        "--traceback",
        action="store_true",
        help="on an error, show the traceback instead of one line (as ANFC_DEBUG=1 does)",
    )
    parser.add_argument(
        "--host-devices",
        type=int,
        default=None,
        metavar="N",
        help="CPU only: run as N host devices, one thread each (default: one per core for "
        f"{', '.join(SHARDED_COMMANDS)}, else 1); ignored if XLA_FLAGS sets a device count",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `anfc` console script."""
    try:  # every environment switch, before anything acts on one (`anfc_jax.switches`)
        switches.check_all()
    except switches.SwitchError as e:
        print(f"anfc: error: {e}", file=sys.stderr)
        return 2
    debug = switches.flag("ANFC_DEBUG", False)
    args = build_parser().parse_args(argv)
    run_dir.set_command_line(["anfc", *(sys.argv[1:] if argv is None else argv)])
    if args.host_devices is not None and args.host_devices < 1:
        raise SystemExit(f"anfc: error: --host-devices = {args.host_devices}: allowed >= 1")
    n_host = args.host_devices
    if n_host is None:
        n_host = xla_flags.cores() if args.command in SHARDED_COMMANDS else 1
    xla_flags.release_host_devices()  # the import's one device per core: this decides
    configure_host_devices(n_host)
    if args.no_fusion:
        os.environ[xla_flags.ENV_SWITCH] = "0"  # for this process and its workers
    xla_flags.configure()
    import jax

    if args.x64 or getattr(args, "dtype", None) == "float64":
        jax.config.update("jax_enable_x64", True)
    if not args.no_cache:
        enable_compilation_cache(args.cache_dir or default_cache_dir())
    try:
        return int(args.run(args) or 0)
    except Exception as e:
        # a user error (a bad value, file or directory, a missing optional dependency): one
        # line naming it; ANFC_DEBUG=1 shows the traceback
        if debug or args.traceback:
            raise
        message = user_error(e)  # also a plug-in controller's error, in one line
        if message is None:  # a bug of this package: its traceback
            raise
        print(f"anfc {args.command}: error: {message}", file=sys.stderr)
        return 2


def user_error(e: Exception) -> str | None:
    """The one line the command ends with for `e`, or None when `e` is no user error (a bug).

    A user error is a ValueError, an OSError or an ImportError, or any exception raised in
    the code of a controller from outside the package (`anfc_jax.controllers.errors.explain`:
    then the line names the controller, its route and the cause)."""
    err = explain(e)
    if err is not None:
        return str(err)
    if isinstance(e, ValueError | OSError | ImportError):
        return str(e)
    return None


if __name__ == "__main__":
    sys.exit(main())
