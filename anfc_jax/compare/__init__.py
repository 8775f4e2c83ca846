"""Controllers side by side: the paper cases, a Monte Carlo sweep and a worst-case search.

Modules: `entries` (what is compared: "NAME", "NAME:PRESET" or "NAME:GAINS_FILE", resolved
once), `parts` (the paper cases, the Monte Carlo part with Wilson intervals, the fixed-budget
worst-case search, each for one controller), `run` (`run_compare`: every part for every
controller into a directory, each result stored as it finishes, resumable), `report`
(results.json, table.md, figures), `cli` (`anfc compare`).

Command line::

    anfc compare --out runs/cmp --controllers anfc,anfc:robust,slotine_li:tuned
    anfc compare --out runs/cmp --resume

Python::

    from anfc_jax.compare import MonteCarloPart, PaperPart, parse_entries, run_compare
    doc = run_compare(parse_entries("anfc,ctm"), [PaperPart(("nominal", "mass"))], "runs/c")
"""

from anfc_jax._lazy import lazy_getattr
from anfc_jax.compare.entries import Entry, parse_entries, parse_entry, resolve_controller

__all__ = [
    "Entry",
    "MonteCarloPart",
    "PaperPart",
    "WorstPart",
    "parse_entries",
    "parse_entry",
    "resolve_controller",
    "run_compare",
]


# The parts and the runner load on first use, so that `anfc` (which imports every
# subcommand's module to build its parser, this package's `cli` among them) does not load the
# sweep and falsify machinery and their optional dependencies (scipy) at start-up.
_LAZY = {
    "MonteCarloPart": "parts",
    "PaperPart": "parts",
    "WorstPart": "parts",
    "run_compare": "run",
}

__getattr__ = lazy_getattr(__name__, _LAZY)
