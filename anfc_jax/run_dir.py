"""What an output directory holds: every command that writes one claims it here first.

Each command that writes a directory (``anfc sweep``, ``tune``, ``falsify`` and its
``--margin`` / ``--probability`` modes, ``compare``, ``paper``) calls `claim` before it
computes anything. `claim` reads what the directory holds and

- accepts a directory that does not exist, is empty, or holds nothing but a marker (a run
  that stopped before writing anything), and writes the marker;
- refuses a directory that holds another kind of run, in one line naming it and the command
  that wrote it, e.g. ``runs/s holds a sweep (manifest.json, written by anfc sweep); anfc tune
  writes its own directory: choose another --out``;
- refuses a run of its own kind unless `resume` (continue it) or `overwrite` (delete what is
  in the directory and start again) is set;
- refuses a non-empty directory that holds no run it recognises (choose another --out:
  nothing there is deleted, whatever the flags).

The marker is ``anfc-run.json``: ``{"kind", "command", "package_version", "created"`` (UTC,
ISO 8601) ``, "argv"}`` (the command line when run through ``anfc``, else the calling
program's ``sys.argv``), written atomically (`anfc_jax.jsonio.dump_json`). A directory
written before the marker existed is recognised by the files of its kind (a `Kind`'s
``files``), so old runs are protected too; resuming one adds the marker. `require` is the
reader's side: ``anfc report`` on a directory another command wrote says which command reads
it.

`check` makes `claim`'s refusals without touching anything (for a command that prints
before it runs); `discard` deletes a run's directory, never a directory of other files. With
several processes (``anfc sweep`` / ``falsify`` under `jax.distributed`) process 0 claims the
directory and the others find its run there; ``--overwrite`` is refused with more than one
process. The library functions behind the commands claim their directories too
(`anfc_jax.sweep.run_sweep`, `anfc_jax.tune.run_tuning`, `anfc_jax.falsify.find_worst`,
`anfc_jax.compare.run_compare`, `anfc_jax.study.run_paper_study`), except those of
``--margin`` and ``--probability`` (`anfc_jax.falsify.robustness_margin` and
`anfc_jax.falsify.probability.failure_probability`): there the command claims it.

The kinds are an open set: a new command adds its `Kind` to `KINDS` (one `add_kind` call)
and calls `claim` with its name.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from anfc_jax.jsonio import dump_json

__all__ = [
    "KINDS",
    "MARKER",
    "Found",
    "Kind",
    "add_kind",
    "add_overwrite_argument",
    "check",
    "claim",
    "describe",
    "discard",
    "require",
    "set_command_line",
]

MARKER = "anfc-run.json"


@dataclasses.dataclass(frozen=True)
class Kind:
    """One kind of output directory.

    Attributes:
      name: recorded in the marker ("sweep").
      what: the run in words, with its article ("a sweep").
      command: the command that writes it ("anfc sweep").
      files: how a directory without a marker is recognised as this kind: ``NAME`` (that file
        or folder exists), ``NAME:KEY`` (the JSON object in NAME has KEY) or ``NAME:KEY=VALUE``
        (and KEY's value is the string VALUE); any one of them is enough.
      report: the file in the directory that a user reads ("report/report.md").
      resumable: whether the command continues an interrupted run (`claim`'s `resume`); for the
        others `resume` means "compute it again in place".
    """

    name: str
    what: str
    command: str
    files: tuple[str, ...]
    report: str
    resumable: bool = True


KINDS: dict[str, Kind] = {}


def add_kind(kind: Kind) -> Kind:
    """Register `kind` (the order of registration is the order `describe` tries their files)."""
    KINDS[kind.name] = kind
    return kind


# The kinds, one entry each: (name, what, command, files, report[, resumable]).
add_kind(Kind("sweep", "a sweep", "anfc sweep", ("manifest.json:n_chunks", "chunks"),
              "report/report.md"))  # fmt: skip
add_kind(Kind("tune", "a tuning run", "anfc tune",
              ("checkpoint.npz", "tuned_gains.json", "manifest.json:version"),
              "evaluation.md"))  # fmt: skip
add_kind(Kind("falsify", "a falsify search", "anfc falsify",
              ("manifest.json:kind=falsify", "groups"), "report.md"))  # fmt: skip
add_kind(Kind("margin", "a robustness margin", "anfc falsify --margin", ("margin.json",),
              "margin.json", resumable=False))  # fmt: skip
add_kind(Kind("probability", "a probability estimate", "anfc falsify --probability",
              ("probability.json",), "probability.json", resumable=False))  # fmt: skip
add_kind(Kind("compare", "a comparison", "anfc compare", ("manifest.json:entries", "parts"),
              "table.md"))  # fmt: skip
add_kind(Kind("paper", "a paper study", "anfc paper", ("metrics.json", "metrics.csv"),
              "metrics.csv", resumable=False))  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Found:
    """What `describe` found in a directory.

    Attributes:
      kind: the kind's name (one this version may not know, from a newer marker), or None for
        files that are no run this package recognises.
      what, command: as in `Kind` (for an unknown kind, from its marker).
      evidence: the file it was recognised by (the marker, or one of its kind's ``files``).
      marker: the marker's content, None when there is none.
    """

    kind: str | None
    what: str
    command: str
    evidence: str
    marker: dict[str, Any] | None = None

    def __str__(self) -> str:
        if self.kind is None:
            return f"files that are no anfc run (no {MARKER})"
        return f"{self.what} ({self.evidence}, written by {self.command})"


_argv: list[str] | None = None


def set_command_line(argv: list[str] | None) -> None:
    """Record the command line the markers written from now on keep (None: ``sys.argv``)."""
    global _argv
    _argv = None if argv is None else list(argv)


def add_overwrite_argument(p: argparse.ArgumentParser) -> None:
    """--overwrite, with the same meaning in every command that writes a directory."""
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run of this command already in --out (everything in it is deleted "
        "first); a directory of another command, or of files that are no run, is never touched",
    )


def _entries(root: Path) -> list[str]:
    """The names in root, without the temporary files an interrupted atomic write leaves."""
    return [p.name for p in root.iterdir() if not p.name.startswith(".tmp")]


def _matches(root: Path, sig: str, cache: dict[str, Any]) -> bool:
    name, colon, test = sig.partition(":")
    path = root / name
    if not colon:
        return path.exists()
    if name not in cache:
        try:
            cache[name] = json.loads(path.read_text())
        except (OSError, ValueError):
            cache[name] = None
    doc = cache[name]
    if not isinstance(doc, dict):
        return False
    key, eq, value = test.partition("=")
    return key in doc and (not eq or doc[key] == value)


def _read_marker(root: Path) -> dict[str, Any]:
    path = root / MARKER
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a readable run marker ({e}): choose another --out") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("kind"), str):
        raise ValueError(f"{path} is not a run marker (no \"kind\"): choose another --out")
    return doc


def describe(root: str | Path) -> Found | None:
    """What `root` holds; None if it does not exist, is empty or holds only a marker.

    Raises:
      ValueError: if root is a file, or its marker cannot be read.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"--out {root} is a file, not a directory: choose another --out")
    if not root.is_dir():
        return None
    names = _entries(root)
    if MARKER in names:
        doc = _read_marker(root)
        if names == [MARKER]:
            return None
        k = KINDS.get(doc["kind"])
        article = "an" if doc["kind"][:1] in tuple("aeiou") else "a"
        what = k.what if k else f"{article} {doc['kind']} run"
        command = k.command if k else str(doc.get("command") or f"anfc {doc['kind']}")
        return Found(doc["kind"], what, command, MARKER, doc)
    if not names:
        return None
    cache: dict[str, Any] = {}
    for k in KINDS.values():
        for sig in k.files:
            if _matches(root, sig, cache):
                return Found(k.name, k.what, k.command, sig.partition(":")[0])
    return Found(None, "files that are no anfc run", "", "")


def _write_marker(root: Path, kind: Kind) -> None:
    import anfc_jax  # for its version, at call time: the package's __init__ is not loaded yet here

    dump_json(root / MARKER, {
        "kind": kind.name,
        "command": kind.command,
        "package_version": anfc_jax.__version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "argv": list(sys.argv) if _argv is None else _argv,
    })  # fmt: skip


def _clear(root: Path) -> None:
    for p in root.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def check(root: str | Path, kind: str, *, resume: bool = False, overwrite: bool = False
          ) -> Found | None:  # fmt: skip
    """`claim`'s refusals without its effects (nothing is created, deleted or written): what
    root holds (None: nothing), if a run of `kind` may start or continue there."""
    k = KINDS[kind]
    root = Path(root)
    if resume and overwrite:
        raise ValueError("--resume and --overwrite: choose one")
    found = describe(root)
    if found is not None and found.kind is None:
        raise ValueError(
            f"{root} is not empty and holds no anfc run (no {MARKER}, nor the files of one); "
            f"{k.command} writes its own directory: choose another --out"
        )
    if found is not None and found.kind != kind:
        raise ValueError(
            f"{root} holds {found}; {k.command} writes its own directory: choose another --out"
        )
    if found is not None and not (overwrite or resume):
        hint = "--resume to continue it or " if k.resumable else ""
        raise ValueError(
            f"{root} already holds {found}: pass {hint}--overwrite to replace it, or choose "
            "another --out"
        )
    return found


def claim(root: str | Path, kind: str, *, resume: bool = False, overwrite: bool = False) -> bool:
    """Make `root` this run's directory (see the module docstring); True if a run of this kind
    is there and `resume` continues it.

    Args:
      root: the output directory (created if missing).
      kind: a name in `KINDS`.
      resume: continue the run of this kind in root (accepted, and False returned, when root
        holds none: the command decides whether that is an error).
      overwrite: delete everything in root first if it holds a run of this kind.

    Raises:
      ValueError: root holds another kind of run, files that are no run, or a run of this kind
        and neither flag is set; or both flags are set (`check`).
      OSError: root cannot be created.
    """
    k = KINDS[kind]
    root = Path(root)
    found = check(root, kind, resume=resume, overwrite=overwrite)
    resumed = False
    if found is not None:
        if overwrite:
            _clear(root)
        else:
            resumed = True
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"--out {root}: cannot create the directory ({e.strerror or e})") from e
    if found is None or found.marker is None or overwrite:
        _write_marker(root, k)
    return resumed


def discard(root: str | Path) -> None:
    """Delete `root` if it holds an anfc run (of any kind) or nothing; refuse anything else."""
    root = Path(root)
    found = describe(root)
    if found is not None and found.kind is None:
        raise ValueError(f"{root} is not empty and holds no anfc run: not deleting it")
    if root.is_dir():
        shutil.rmtree(root)


def require(root: str | Path, kind: str, reader: str) -> None:
    """Refuse, naming the command that reads it, a directory that holds another kind of run
    than `reader` (e.g. "anfc report") reads; an empty or unrecognised one is the reader's
    to refuse with what it misses."""
    root = Path(root)
    found = describe(root)
    if found is None or found.kind is None or found.kind == kind:
        return
    k = KINDS.get(found.kind)
    there = f" ({k.report})" if k else ""
    raise ValueError(
        f"{root} holds {found}: {found.command} writes its report there{there}; {reader} "
        f"reads {KINDS[kind].what}'s directory"
    )
