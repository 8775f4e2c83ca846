"""The `anfc` command. Each subcommand lives in its own module, which exposes
`register(subparsers)` adding its parser with `set_defaults(run=callable(args) -> int)`.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

# Modules that provide subcommands, in the order `anfc --help` lists them.
SUBCOMMAND_MODULES = ("anfc_jax.study", "anfc_jax.tune.cli", "anfc_jax.sweep.cli", "anfc_jax.bench")


def default_cache_dir() -> Path:
    """User-level directory for JAX's persistent compilation cache ($ANFC_CACHE_DIR overrides)."""
    env = os.environ.get("ANFC_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "anfc-jax" / "jax"


def enable_compilation_cache(cache_dir: Path | None) -> None:
    """Turn on JAX's persistent compilation cache so a second run does not compile again."""
    import jax

    if cache_dir is None:
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `anfc` console script."""
    args = build_parser().parse_args(argv)
    import jax

    if args.x64 or getattr(args, "dtype", None) == "float64":
        jax.config.update("jax_enable_x64", True)
    if not args.no_cache:
        enable_compilation_cache(args.cache_dir or default_cache_dir())
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
