"""Issue 12's comparison: every controller, literal and tuned, on the same plants.

For each registered controller kind, its default preset (the "literal" gains: the ANFC's
working preset, computed torque's paper gains, each rival's hand-tuned start) and its "tuned"
preset (`anfc_jax/presets/KIND.tuned.json`, from `anfc tune sweeps/tune_rivals_KIND.toml`, all
with the same plant distribution, loss, CVaR level and step budget) are run on
1. the paper's six cases (10 s, key 0): RMS position and force errors;
2. the first N plants of `robustness_100k` (the same seed, so the same plants as the committed
   100k sweep's first N): success and divergence rates with Wilson 95% intervals, and the
   quantiles of the RMS errors;
3. a worst-case search at a fixed budget (`sweeps/falsify_working.toml`'s box and 3 s horizon,
   method hybrid, `--budget` simulations, `--trials` seeded trials): the worst spec margin found
   and its plant.
Writes results.json and table.md to --out.

  python benchmarks/rivals_compare.py --install-tuned runs/tune_rivals   # copy tuned gains in
  python benchmarks/rivals_compare.py --out docs/results/rivals --work runs/rivals
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def install_tuned(runs: Path) -> list[str]:
    """Copy runs/KIND/tuned_gains.json to anfc_jax/presets/KIND.tuned.json for each kind."""
    from anfc_jax.controllers import registry
    from anfc_jax.gains_io import load_gains

    done = []
    for kind in registry.names():
        src = runs / kind / "tuned_gains.json"
        if src.is_file():
            load_gains(src)  # refuse a broken file before it ships
            shutil.copyfile(src, registry.PRESET_DIR / f"{kind}.tuned.json")
            done.append(kind)
    return done


def entries(kinds: list[str]) -> list[tuple[str, str, str]]:
    """(label, kind, preset) for the literal, robust (if any) and tuned gains of each kind."""
    from anfc_jax.controllers import registry

    out = []
    for k in kinds:
        kind = registry.get(k)
        out.append((k, k, kind.default_preset))
        for preset in ("robust", "tuned"):  # the ANFC's min-max preset (issue 11), then tuned
            if preset in kind.presets:
                out.append((f"{k}_{preset}", k, preset))
    return out


def paper_cases(items: list[tuple[str, str, str]]) -> dict[str, dict[str, dict[str, float]]]:
    from anfc_jax.controllers import registry
    from anfc_jax.scenario import PAPER_CASES, paper_scenario, stack_scenarios
    from anfc_jax.sim import simulate_batch

    batch = stack_scenarios([paper_scenario(c) for c in PAPER_CASES])
    out: dict[str, dict[str, dict[str, float]]] = {}
    for label, kind, preset in items:
        tr = simulate_batch(batch, kind, registry.get(kind).preset(preset), record=False)
        m = {k: np.asarray(v) for k, v in tr.metrics.items()}
        out[label] = {
            case: {
                "rms_position_error": float(m["rms_position_error"][i]),
                "rms_force_error": float(m["rms_force_error"][i]),
                "diverged": bool(m["diverged"][i]),
            }
            for i, case in enumerate(PAPER_CASES)
        }
        print(f"  paper cases: {label}", flush=True)
    return out


def monte_carlo(items: list[tuple[str, str, str]], n: int, work: Path, quiet: bool) -> dict:
    from anfc_jax.sweep.run import run_sweep
    from anfc_jax.sweep.stats import as_columns, quantile_interval, rate_table

    cfg = tomllib.loads((ROOT / "sweeps" / "robustness_100k.toml").read_text())
    cfg.update(
        name=f"rivals_{n}", n=n, report=False, worst_k=0,
        controllers={label: {"controller": kind, "gains": preset} for label, kind, preset in items},
    )  # fmt: skip
    t0 = time.perf_counter()
    table = as_columns(run_sweep(cfg, work / "sweep", resume=(work / "sweep").exists(),
                                 quiet=quiet))  # fmt: skip
    wall = time.perf_counter() - t0
    rates = rate_table(table, cfg["success"], [label for label, _, _ in items])
    out: dict[str, Any] = {"n": n, "wall_s": wall, "controllers": {}}
    for label, _, _ in items:
        rows = table["controller"] == label
        q = {}
        for m in ("rms_position_error", "rms_force_error"):
            x = np.asarray(table[m][rows], float)
            q[m] = {f"p{int(100 * p)}": quantile_interval(x, p)["value"] for p in (0.5, 0.95, 0.99)}
        out["controllers"][label] = {
            "success": rates[label]["success"],
            "divergence": rates[label]["divergence"],
            "quantiles": q,
        }
    return out


def worst_case(items: list[tuple[str, str, str]], budget: int, trials: int, work: Path) -> dict:
    from anfc_jax.falsify.run import find_worst

    out = {}
    for label, kind, preset in items:
        d = work / f"falsify_{label}"
        t0 = time.perf_counter()
        summary = find_worst(
            ROOT / "sweeps" / "falsify_working.toml", d, resume=d.exists(), witnesses=False,
            overrides=[f"controller={json.dumps(kind)}", f"gains={json.dumps(preset)}",
                       'falsify.methods=["hybrid"]', f"falsify.budget={budget}",
                       f"falsify.trials={trials}", f"falsify.batch_trials={trials}"],
        )  # fmt: skip
        s = summary["methods"]["hybrid"]
        out[label] = {
            "worst_value": s["worst_value"],
            "worst_params": s["worst_params"],
            "falsification_rate": s["falsification_rate"],
            "wall_s": time.perf_counter() - t0,
        }
        print(f"  worst case: {label} {s['worst_value']:.3g}", flush=True)
    return out


def _pct(r: dict) -> str:
    return f"{100 * r['rate']:.2f} [{100 * r['lo']:.2f}, {100 * r['hi']:.2f}]"


def table_md(res: dict) -> str:
    from anfc_jax.scenario import PAPER_CASES

    lines = [
        "| controller | knows | " + " | ".join(PAPER_CASES) + " | MC success % [95% CI] "
        "| MC diverged % | MC p95 RMS pos (mm) | MC p95 RMS force (N) "
        "| worst margin (fixed budget) |",
        "|---|---|" + "---|" * len(PAPER_CASES) + "---|---|---|---|---|",
    ]
    for label, info in res["controllers"].items():
        pc = res["paper_cases"][label]
        cells = []
        for c in PAPER_CASES:
            r = pc[c]
            pos, force = 1e3 * r["rms_position_error"], r["rms_force_error"]
            cells.append("div" if r["diverged"] else f"{pos:.2f} / {force:.2f}")
        mc = res["monte_carlo"]["controllers"][label]
        wc = res["worst_case"].get(label, {})
        q = mc["quantiles"]
        lines.append(
            f"| {label} | {info['knows']} | "
            + " | ".join(cells)
            + f" | {_pct(mc['success'])} | {_pct(mc['divergence'])} "
            f"| {1e3 * q['rms_position_error']['p95']:.2f} | {q['rms_force_error']['p95']:.2f} "
            f"| {wc.get('worst_value', float('nan')):.3g} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--install-tuned", type=Path, default=None, metavar="RUNS",
                   help="copy RUNS/KIND/tuned_gains.json to anfc_jax/presets, stop")  # fmt: skip
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "rivals")
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "rivals")
    p.add_argument("--controllers", default=None, help="comma list (default every kind)")
    p.add_argument("--n", type=int, default=20000, help="Monte Carlo plants (first N of 100k)")
    p.add_argument("--budget", type=int, default=300)
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.install_tuned is not None:
        print("installed tuned presets:", ", ".join(install_tuned(args.install_tuned)) or "none")
        return 0
    from anfc_jax.controllers import registry

    kinds = args.controllers.split(",") if args.controllers else list(registry.names())
    items = entries(kinds)
    args.work.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {
        "controllers": {
            label: {"kind": k, "preset": pr, "knows": registry.get(k).knows}
            for label, k, pr in items
        }
    }
    print(f"rivals: {', '.join(label for label, _, _ in items)}", flush=True)
    res["paper_cases"] = paper_cases(items)
    res["monte_carlo"] = monte_carlo(items, args.n, args.work, args.quiet)
    res["worst_case"] = worst_case(items, args.budget, args.trials, args.work)
    res["settings"] = {"n": args.n, "budget": args.budget, "trials": args.trials}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    (args.out / "table.md").write_text(table_md(res) + "\n")
    print(table_md(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
