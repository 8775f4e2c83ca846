"""Worst-case search benchmark: every method on equal budgets, on three problems.

Problems (configs in sweeps/): the working ANFC preset on the robustness_100k box
(`falsify_working.toml`), on the tuning box of issue 5 (`falsify_tune_box.toml`: surfaces of
5 kN/m and more, where violations are rare; no tuned gains file is in the repository, so the
working preset stands in), and computed torque on +/-50% around the nominal plant
(`falsify_ctm_50pct.toml`). All at a 3 s horizon (the 10 s of the sweep does not fit the CPU
this ran on; see benchmarks/FALSIFY.md).

For each problem: the value-and-grad / forward cost ratio is measured first (best of 3
interleaved calls on one block of rows, after compiling both), and the search counts one
value-and-grad as that many simulations (rounded to 0.5); then every method runs `--trials`
seeded trials at the largest budget. Every method is an anytime algorithm whose schedule does
not depend on the budget, so the result at a smaller budget B is read from the prefix of each
trial up to B simulation-equivalents (for `gradient` this omits the final forward evaluation a
run stopped at B would make, which can only make its small-budget numbers pessimistic). Then
the robustness margin (bisection on the box scale) of each problem.

    nice -n 10 .venv/bin/python benchmarks/falsify_bench.py              # writes falsify_bench.json
    nice -n 10 .venv/bin/python benchmarks/falsify_bench.py --trials 5 --budgets 100 300
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = {
    "working_r100k_box": ROOT / "sweeps" / "falsify_working.toml",
    "working_tune_box": ROOT / "sweeps" / "falsify_tune_box.toml",
    "ctm_50pct": ROOT / "sweeps" / "falsify_ctm_50pct.toml",
}


def cost_ratio(ev, repeats: int = 3) -> dict:
    """Best-of-`repeats` wall time of one block forward and value-and-grad, interleaved."""
    U = np.random.default_rng(0).random((ev.block, ev.box.dim))
    ev.forward(U), ev.value_and_grad(U)  # compile both
    fwd, grad = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ev.forward(U)
        t1 = time.perf_counter()
        ev.value_and_grad(U)
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        grad.append(t2 - t1)
    return {"rows": ev.block, "forward_s": min(fwd), "grad_s": min(grad),
            "ratio": min(grad) / min(fwd)}  # fmt: skip


def at_budget(table: dict, method: str, budget: float) -> dict:
    from anfc_jax.falsify.run import per_trial

    pt = per_trial(table, method, budget)
    hit = np.isfinite(pt["sims_to_falsify"])
    best = pt["best"]
    rows = pt["row"]
    return {
        "trials": int(len(best)),
        "falsification_rate": float(hit.mean()),
        # the trials whose best plant diverged: they found the worst kind of violation
        "divergence_found_rate": float(np.mean(table["diverged"][rows[rows >= 0]])),
        "mean_sims_to_falsify": float(np.mean(pt["sims_to_falsify"][hit])) if hit.any() else None,
        "median_sims_to_falsify": float(np.median(pt["sims_to_falsify"][hit]))
        if hit.any()
        else None,
        "worst_value_min": float(best.min()),
        "worst_value_q10": float(np.quantile(best, 0.1)),
        "worst_value_median": float(np.median(best)),
        "worst_value_q90": float(np.quantile(best, 0.9)),
    }


def run_problem(name: str, path: Path, trials: int, budgets: list[int], out: Path,
                reverse_ratio: bool, margin: bool) -> dict:  # fmt: skip
    from anfc_jax.falsify import find_worst, load_config, make_evaluator, robustness_margin
    from anfc_jax.sweep.store import read_table

    top = max(budgets)
    base = [f"falsify.budget={top}", f"falsify.trials={trials}", f"falsify.batch_trials={trials}"]
    cfg = load_config(path, base)
    t0 = time.perf_counter()
    ratio = cost_ratio(make_evaluator(cfg))
    res: dict = {"config": str(path.relative_to(ROOT)), "cost_forward_mode": ratio}
    if reverse_ratio:
        rcfg = load_config(path, [*base, "falsify.grad_mode=reverse"])
        res["cost_reverse_mode"] = cost_ratio(make_evaluator(rcfg))
    grad_cost = max(1.0, round(2 * ratio["ratio"]) / 2)
    cfg = load_config(path, [*base, f"falsify.grad_cost={grad_cost}"])
    res["grad_cost"] = grad_cost
    print(f"{name}: value-and-grad costs {ratio['ratio']:.2f} forwards -> grad_cost = "
          f"{grad_cost}", file=sys.stderr)  # fmt: skip
    summary = find_worst(cfg, out / name, quiet=True)
    table = read_table(out / name / "evaluations.parquet")
    res["wall_s"] = {m: s["wall_s_this_run"] for m, s in summary["methods"].items()}
    res["worst"] = {
        m: {"value": s["worst_value"], "params": s["worst_params"], "diverged": s["worst_diverged"]}
        for m, s in summary["methods"].items()
    }
    res["budgets"] = {
        str(b): {m: at_budget(table, m, b) for m in cfg.search.methods} for b in budgets
    }
    res["box_fraction_falsified_by_random"] = float(
        np.mean(table["falsified"][table["method"] == "random"])
    )
    if margin:
        mg = robustness_margin(cfg, out / name / "margin")
        res["margin"] = {k: mg[k] for k in ("alpha_margin", "alpha_fail", "alpha_max", "witness",
                                            "simulations", "wall_s", "note")}  # fmt: skip
    res["problem_wall_s"] = time.perf_counter() - t0
    print(f"{name}: done in {res['problem_wall_s']:.0f} s", file=sys.stderr)
    return res


def rescore(results: dict, runs: Path) -> dict:
    """Recompute the per-budget rows from the run directories' evaluations (after a change of
    `at_budget`, without running the searches again)."""
    from anfc_jax.sweep.store import read_table

    for name, r in results["problems"].items():
        table = read_table(runs / name / "evaluations.parquet")
        methods = list(next(iter(r["budgets"].values())))
        r["budgets"] = {
            b: {m: at_budget(table, m, float(b)) for m in methods} for b in r["budgets"]
        }
    return results


def render(results: dict) -> str:
    """The markdown table of FALSIFY.md from the results."""
    lines = []
    for name, r in results["problems"].items():
        lines += [f"### {name} (`{r['config']}`, grad_cost {r['grad_cost']})", "",
                  "| budget | method | falsified | mean / median sims to falsify | divergence "
                  "found | worst rho: min, median [q10, q90] | wall (s, whole budget) |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for b, per in r["budgets"].items():
            for m, s in per.items():
                mean, med = s["mean_sims_to_falsify"], s["median_sims_to_falsify"]
                sims = "-" if mean is None else f"{mean:.1f} / {med:.0f}"
                lines.append(
                    f"| {b} | {m} | "
                    f"{100 * s['falsification_rate']:.0f}% of {s['trials']} | {sims} | "
                    f"{100 * s['divergence_found_rate']:.0f}% | "
                    f"{s['worst_value_min']:.3f}, {s['worst_value_median']:.3f} "
                    f"[{s['worst_value_q10']:.3f}, {s['worst_value_q90']:.3f}] | "
                    f"{r['wall_s'][m]:.1f} |"
                )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--trials", type=int, default=30, help="trials per method (ANFC problems)")
    ap.add_argument("--trials-ctm", type=int, default=50, help="trials per method (ctm)")
    ap.add_argument("--budgets", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--out", type=Path, default=None, help="run directories (default: a temp dir)")
    ap.add_argument("--no-margin", action="store_true")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "falsify_bench.json")
    ap.add_argument(
        "--rescore",
        type=Path,
        metavar="RUNS",
        help="only recompute the budget rows of --json from the run directories in RUNS, and print",
    )
    args = ap.parse_args()
    if args.rescore is not None:
        results = rescore(json.loads(args.json.read_text()), args.rescore)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(render(results))
        return
    import jax

    out = args.out or Path(tempfile.mkdtemp(prefix="falsify_bench_"))
    results = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "device": jax.devices()[0].device_kind,
            "devices": len(jax.devices()),
        },  # fmt: skip
        "budgets": args.budgets,
        "problems": {},
    }
    for i, name in enumerate(args.problems):
        trials = args.trials_ctm if name.startswith("ctm") else args.trials
        results["problems"][name] = run_problem(
            name, PROBLEMS[name], trials, args.budgets, out, i == 0, not args.no_margin
        )
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(render(results))
    print(f"results: {args.json}; runs: {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
