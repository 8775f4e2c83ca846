"""The rivals table of docs/rivals.md (docs/results/rivals/) is one command:

  anfc compare --out docs/results/rivals --mc-plants 20000 --budget 300 --trials 5 \\
      --controllers anfc,anfc:robust,anfc:tuned,ctm,ctm:tuned,pid_force,pid_force:tuned \\
      --controllers ctm_i,ctm_i:tuned,impedance,impedance:tuned,slotine_li,slotine_li:tuned

that is, every controller kind with its literal preset and its robust / tuned presets, on the
paper's six cases (10 s), on the first 20,000 plants of sweeps/robustness_100k.toml and in a
5 x 300-simulation hybrid worst-case search on sweeps/falsify_working.toml's box
(`anfc_jax.compare`). This script runs that command (any ARGS given replace its arguments),
and copies tuned gains into the package:

  python benchmarks/rivals_compare.py --install-tuned runs/tune_rivals   # copy tuned gains in
  python benchmarks/rivals_compare.py                                    # the command above
"""

from __future__ import annotations

import shlex
import shutil
import sys
from pathlib import Path

from anfc_jax import cli
from anfc_jax.controllers import registry
from anfc_jax.gains_io import load_gains

COMMAND = shlex.split(__doc__.split("\n\n")[1].replace("\\\n", " "))


def install_tuned(runs: Path) -> list[str]:
    """Copy runs/KIND/tuned_gains.json to anfc_jax/presets/KIND.tuned.json for each kind."""
    done = []
    for kind in registry.names():
        src = runs / kind / "tuned_gains.json"
        if src.is_file():
            load_gains(src)  # refuse a broken file before it ships
            shutil.copyfile(src, registry.PRESET_DIR / f"{kind}.tuned.json")
            done.append(kind)
    return done


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--install-tuned"] and len(argv) == 2:
        print("installed tuned presets:", ", ".join(install_tuned(Path(argv[1]))) or "none")
        return 0
    return cli.main(["compare", *(argv or COMMAND[2:])])


if __name__ == "__main__":
    sys.exit(main())
