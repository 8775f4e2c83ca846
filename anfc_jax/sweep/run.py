"""Running a sweep: one compiled, sharded, vmapped rollout per controller, chunk by chunk.

Per controller, one function is compiled ahead of time for the whole sweep (`jax.jit(...)
.lower(...).compile()`, so a chunk can never trigger a recompile): the chunk is padded to a
multiple of (local devices x tile) rows, sharded over a 1-D mesh of the process's devices with
`NamedSharding`, and inside `shard_map` each device runs `lax.map` over tiles of `tile` rows of
`vmap(rollout)` with ``record=False`` (metrics reduced in the scan, memory O(chunk)). Padding
rows repeat the chunk's last scenario and are dropped.

Multi-process (``jax.distributed``): process p of P computes the chunks c with c % P == p on
its own devices and writes them to the shared output directory; process 0 writes the manifest
first, waits for every chunk, then merges, keeps the worst time series and writes the report::

    # on each host (or twice on one machine), p = 0 .. P-1:
    anfc sweep sweeps/robustness_100k.toml --out runs/r100k \\
        --coordinator HOST0:12345 --num-processes P --process-id p

(``--distributed`` instead lets `jax.distributed.initialize()` detect SLURM / Cloud TPU / MPI.)
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from anfc_jax import __version__, run_dir
from anfc_jax._pytree import cast_floats
from anfc_jax.experiment import progress
from anfc_jax.loop import LoopSpec, rollout
from anfc_jax.metrics import METRIC_NAMES, meets_spec
from anfc_jax.sweep.config import SweepConfig, load_config
from anfc_jax.sweep.report import write_report
from anfc_jax.sweep.store import (
    SweepStore,
    concat_tables,
    manifest_for,
    wait_done,
    write_json,
    write_table,
)
from anfc_jax.sweep.worst import keep_worst

AXIS = "batch"


def padded_batch(chunk_rows: int, n_devices: int, tile: int) -> int:
    """Rows of the compiled call: chunk_rows rounded up to a multiple of n_devices * tile."""
    unit = n_devices * tile
    return -(-chunk_rows // unit) * unit


_RUNNERS: dict[Any, Any] = {}


def build_runner(
    cfg: SweepConfig, kind: str, mesh: Mesh, noisy: bool, example: tuple[Any, ...]
) -> Callable[..., dict[str, jax.Array]]:
    """The AOT-compiled chunk function (sc, gains, keys, dt, transient) -> metrics (sharded).

    Compiled once per process for a given (controller, steps, integrator, noise, tile, input
    shapes, mesh); later sweeps with the same layout reuse it.
    """
    leaves, tree = jax.tree_util.tree_flatten(example)
    key = (
        kind,
        cfg.n_steps,
        cfg.integrator,
        noisy,
        cfg.tile,
        tree,
        tuple((a.shape, str(a.dtype)) for a in leaves),
        tuple(mesh.devices.flat),
    )
    if key not in _RUNNERS:
        _RUNNERS[key] = _compile_runner(cfg, kind, mesh, noisy, example)
    return _RUNNERS[key]


def _compile_runner(
    cfg: SweepConfig, kind: str, mesh: Mesh, noisy: bool, example: tuple[Any, ...]
) -> Callable[..., dict[str, jax.Array]]:
    tile = cfg.tile

    def local(sc, gains, keys, dt, transient):
        # natively batched, `tile` rows at a time: every tile is the same compiled loop, so a
        # row does not depend on the chunk size or the device count
        spec = LoopSpec(kind, cfg.n_steps, integrator=cfg.integrator, noisy=noisy, tile=tile)
        m, _ = rollout(sc, gains, keys, dt, transient, spec)
        return m

    row, rep = P(AXIS), P()
    fn = jax.shard_map(
        local, mesh=mesh, in_specs=(row, rep, row, rep, rep), out_specs=row, check_vma=False
    )
    return jax.jit(fn).lower(*example).compile()


class _Plan:
    """Which chunks this process computes, and the devices it shards them over."""

    def __init__(self, cfg: SweepConfig) -> None:
        self.process, self.n_processes = jax.process_index(), jax.process_count()
        self.devices = jax.local_devices()
        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        self.rows = NamedSharding(self.mesh, P(AXIS))
        self.rep = NamedSharding(self.mesh, P())
        self.batch = padded_batch(min(cfg.chunk_size, cfg.n), len(self.devices), cfg.tile)
        self.mine = [c for c in range(cfg.n_chunks) if c % self.n_processes == self.process]


def _chunk_indices(cfg: SweepConfig, c: int, batch: int) -> tuple[np.ndarray, int]:
    lo, hi = c * cfg.chunk_size, min((c + 1) * cfg.chunk_size, cfg.n)
    idx = np.arange(lo, hi, dtype=np.int64)
    return np.concatenate([idx, np.full(batch - len(idx), hi - 1, np.int64)]), hi - lo


def chunk_rows(
    cfg: SweepConfig,
    label: str,
    idx: np.ndarray,
    values: Mapping[str, np.ndarray],
    metrics: Mapping[str, np.ndarray],
) -> dict[str, np.ndarray]:
    """The stored rows of one controller on one chunk (columns: see `columns`)."""
    b = len(idx)
    rows: dict[str, np.ndarray] = {
        "index": idx.astype(np.int64),
        "controller": np.full(b, label),
    }
    for n in cfg.space.names:
        v = np.asarray(values[n])[:b]
        rows[n] = v.astype(str) if v.dtype.kind in "US" else v.astype(np.float64)
    for m in METRIC_NAMES:
        a = np.asarray(metrics[m])[:b]
        rows[m] = a.astype(bool) if m == "diverged" else a.astype(np.float64)
    rows["success"] = meets_spec(rows, cfg.success)
    return rows


def _as_frame(table: dict[str, np.ndarray]) -> Any:
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - depends on the environment
        return table
    return pd.DataFrame(table)


def run_sweep(
    config: str | Path | Mapping[str, Any],
    out_dir: str | Path,
    *,
    resume: bool = False,
    overrides: Iterable[str] = (),
    quiet: bool = True,
    manifest_timeout_s: float = 600.0,
    overwrite: bool = False,
) -> Any:
    """Run (or resume) a sweep into `out_dir` and return its results table.

    Args:
      config: a TOML path or a config dict (see `anfc_jax.sweep.config`).
      out_dir: the output directory (created; must be new or empty unless resuming).
      resume: continue the sweep already in `out_dir` (refused if its config differs); a chunk
        file that cannot be read (torn from outside) is computed again, with a warning.
      overrides: ``KEY=VALUE`` strings applied to the config and recorded in the manifest.
      quiet: no progress bar (it is also off when stderr is not a terminal).
      manifest_timeout_s: (processes > 0) how long to wait for process 0's manifest.
      overwrite: replace the sweep already in `out_dir` (one process only). A directory of
        another command, or not empty without a run, is refused whatever the flags (see
        `anfc_jax.run_dir.claim`).

    Returns:
      One row per (controller, scenario): index, controller, the space's values, every metric
      of `anfc_jax.metrics.METRIC_NAMES` and `success`; a pandas DataFrame if pandas is
      installed, else a dict of numpy arrays. With several processes, process 0 returns every
      row and the others their own.
    """
    t_start = time.perf_counter()
    cfg = load_config(config, overrides)
    if cfg.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "config.dtype = 'float64' needs 64-bit JAX: call jax.config.update("
            "'jax_enable_x64', True) first (the CLI does it for you)"
        )
    plan = _Plan(cfg)
    store = SweepStore(out_dir, cfg.format)
    manifest = manifest_for(cfg, __version__, jax.__version__)
    if overwrite and plan.n_processes > 1:
        raise ValueError("--overwrite runs in one process: empty --out first, or choose another")
    if plan.process == 0:
        run_dir.claim(out_dir, "sweep", resume=resume, overwrite=overwrite)
        resumed = store.create(manifest, resume)
    else:
        store.wait_manifest(cfg.canonical, manifest_timeout_s, time.sleep)
        resumed = resume
    store.clean_temp(plan.process)
    if resumed:
        store.drop_unreadable(plan.mine)
    todo = [c for c in plan.mine if c not in store.done_chunks()]
    mine_rows = sum(_chunk_indices(cfg, c, plan.batch)[1] for c in plan.mine)
    todo_rows = sum(_chunk_indices(cfg, c, plan.batch)[1] for c in todo)

    dtype = cfg.jax_dtype
    noisy = cfg.space.may_be_noisy
    t0 = time.perf_counter()
    runners, gains, scalars = {}, {}, []
    if todo and not quiet:
        print(
            f"{cfg.name}: {len(todo)} chunk(s) to run; compiling {len(cfg.controllers)} "
            f"controller(s) for {plan.batch} rows on {len(plan.devices)} device(s) ...",
            file=sys.stderr,
        )
    if todo:
        sc, _, keys = cfg.space.sample_with_keys(
            cfg.seed, _chunk_indices(cfg, todo[0], plan.batch)[0]
        )
        ex_sc = jax.device_put(cast_floats(sc, dtype), plan.rows)
        ex_keys = jax.device_put(keys, plan.rows)
        scalars = [jax.device_put(jnp.asarray(v, dtype), plan.rep) for v in (cfg.dt, cfg.transient)]
        for spec in cfg.controllers:
            gains[spec.label] = jax.device_put(spec.gains_in(dtype), plan.rep)
            runners[spec.label] = build_runner(
                cfg, spec.kind, plan.mesh, noisy, (ex_sc, gains[spec.label], ex_keys, *scalars)
            )
    compile_s = time.perf_counter() - t0

    n_ctrl = len(cfg.controllers)
    bar = progress(mine_rows * n_ctrl, (mine_rows - todo_rows) * n_ctrl, quiet, cfg.name, "scen")

    def prepare(c: int) -> tuple[np.ndarray, int, dict[str, np.ndarray], Any, Any]:
        idx, b = _chunk_indices(cfg, c, plan.batch)
        sc, values, keys = cfg.space.sample_with_keys(cfg.seed, idx)
        return (
            idx,
            b,
            values,
            jax.device_put(cast_floats(sc, dtype), plan.rows),
            jax.device_put(keys, plan.rows),
        )

    t1 = time.perf_counter()
    nxt = prepare(todo[0]) if todo else None
    for j, c in enumerate(todo):
        idx, b, values, sc_d, keys_d = nxt
        pending = {lab: run(sc_d, gains[lab], keys_d, *scalars) for lab, run in runners.items()}
        nxt = prepare(todo[j + 1]) if j + 1 < len(todo) else None  # overlaps the compute
        tables = []
        for lab, out in pending.items():
            m = {k: np.asarray(v) for k, v in out.items()}
            tables.append(chunk_rows(cfg, lab, idx[:b], values, m))
        store.write_chunk(c, concat_tables(tables), plan.process)
        bar.update(b * n_ctrl)
    run_s = time.perf_counter() - t1
    bar.close()

    if plan.process != 0:
        return _as_frame(concat_tables([store.read_chunk(c) for c in plan.mine]))
    _wait_all(store, cfg.n_chunks, quiet)
    table = _merged(store, cfg)
    write_table(store.results_path, table, cfg.format)
    if cfg.worst_k > 0:
        keep_worst(cfg, table, store.root / "worst")
    steps = todo_rows * n_ctrl * cfg.n_steps
    write_json(
        store.root / "summary.json",
        {
            "config_hash": cfg.hash,
            "resumed": resumed,
            "rows": int(len(table["index"])),
            "rows_computed_this_run_by_process_0": todo_rows * n_ctrl,
            "n_steps": cfg.n_steps,
            "processes": plan.n_processes,
            "devices_per_process": len(plan.devices),
            "device_kind": plan.devices[0].device_kind,
            "compiled_batch": plan.batch,
            "compile_s": compile_s,
            "run_s": run_s,
            "wall_s": time.perf_counter() - t_start,
            "scenario_steps_per_s": steps / run_s if run_s > 0 else None,
            "scenarios_per_s": todo_rows * n_ctrl / run_s if run_s > 0 else None,
        },
    )
    if cfg.report:
        write_report(store.root)
    return _as_frame(table)


def _wait_all(store: SweepStore, n_chunks: int, quiet: bool) -> None:
    """Process 0: wait until every chunk file exists (the other processes write theirs)."""
    want = set(range(n_chunks))
    wait_done(lambda: len(want - store.done_chunks()), "chunks", None, quiet)


def _merged(store: SweepStore, cfg: SweepConfig) -> dict[str, np.ndarray]:
    """Every row, sorted by (controller order, scenario index)."""
    t = store.read_all_chunks(cfg.n_chunks)
    order = {s.label: i for i, s in enumerate(cfg.controllers)}
    ctrl = np.array([order[c] for c in t["controller"]])
    perm = np.lexsort((t["index"], ctrl))
    return {k: v[perm] for k, v in t.items()}
