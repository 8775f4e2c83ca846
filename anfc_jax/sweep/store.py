"""The output directory of a sweep: manifest, per-chunk result files, the merged table.

Layout of DIR::

    anfc-run.json            says that DIR holds a sweep (`anfc_jax.run_dir`)
    manifest.json            config (canonical), its sha256, overrides, versions; written first
    chunks/chunk-000042.parquet   rows of chunk 42 (every controller), one file per chunk
    results.parquet          every row, sorted by (controller order, index); at the end
    summary.json             wall time, throughput, devices, processes; at the end
    worst/<controller>.npz   time series of the k worst scenarios (optional)
    report/report.md + *.png the report (see report.py)

Every file is written atomically (`anfc_jax.atomic.atomic_file`), so a crash or kill -9 leaves
either the old file or the new one, never a torn one. A chunk file that exists is
complete, which is all `--resume` needs; one torn from outside (truncated, say) is found on
resume (`drop_unreadable`), named in a warning, and computed again. The directory is claimed
through `anfc_jax.run_dir` (its marker ``anfc-run.json`` says it holds a sweep). Tables are
Parquet (pyarrow, the "sweep" extra) or NPZ (numpy, no pickle); both read without this
package (`pandas.read_parquet`, `numpy.load`).
"""

from __future__ import annotations

import contextlib
import json
import re
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.atomic import atomic_file
from anfc_jax.jsonio import dump_json
from anfc_jax.run_dir import MARKER as RUN_MARKER
from anfc_jax.sweep.config import SweepConfig, config_hash, diff_keys

MANIFEST = "manifest.json"
_CHUNK_RE = re.compile(r"^chunk-(\d{6,})\.(parquet|npz)$")


def require_pyarrow() -> Any:
    """Import pyarrow.parquet, or explain how to get it."""
    try:
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError(
            "Parquet output needs pyarrow: pip install 'anfc-jax[sweep]' (or set "
            'format = "npz" in the sweep config)'
        ) from None
    return pq


def write_json(path: Path, obj: Any) -> None:
    """Write strict JSON atomically (NaN / inf as null: `anfc_jax.jsonio`)."""
    dump_json(path, obj, sort_keys=True)


def write_table(path: Path, table: dict[str, np.ndarray], fmt: str, tag: str = "") -> None:
    """Write a column table atomically as Parquet or NPZ."""
    if fmt == "parquet":
        pq = require_pyarrow()
        import pyarrow as pa

        t = pa.table({k: pa.array(v) for k, v in table.items()})
        with atomic_file(path, tag) as f:
            pq.write_table(t, f)
    else:
        with atomic_file(path, tag) as f:
            np.savez(f, **table)


def read_table(path: Path) -> dict[str, np.ndarray]:
    """Read a table written by `write_table` into numpy columns.

    Raises:
      ValueError: naming the file, if it is not a complete Parquet / NPZ table.
    """
    try:
        if path.suffix == ".parquet":
            pq = require_pyarrow()
            t = pq.read_table(path)
            return {name: _column(t.column(name)) for name in t.column_names}
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"{path} is not a complete {path.suffix[1:]} table ({e}): delete it and run again "
            "with --resume to write it again"
        ) from None


def unreadable(path: Path) -> str | None:
    """Why the table file at `path` cannot be read (truncated, not a table), or None if its
    footer (Parquet) or central directory (NPZ) reads, which a truncated file's does not."""
    try:
        if path.suffix == ".parquet":
            require_pyarrow().read_metadata(path)
        else:
            with zipfile.ZipFile(path) as z:
                z.namelist()
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        return str(e) or type(e).__name__
    return None


def _column(col: Any) -> np.ndarray:
    a = col.to_numpy()
    return a.astype(str) if a.dtype == object else a


def concat_tables(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate column tables with the same columns."""
    if not tables:
        return {}
    return {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}


class SweepStore:
    """The files of one sweep directory (see module docstring)."""

    def __init__(self, out_dir: str | Path, fmt: str = "parquet") -> None:
        self.root = Path(out_dir)
        self.fmt = fmt
        self.chunks_dir = self.root / "chunks"

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    @property
    def results_path(self) -> Path:
        return self.root / f"results.{self.fmt}"

    def chunk_path(self, c: int) -> Path:
        return self.chunks_dir / f"chunk-{c:06d}.{self.fmt}"

    # --------------------------------------------------------------------- manifest

    def read_manifest(self) -> dict[str, Any] | None:
        """The manifest, or None if there is none yet."""
        try:
            return json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            return None

    def create(self, manifest: dict[str, Any], resume: bool) -> bool:
        """Start or reopen the sweep; returns True if it resumes an existing one.

        Raises:
          ValueError: if DIR holds another sweep (or other files) and `resume` is not set, or
            if it holds a sweep of a different config.
        """
        old = self.read_manifest()
        if old is None:
            if self.root.exists() and any(
                p.name != RUN_MARKER and not p.name.startswith(".tmp") for p in self.root.iterdir()
            ):
                raise ValueError(
                    f"{self.root} is not empty and holds no sweep manifest: choose a new --out"
                )
            write_json(self.manifest_path, manifest)
            return False
        if not resume:
            raise ValueError(
                f"{self.root} already holds a sweep: pass --resume (resume=True) to continue "
                "it, or choose a new --out"
            )
        check_same_config(old, manifest["config"], self.root)
        return True

    def wait_manifest(self, canonical: dict[str, Any], timeout_s: float, sleep: Callable) -> None:
        """(Processes other than 0.) Wait for process 0's manifest and check it is this config."""
        wait_manifest(self.root, canonical, timeout_s, sleep)

    # ----------------------------------------------------------------------- chunks

    def done_chunks(self) -> set[int]:
        """Indices of the chunks whose file exists (complete, since writes are atomic)."""
        if not self.chunks_dir.is_dir():
            return set()
        out = set()
        for p in self.chunks_dir.iterdir():
            m = _CHUNK_RE.match(p.name)
            if m and m.group(2) == self.fmt:
                out.add(int(m.group(1)))
        return out

    def drop_unreadable(self, chunks: list[int], command: str = "anfc sweep") -> list[int]:
        """Delete the files of these chunks that exist but cannot be read (torn from outside),
        each with a one-line warning on stderr, so that they are computed again; returns
        their indices."""
        done = self.done_chunks()
        dropped = []
        for c in chunks:
            path = self.chunk_path(c)
            why = unreadable(path) if c in done else None
            if why is not None:
                print(f"{command}: warning: {path} cannot be read ({why}): running chunk {c} "
                      "again", file=sys.stderr)  # fmt: skip
                path.unlink()
                dropped.append(c)
        return dropped

    def clean_temp(self, process: int) -> None:
        """Remove this process's temporary files left by a crash (process 0: also the rest)."""
        pattern = f".tmp-p{process}-*"
        found = list(self.chunks_dir.glob(pattern)) if self.chunks_dir.is_dir() else []
        if process == 0:
            for d in (self.root, self.root / "worst", self.root / "report"):
                found += list(d.glob(".tmp-*")) if d.is_dir() else []
        for p in found:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def write_chunk(self, c: int, table: dict[str, np.ndarray], process: int = 0) -> None:
        write_table(self.chunk_path(c), table, self.fmt, tag=f"-p{process}")

    def read_chunk(self, c: int) -> dict[str, np.ndarray]:
        return read_table(self.chunk_path(c))

    def read_all_chunks(self, n_chunks: int) -> dict[str, np.ndarray]:
        """Every chunk's rows, in chunk order."""
        return concat_tables([self.read_chunk(c) for c in range(n_chunks)])


def wait_manifest(root: Path, canonical: dict[str, Any], timeout_s: float, sleep: Callable
                  ) -> None:  # fmt: skip
    """(Processes other than 0.) Wait for process 0's ``root/manifest.json`` and check that it
    records this config."""
    waited = 0.0
    path = root / MANIFEST
    while True:
        try:
            old = json.loads(path.read_text())
            break
        except FileNotFoundError:
            pass
        if waited > timeout_s:
            raise TimeoutError(f"no {MANIFEST} in {root} after {timeout_s:g} s")
        sleep(0.2)
        waited += 0.2
    check_same_config(old, canonical, root)


def wait_done(missing: Callable[[], int], what: str, timeout_s: float | None, quiet: bool,
              sleep: Callable = time.sleep) -> None:  # fmt: skip
    """(Process 0.) Wait until ``missing()`` (the count of `what` the other processes still
    owe) is 0; TimeoutError if it has not gone down for `timeout_s` seconds (None: wait on)."""
    told, left, since = False, missing(), time.monotonic()
    while left > 0:
        if not told and not quiet:
            print(f"waiting for the other processes' {what} ...", file=sys.stderr)
            told = True
        sleep(0.2)
        now = missing()
        if now < left:
            left, since = now, time.monotonic()
        elif timeout_s is not None and time.monotonic() - since > timeout_s:
            raise TimeoutError(
                f"{left} {what} still missing after {timeout_s:g} s without progress: did "
                "another process fail or not start? (rerun every process with --resume)"
            )


def check_same_config(old: dict[str, Any], canonical: dict[str, Any], root: Path) -> None:
    """Refuse to continue a sweep whose manifest records another config."""
    new_hash = config_hash(canonical)
    if old.get("config_hash") != new_hash:
        keys = diff_keys(old.get("config", {}), canonical)
        shown = ", ".join(keys[:8]) + (" ..." if len(keys) > 8 else "")
        raise ValueError(
            f"refusing to resume: {root} holds a sweep of a different config (hash "
            f"{str(old.get('config_hash'))[:12]}, this config {new_hash[:12]}); differing keys: "
            f"{shown or '?'}. Use the original config (and --set overrides) or a new --out"
        )


def manifest_for(cfg: SweepConfig, package_version: str, jax_version: str) -> dict[str, Any]:
    """The manifest of a sweep: its canonical config and hash, overrides, versions, layout."""
    return {
        "format_version": 1,
        "config": cfg.canonical,
        "config_hash": cfg.hash,
        "overrides": list(cfg.overrides),
        "package_version": package_version,
        "jax_version": jax_version,
        "n_chunks": cfg.n_chunks,
        "controllers": [s.label for s in cfg.controllers],
        "space_names": list(cfg.space.names),
        "varied": list(cfg.space.varied),
    }
