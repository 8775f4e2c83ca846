"""The output directory of a worst-case search.

Layout of DIR::

    anfc-run.json                 says that DIR holds a search (`anfc_jax.run_dir`)
    manifest.json                 config (canonical), its sha256, overrides, versions; first
    groups/<method>-<g>.parquet   the evaluations of one group of trials (the resume unit)
    evaluations.parquet           every evaluation, sorted by (method order, trial, index)
    summary.json                  per method: falsification rate, simulations to falsify, ...
    worst/<method>.npz, .png      the witnesses re-simulated with record=True, 3x3 panels
    best_vs_simulations.png       best rho found against simulations spent, per method
    report.md                     what was searched, the table, the witnesses
    margin.json, margin/          (with --margin) the robustness margin and its witness

Files are written atomically (`anfc_jax.atomic.atomic_file`): a group file that exists
is complete, which is all `--resume` needs; one torn from outside is named in a warning and
run again (`FalsifyStore.drop_unreadable`). ``anfc-run.json`` says the directory holds a search
(`anfc_jax.run_dir`).
"""

from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.falsify.config import FalsifyConfig
from anfc_jax.run_dir import MARKER as RUN_MARKER
from anfc_jax.sweep.store import (
    check_same_config,
    read_table,
    unreadable,
    wait_manifest,
    write_json,
    write_table,
)

MANIFEST = "manifest.json"
_GROUP_RE = re.compile(r"^(\w+)-(\d{4,})\.parquet$")


class FalsifyStore:
    """The files of one search directory (see module docstring)."""

    def __init__(self, out_dir: str | Path) -> None:
        self.root = Path(out_dir)
        self.groups_dir = self.root / "groups"

    def group_path(self, method: str, g: int) -> Path:
        return self.groups_dir / f"{method}-{g:04d}.parquet"

    def wait_manifest(self, cfg: FalsifyConfig, timeout_s: float) -> None:
        """(Processes other than 0.) Wait for process 0's manifest and check it is this config."""
        wait_manifest(self.root, cfg.canonical, timeout_s, time.sleep)

    def create(self, cfg: FalsifyConfig, resume: bool, versions: dict[str, str]) -> bool:
        """Start or reopen the search; True if it resumes one.

        Raises:
          ValueError: if DIR holds other files, or a search of another config, or a search and
            `resume` is not set.
        """
        path = self.root / MANIFEST
        manifest = {
            "format_version": 1,
            "kind": "falsify",
            "config": cfg.canonical,
            "config_hash": cfg.hash,
            "overrides": list(cfg.overrides),
            **versions,
        }
        if not path.is_file():
            if self.root.exists() and any(
                p.name != RUN_MARKER and not p.name.startswith(".tmp") for p in self.root.iterdir()
            ):
                raise ValueError(
                    f"{self.root} is not empty and holds no search manifest: choose a new --out"
                )
            write_json(path, manifest)
            return False
        if not resume:
            raise ValueError(
                f"{self.root} already holds a search: pass --resume (resume=True) to continue "
                "it, or choose a new --out"
            )
        check_same_config(json.loads(path.read_text()), cfg.canonical, self.root)
        return True

    def done(self) -> set[tuple[str, int]]:
        """(method, group) pairs whose file exists."""
        if not self.groups_dir.is_dir():
            return set()
        out = set()
        for p in self.groups_dir.iterdir():
            m = _GROUP_RE.match(p.name)
            if m:
                out.add((m.group(1), int(m.group(2))))
        return out

    def drop_unreadable(self, groups: list[tuple[str, int]]) -> list[tuple[str, int]]:
        """Delete the files of these groups that exist but cannot be read (torn from outside),
        each with a one-line warning on stderr, so that they run again; returns them."""
        done = self.done()
        dropped = []
        for method, g in groups:
            path = self.group_path(method, g)
            why = unreadable(path) if (method, g) in done else None
            if why is not None:
                print(f"anfc falsify: warning: {path} cannot be read ({why}): running group {g} "
                      f"of {method} again", file=sys.stderr)  # fmt: skip
                path.unlink()
                dropped.append((method, g))
        return dropped

    def write_group(self, method: str, g: int, table: dict[str, np.ndarray]) -> None:
        write_table(self.group_path(method, g), table, "parquet")

    def read_group(self, method: str, g: int) -> dict[str, np.ndarray]:
        return read_table(self.group_path(method, g))

    def write_json(self, name: str, obj: Any) -> None:
        write_json(self.root / name, obj)
