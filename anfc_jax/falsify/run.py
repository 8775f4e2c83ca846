"""`find_worst`: run every method's trials on a box, store, summarise, re-simulate witnesses.

Trials run in groups of ``batch_trials`` (``[falsify]``) in lockstep (`anfc_jax.falsify.search`); a
group's evaluations are written atomically as soon as it ends, so `resume=True` continues an
interrupted search without repeating a finished group, and the rows equal those of an
uninterrupted run (each trial's randomness comes only from (seed, trial, method); each row's
result only from its plant, the tile and the dtype, on the same devices; resume on the same
device count for bitwise-equal rows, see `anfc_jax.falsify.evaluate`).

Multi-process (``jax.distributed``), as sweeps (`anfc_jax.sweep.run`): process p of P runs the
groups with index % P == p (numbered method by method) on its own devices and writes them to
the shared output directory; process 0 writes the manifest first, waits for every group (a
TimeoutError if none arrives for ``wait_timeout_s``), then summarises and writes the report and
the witnesses; the other processes return after their groups. The rows equal a one-process
run's (with as many devices per process); ``--margin`` stays in one process::

    # on each host (or twice on one machine), p = 0 .. P-1:
    anfc falsify sweeps/falsify_working.toml --out runs/fw \\
        --coordinator HOST0:12345 --num-processes P --process-id p
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

import anfc_jax
from anfc_jax import run_dir
from anfc_jax.experiment import progress
from anfc_jax.falsify.box import Box
from anfc_jax.falsify.config import FalsifyConfig, load_config
from anfc_jax.falsify.evaluate import Evaluator
from anfc_jax.falsify.objective import normalised
from anfc_jax.falsify.report import write_report, write_witnesses
from anfc_jax.falsify.search import TrialLog, run_trials
from anfc_jax.falsify.store import MANIFEST, FalsifyStore
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.sweep.store import concat_tables, wait_done, write_table


def make_evaluator(cfg: FalsifyConfig, box: Box | None = None) -> Evaluator:
    """The evaluator of the config's problem (optionally on another box, e.g. a scaled one)."""
    if cfg.sweep.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "config.dtype = 'float64' needs 64-bit JAX: call jax.config.update("
            "'jax_enable_x64', True) first (the CLI does it for you)"
        )
    return Evaluator(
        cfg.box if box is None else box,
        cfg.base,
        cfg.spec,
        cfg.controller,
        cfg.gains,
        cfg.noise_key,
        dt=cfg.sweep.dt,
        transient=cfg.sweep.transient,
        n_steps=cfg.n_steps,
        integrator=cfg.sweep.integrator,
        noisy=cfg.sweep.space.may_be_noisy,
        dtype=cfg.jax_dtype,
        tile=cfg.sweep.tile,
        remat=cfg.search.remat,
        grad_mode=cfg.search.grad_mode,
    )


def log_rows(cfg: FalsifyConfig, box: Box, method: str, logs: list[TrialLog]) -> dict[str, Any]:
    """The stored rows of a group: one per evaluation (see `find_worst`)."""
    key = cfg.noise_key
    tables = []
    for log in logs:
        if not log.u:
            continue
        u = np.concatenate(log.u)
        n = len(u)
        cost = np.concatenate(log.cost)
        rho = np.concatenate(log.rho)
        m = {k: np.concatenate([mm[k] for mm in log.metrics]) for k in METRIC_NAMES}
        rows: dict[str, np.ndarray] = {
            "method": np.full(n, method),
            "trial": np.full(n, log.trial, np.int64),
            "index": np.arange(n, dtype=np.int64),
            "phase": np.concatenate(log.phase),
            "cost": cost,
            "sims": np.cumsum(cost),
        }
        vals = box.values(u)
        for j, name in enumerate(box.names):
            rows[f"u.{name}"] = u[:, j]
        for name in box.names:
            rows[name] = vals[name]
        rows["key0"] = np.full(n, key[0], np.uint32)
        rows["key1"] = np.full(n, key[1], np.uint32)
        for k in METRIC_NAMES:
            rows[k] = m[k].astype(bool) if k == "diverged" else m[k].astype(np.float64)
        rows.update(normalised(m, cfg.spec))
        rows["objective"] = rho
        rows["falsified"] = rho < 0
        tables.append(rows)
    return concat_tables(tables)


def _groups(cfg: FalsifyConfig) -> list[tuple[str, int, list[int]]]:
    s = cfg.search
    out = []
    for method in s.methods:
        trials = list(range(s.trials))
        for g, lo in enumerate(range(0, s.trials, s.batch_trials)):
            out.append((method, g, trials[lo : lo + s.batch_trials]))
    return out


def find_worst(
    config: str | Path | Mapping[str, Any] | FalsifyConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    overrides: Iterable[str] = (),
    quiet: bool = True,
    witnesses: bool = True,
    on_group: Callable[[str, int], None] | None = None,
    manifest_timeout_s: float = 600.0,
    wait_timeout_s: float | None = 3600.0,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Search the config's box for the plants that violate the spec worst, with every method.

    Args:
      config: a TOML path, a config dict (see `anfc_jax.falsify.config`) or a loaded config.
      out_dir: the output directory (new or empty, unless resuming; see
        `anfc_jax.falsify.store`).
      resume: continue the search in `out_dir` (refused if its config differs); a group file
        that cannot be read (torn from outside) is run again, with a warning.
      overrides: ``KEY=VALUE`` strings (ignored when `config` is already loaded).
      quiet: no progress bar (also off when stderr is not a terminal).
      witnesses: re-simulate each method's worst plant with its time series and plot it.
      on_group: called as on_group(method, group) after each stored group (for tests).
      manifest_timeout_s: (processes > 0) how long to wait for process 0's manifest.
      wait_timeout_s: (process 0 of several) how long to wait without a new group from the
        other processes before giving up (None: wait on).
      overwrite: replace the search already in `out_dir` (one process only); a directory of
        another command is refused whatever the flags (`anfc_jax.run_dir.claim`).

    Returns:
      The summary (also in ``summary.json``): per method ``falsification_rate`` (fraction of
      trials that found rho < 0), ``median_sims_to_falsify`` / ``mean_sims_to_falsify``
      (simulation-equivalents up to the first violation, over the trials that found one),
      ``worst_value`` (the lowest rho over all trials; its spread over trials in
      ``worst_value_q25/q50/q75``), ``worst_params`` (field -> value of that plant),
      ``n_simulations`` (simulation-equivalents spent). ``evaluations.parquet`` holds every
      evaluated plant: method, trial, index, phase, cost, cumulative ``sims``, the unit-cube
      point ``u.<field>``, the field values, the noise key (key0, key1), every metric, the
      normalised metrics ``n_<metric>``, ``objective`` (rho) and ``falsified``. With several
      processes, process 0 returns the summary and the others ``{"process": p, "processes":
      P, "groups": [[method, group], ...]}`` (the groups that are theirs).
    """
    t_start = time.perf_counter()
    cfg = config if isinstance(config, FalsifyConfig) else load_config(config, overrides)
    store = FalsifyStore(out_dir)
    process, n_processes = jax.process_index(), jax.process_count()
    if process == 0:  # another command's directory is named as such, before "nothing to resume"
        run_dir.check(out_dir, "falsify", resume=resume, overwrite=overwrite)
    if resume and not (store.root / MANIFEST).is_file():
        raise ValueError(
            f"--resume: {store.root} holds no search to resume (no {MANIFEST}): drop --resume "
            "to start one"
        )
    if overwrite and n_processes > 1:
        raise ValueError("--overwrite runs in one process: empty --out first, or choose another")
    if process == 0:  # before anything compiles: another command's directory is refused
        run_dir.claim(out_dir, "falsify", resume=resume, overwrite=overwrite)
    ev = make_evaluator(cfg)
    if process == 0:
        resumed = store.create(
            cfg, resume, {"package_version": anfc_jax.__version__, "jax_version": jax.__version__}
        )
    else:
        store.wait_manifest(cfg, manifest_timeout_s)
        resumed = resume
    groups = _groups(cfg)
    mine = [grp for i, grp in enumerate(groups) if i % n_processes == process]
    if resumed:
        store.drop_unreadable([(m, g) for m, g, _ in mine])
    done = store.done()
    budget = cfg.search.budget
    total = sum(len(t) for _, _, t in mine) * budget
    finished = sum(len(t) for m, g, t in mine if (m, g) in done) * budget
    bar = progress(total, finished, quiet, cfg.name, unit="sim")
    wall: dict[str, float] = {m: 0.0 for m in cfg.search.methods}
    for method, g, trials in mine:
        if (method, g) in done:
            continue
        t0 = time.perf_counter()
        logs = run_trials(ev, method, trials, cfg.search, budget)
        store.write_group(method, g, log_rows(cfg, cfg.box, method, logs))
        wall[method] += time.perf_counter() - t0
        bar.update(len(trials) * budget)
        if on_group is not None:
            on_group(method, g)
    bar.close()
    if process != 0:
        return {"process": process, "processes": n_processes,
                "groups": [[m, g] for m, g, _ in mine]}  # fmt: skip
    want = {(m, g) for m, g, _ in groups}
    wait_done(lambda: len(want - store.done()), "groups", wait_timeout_s, quiet)
    table = concat_tables([store.read_group(m, g) for m, g, _ in groups])
    write_table(store.root / "evaluations.parquet", table, "parquet")
    summary = summarise(cfg, table)
    for m in cfg.search.methods:
        summary["methods"][m]["wall_s_this_run"] = wall[m]
    summary.update(
        config_hash=cfg.hash,
        resumed=resumed,
        processes=n_processes,
        devices=len(ev.devices),
        device_kind=ev.devices[0].device_kind,
        compiled_calls=dict(ev.calls),
        wall_s=time.perf_counter() - t_start,
    )
    if witnesses:
        write_witnesses(cfg, table, summary, store.root / "worst")
    store.write_json("summary.json", summary)
    write_report(cfg, table, summary, store.root)
    return summary


def first_falsified(sims: np.ndarray, falsified: np.ndarray) -> float:
    """Simulation-equivalents spent up to and including the first violation (inf if none)."""
    hit = np.nonzero(falsified)[0]
    return float(sims[hit[0]]) if len(hit) else float("inf")


def per_trial(table: dict[str, np.ndarray], method: str, budget: float | None = None
              ) -> dict[str, np.ndarray]:  # fmt: skip
    """Per trial of `method`, within `budget` simulation-equivalents (None: all): the best rho,
    the row of it and the simulations to the first violation."""
    sel = table["method"] == method
    if budget is not None:
        sel &= table["sims"] <= budget + 1e-9
    trials = np.unique(table["trial"][table["method"] == method])
    best, rows, to_f = [], [], []
    for t in trials:
        r = np.nonzero(sel & (table["trial"] == t))[0]
        r = r[np.argsort(table["index"][r], kind="stable")]
        if len(r) == 0:
            best.append(np.inf), rows.append(-1), to_f.append(np.inf)
            continue
        j = r[np.argmin(table["objective"][r])]
        best.append(table["objective"][j])
        rows.append(j)
        to_f.append(first_falsified(table["sims"][r], table["falsified"][r]))
    return {
        "trial": trials,
        "best": np.array(best),
        "row": np.array(rows),
        "sims_to_falsify": np.array(to_f),
    }


def method_stats(table: dict[str, np.ndarray], method: str, box_names: tuple[str, ...],
                 budget: float | None = None) -> dict[str, Any]:  # fmt: skip
    """The summary of one method (see `find_worst`), optionally at a smaller budget."""
    pt = per_trial(table, method, budget)
    hit = np.isfinite(pt["sims_to_falsify"])
    k = int(np.argmin(pt["best"]))
    j = int(pt["row"][k])
    sel = table["method"] == method
    if budget is not None:
        sel &= table["sims"] <= budget + 1e-9
    q = np.quantile(pt["best"], [0.25, 0.5, 0.75])
    return {
        "trials": int(len(pt["trial"])),
        "falsification_rate": float(hit.mean()),
        "median_sims_to_falsify": float(np.median(pt["sims_to_falsify"][hit]))
        if hit.any()
        else None,
        "mean_sims_to_falsify": float(np.mean(pt["sims_to_falsify"][hit])) if hit.any() else None,
        "worst_value": float(pt["best"][k]),
        "worst_value_q25": float(q[0]),
        "worst_value_q50": float(q[1]),
        "worst_value_q75": float(q[2]),
        "worst_trial": int(pt["trial"][k]),
        "worst_index": int(table["index"][j]),
        "worst_params": {n: float(table[n][j]) for n in box_names},
        "worst_diverged": bool(table["diverged"][j]),
        "n_simulations": float(table["cost"][sel].sum()),
        "n_evaluations": int(sel.sum()),
    }


def summarise(cfg: FalsifyConfig, table: dict[str, np.ndarray]) -> dict[str, Any]:
    """The summary dict of a finished search (see `find_worst`)."""
    methods = {m: method_stats(table, m, cfg.box.names) for m in cfg.search.methods}
    return {
        "name": cfg.name,
        "controller": cfg.controller,
        "gains": cfg.gains_label,
        "budget": cfg.search.budget,
        "objective": cfg.search.objective,
        "spec": dict(cfg.spec.bounds),
        "box": cfg.box.to_dict(),
        "horizon_s": cfg.spec.horizon,
        "grad_cost": cfg.search.grad_cost,
        "methods": methods,
    }
