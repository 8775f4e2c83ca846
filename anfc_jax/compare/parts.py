"""The three parts of a comparison, each run for one entry at a time.

- `PaperPart`: the paper's cases (`anfc_jax.scenario.PAPER_CASES`), key 0, one compiled batch:
  RMS position (m) and force (N) errors and whether the run diverged.
- `MonteCarloPart`: the first N plants of a sweep config's space (the same seed, so the same
  plants as that sweep's first N rows): success and divergence rates with Wilson 95% intervals
  (`anfc_jax.sweep.summary.rate_table`) and the quantiles of the RMS errors.
- `WorstPart`: a worst-case search at a fixed budget on a falsify config's box (method hybrid,
  `budget` simulations in each of `trials` seeded trials): the worst spec margin rho found and
  its plant.

Each part has `key(entry)`, a cheap JSON-ready description of everything its result depends on
(a stored result is reused only under the same key), and `run(entry, work, resume, quiet)`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.compare.entries import Entry
from anfc_jax.falsify.config import load_config as load_falsify_config
from anfc_jax.falsify.run import find_worst
from anfc_jax.gains_io import gains_to_dict
from anfc_jax.scenario import paper_scenario, stack_scenarios
from anfc_jax.sim import simulate_batch
from anfc_jax.sweep.config import load_config as load_sweep_config
from anfc_jax.sweep.config import read_source
from anfc_jax.sweep.intervals import quantile_interval
from anfc_jax.sweep.run import run_sweep
from anfc_jax.sweep.summary import rate_table
from anfc_jax.sweep.table import as_columns

QUANTILES = (0.5, 0.95, 0.99)


@dataclasses.dataclass(frozen=True)
class PaperPart:
    """The paper's cases over `duration` s (the changes come at 5 s)."""

    cases: tuple[str, ...]
    duration: float = 10.0
    name: str = "paper"

    def key(self, entry: Entry) -> dict[str, Any]:
        return {"cases": list(self.cases), "duration": self.duration,
                "gains": gains_to_dict(entry.gains())}  # fmt: skip

    def run(self, entry: Entry, work: Path, resume: bool, quiet: bool) -> dict[str, Any]:
        batch = stack_scenarios([paper_scenario(c) for c in self.cases])
        tr = simulate_batch(batch, entry.kind, entry.gains(), duration=self.duration,
                            record=False)  # fmt: skip
        m = {k: np.asarray(v) for k, v in tr.metrics.items()}
        return {
            case: {
                "rms_position_error": float(m["rms_position_error"][i]),
                "rms_force_error": float(m["rms_force_error"][i]),
                "diverged": bool(m["diverged"][i]),
            }
            for i, case in enumerate(self.cases)
        }


@dataclasses.dataclass(frozen=True)
class MonteCarloPart:
    """The first `n` plants of the sweep config at `config` (with `overrides` applied)."""

    config: Path
    n: int
    overrides: tuple[str, ...] = ()
    duration: float | None = None
    name: str = "mc"

    def _source(self, entry: Entry) -> tuple[dict[str, Any], list[str]]:
        raw, _, stem = read_source(self.config, "sweep")
        raw["controllers"] = {entry.label: {"controller": entry.controller,
                                            "gains": entry.gains_ref}}  # fmt: skip
        raw.setdefault("name", stem)
        sets = [f"n={self.n}", "report=false", "worst_k=0"]
        if self.duration is not None:
            sets.append(f"duration={self.duration!r}")
        sets += list(self.overrides)
        tile = load_sweep_config(raw, sets).tile
        if self.n < tile:  # a few plants need not fill a whole tile of padding rows
            sets.append(f"tile={self.n}")
        return raw, sets

    def key(self, entry: Entry) -> dict[str, Any]:
        raw, sets = self._source(entry)
        cfg = load_sweep_config(raw, sets)
        return {"config": str(self.config), "config_hash": cfg.hash, "n": cfg.n}

    def run(self, entry: Entry, work: Path, resume: bool, quiet: bool) -> dict[str, Any]:
        raw, sets = self._source(entry)
        cfg = load_sweep_config(raw, sets)
        t0 = time.perf_counter()
        table = as_columns(run_sweep(raw, work, resume=resume and work.exists(),
                                     overrides=sets, quiet=quiet))  # fmt: skip
        rates = rate_table(table, cfg.success, [entry.label])[entry.label]
        x = {m: np.asarray(table[m], float) for m in ("rms_position_error", "rms_force_error")}
        return {
            "n": cfg.n,
            "success": rates["success"],
            "divergence": rates["divergence"],
            "quantiles": {
                m: {f"p{round(100 * q)}": quantile_interval(v, q)["value"] for q in QUANTILES}
                for m, v in x.items()
            },
            "wall_s": time.perf_counter() - t0,
        }


@dataclasses.dataclass(frozen=True)
class WorstPart:
    """A hybrid search of `trials` x `budget` simulations on the falsify config's box."""

    config: Path
    budget: int
    trials: int
    overrides: tuple[str, ...] = ()
    name: str = "worst"

    def _overrides(self, entry: Entry) -> list[str]:
        return [
            f"controller={json.dumps(entry.controller)}",
            f"gains={json.dumps(entry.gains_ref)}",
            'falsify.methods=["hybrid"]',
            f"falsify.budget={self.budget}",
            f"falsify.trials={self.trials}",
            f"falsify.batch_trials={self.trials}",
            *self.overrides,
        ]

    def key(self, entry: Entry) -> dict[str, Any]:
        cfg = load_falsify_config(self.config, self._overrides(entry))
        return {"config": str(self.config), "config_hash": cfg.hash}

    def run(self, entry: Entry, work: Path, resume: bool, quiet: bool) -> dict[str, Any]:
        t0 = time.perf_counter()
        summary = find_worst(self.config, work, resume=resume and work.exists(),
                             overrides=self._overrides(entry), quiet=quiet,
                             witnesses=False)  # fmt: skip
        s = summary["methods"]["hybrid"]
        return {
            "worst_value": s["worst_value"],
            "worst_params": s["worst_params"],
            "falsification_rate": s["falsification_rate"],
            "n_simulations": s.get("n_simulations"),
            "wall_s": time.perf_counter() - t0,
        }
