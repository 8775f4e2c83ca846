"""Running a comparison into a directory, one (entry, part) result at a time, resumably.

Layout of the output directory::

    anfc-run.json            says that DIR holds a comparison (`anfc_jax.run_dir`)
    manifest.json            what was asked: entries, parts and their settings
    parts/PART/LABEL.json    one finished (entry, part): {"label", "key", "result"}
    work/PART/LABEL/         the sweep / falsify run behind it (resumable on its own)
    results.json, table.md, figures/   written from the stored results at the end

Each result is written atomically as soon as it is finished; with ``resume`` a stored result
whose key matches is read back instead of computed, and one whose key differs is refused (the
settings changed: choose a new directory).
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from anfc_jax import run_dir
from anfc_jax.compare.entries import Entry
from anfc_jax.compare.report import write_outputs
from anfc_jax.jsonio import to_strict
from anfc_jax.sweep.store import write_json

Part = Any  # PaperPart, MonteCarloPart or WorstPart (anfc_jax.compare.parts)


def file_label(label: str) -> str:
    """A file name for a label: characters other than letters, digits, '-', '_' become '_'
    (with a short hash of the label when that changed it, so two labels never share a file)."""
    safe = re.sub(r"[^A-Za-z0-9_-]", "_", label)
    if safe == label:
        return safe
    return f"{safe}-{hashlib.sha256(label.encode()).hexdigest()[:6]}"


def _prepare_dir(out: Path, resume: bool, overwrite: bool) -> None:
    if resume and not out.is_dir():
        raise ValueError(f"--resume: {out} does not exist (nothing to resume)")
    run_dir.claim(out, "compare", resume=resume, overwrite=overwrite)


def _stored(path: Path, key: dict[str, Any]) -> dict[str, Any] | None:
    """The stored result at path if its key matches; None if there is none."""
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}): delete it to compute it again") from None
    if saved.get("key") != to_strict(key):
        raise ValueError(
            f"{path} was computed with other settings than these: choose a new --out, or delete "
            "it to compute it again"
        )
    return saved["result"]


def run_compare(
    entries: Sequence[Entry],
    parts: Sequence[Part],
    out: str | Path,
    *,
    work: str | Path | None = None,
    resume: bool = False,
    quiet: bool = True,
    settings: dict[str, Any] | None = None,
    on_result: Callable[[str, str], None] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run every part for every entry into `out` and write results.json, table.md, figures.

    Args:
      entries: the controllers (see `anfc_jax.compare.entries.parse_entries`).
      parts: the parts to run, in order (see `anfc_jax.compare.parts`).
      out: the output directory (new or empty, unless resuming; a directory of another
        command is refused: `anfc_jax.run_dir.claim`).
      work: where the sweeps and searches behind the parts run (default ``out/work``).
      resume: continue in `out`: stored results are read back, not computed again.
      quiet: no progress lines or bars.
      settings: recorded as they are in the manifest and results.json.
      on_result: called as on_result(part, label) after each result is computed (not when it
        is read back).
      overwrite: replace the comparison in `out`, and the sweeps and searches of its parts in
        `work` (each deleted before it runs again).

    Returns:
      The results, as written to results.json (non-finite numbers as None).
    """
    out = Path(out)
    _prepare_dir(out, resume, overwrite)
    work = out / "work" if work is None else Path(work)
    labels = [e.label for e in entries]
    manifest = {"entries": labels, "parts": [p.name for p in parts], "settings": settings or {}}
    write_json(out / "manifest.json", manifest)
    results: dict[str, dict[str, Any]] = {p.name: {} for p in parts}
    todo = [(p, e) for p in parts for e in entries]
    t0, computed = time.perf_counter(), 0
    for i, (part, entry) in enumerate(todo, 1):
        key = part.key(entry)
        path = out / "parts" / part.name / f"{file_label(entry.label)}.json"
        res = _stored(path, key) if resume else None
        if res is None:
            part_work = work / part.name / file_label(entry.label)
            if overwrite:
                run_dir.discard(part_work)
            res = part.run(entry, part_work, resume, quiet)
            write_json(path, {"label": entry.label, "key": key, "result": res})
            res = json.loads(path.read_text())["result"]
            computed += 1
            if on_result is not None:
                on_result(part.name, entry.label)
        results[part.name][entry.label] = res
        if not quiet:
            _progress_line(i, len(todo), part.name, entry.label, time.perf_counter() - t0,
                           computed, len(todo) - i)  # fmt: skip
    doc = {
        "controllers": {e.label: e.describe() for e in entries},
        "paper_cases": results.get("paper", {}),
        "monte_carlo": {"controllers": results.get("mc", {})},
        "worst_case": results.get("worst", {}),
        "settings": settings or {},
        "note": "null stands for a number that is not finite (e.g. a quantile over diverged runs)",
    }
    doc = to_strict(doc)
    write_outputs(doc, out)
    return doc


def _progress_line(i: int, n: int, part: str, label: str, elapsed: float, computed: int,
                   left: int) -> None:  # fmt: skip
    """One line per finished (entry, part) on stderr, with a rough estimate of the time left."""
    eta = ""
    if computed and left:
        eta = f", about {elapsed / computed * left / 60:.1f} min left"
    print(f"compare [{i}/{n}] {part} {label} done ({elapsed:.0f} s{eta})", file=sys.stderr,
          flush=True)  # fmt: skip
