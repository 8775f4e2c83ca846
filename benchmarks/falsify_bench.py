"""Worst-case search benchmark: every method on equal budgets, on easy and rare problems.

Rare problems (benchmarks/FALSIFY.md, "Rare and deceptive failures"): ``rare_pocket``,
``rare_soft`` and ``rare_tail`` (`sweeps/falsify_rare_*.toml`; with ``--mc`` their Monte Carlo
sweeps `sweeps/falsify_rare_*_mc.toml` give the failure rate with a Wilson interval and where
the working plants' smallest margin lies), and ``needle4d``, the analytic needle of
tests/test_falsify_rare.py (no simulation). ``--subset`` estimates a problem's failure
probability by subset simulation; ``--cma-compare`` measures the hand-written CMA-ES against
pycma; ``--methods all`` runs every method; ``--render`` prints the compact tables of a json.

Easy problems (configs in sweeps/): the working ANFC preset on the robustness_100k box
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
    "rare_pocket": ROOT / "sweeps" / "falsify_rare_pocket.toml",
    "rare_soft": ROOT / "sweeps" / "falsify_rare_soft.toml",
    "rare_tail": ROOT / "sweeps" / "falsify_rare_tail.toml",
    "rare_interior": ROOT / "sweeps" / "falsify_rare_interior.toml",
    "needle4d": None,  # the analytic needle of tests/test_falsify_rare.py (no simulation)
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


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials."""
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(c - h), float(c + h)


def monte_carlo(name: str, path: Path, out: Path, n: int | None = None) -> dict:
    """The problem's failure rate by plain Monte Carlo (its ``_mc.toml`` sweep over the same
    box and spec), its Wilson interval, what sampling achieves at each budget, and where the
    working plants' smallest margin lies against the failures (deception)."""
    import subprocess

    from anfc_jax.falsify import load_config, spec_margin
    from anfc_jax.sweep.store import read_table

    mc_path = path.with_name(path.stem + "_mc.toml")
    run = out / f"{name}_mc"
    cmd = [str(ROOT / ".venv" / "bin" / "anfc"), "sweep", str(mc_path), "--out", str(run),
           "--quiet"] + ([] if n is None else ["--set", f"n={n}"])  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    t = read_table(run / "results.parquet")
    cfg = load_config(path)
    fail = ~t["success"].astype(bool)
    k, n_rows = int(fail.sum()), len(fail)
    p = k / n_rows
    rho = spec_margin({m: np.asarray(t[m], np.float64) for m in
                       ("rms_force_error", "rms_position_error", "peak_torque", "diverged",
                        "divergence_time", "max_force_error", "max_position_error",
                        "contact_loss_fraction")}, cfg.spec)  # fmt: skip
    u = cfg.box.unit({nm: t[nm] for nm in cfg.box.names})
    j = int(np.argmin(np.where(fail, np.inf, rho)))
    dist = np.sqrt(((u[fail] - u[j]) ** 2).sum(1)) if k else np.array([np.nan])
    return {
        "config": str(mc_path.relative_to(ROOT)),
        "n": n_rows,
        "failures": k,
        "diverged": int(np.sum(t["diverged"])),
        "rate": p,
        "wilson95": wilson(k, n_rows),
        "sampling_falsifies_at": {str(b): 1 - (1 - p) ** b for b in (100, 300, 1000)},
        "sampling_expected_sims": 1 / p if p else None,
        "working_min_margin": float(rho[j]),
        "working_min_plant": {nm: float(t[nm][j]) for nm in cfg.box.names},
        # unit-cube distance from that plant to the nearest failure (the box's diagonal: sqrt d)
        "working_min_distance_to_failures": float(dist.min()),
        "diagonal": float(np.sqrt(cfg.box.dim)),
        "wall_s": wall,
    }


def subset_check(name: str, path: Path, runs: int, n: int) -> dict:
    """Subset simulation's estimate of the problem's failure probability (rho < 0)."""
    from anfc_jax.falsify import load_config, make_evaluator
    from anfc_jax.falsify.methods.subset import subset_simulation

    ev = make_evaluator(load_config(path))
    t0 = time.perf_counter()
    est = subset_simulation(lambda u: ev.forward(u)[0], ev.box.dim, n=n, p0=0.1, runs=runs,
                            seed=0)  # fmt: skip
    est["wall_s"] = time.perf_counter() - t0
    return est


def run_needle(trials: int, budgets: list[int], methods: list[str]) -> dict:
    """The methods on the analytic needle of tests/test_falsify_rare.py (d = 4)."""
    sys.path.insert(0, str(ROOT))
    from anfc_jax.falsify import load_config
    from anfc_jax.falsify.methods import run_trials
    from anfc_jax.falsify.run import log_rows  # noqa: F401 (same rows as a search)
    from tests.test_falsify_rare import Needle

    ev = Needle()
    u = np.random.default_rng(0).random((1_000_000, 4))
    p = float(np.mean(ev.f(u) < 0))
    space = {"mass_factor": {"dist": "uniform", "low": 0.5, "high": 1.0}}
    s = load_config({"space": space, "falsify": {"grad_cost": 1.0}}).search
    table: dict = {k: [] for k in ("method", "trial", "index", "sims", "objective",
                                   "falsified", "diverged")}  # fmt: skip
    wall = {}
    for m in methods:
        t0 = time.perf_counter()
        for lg in run_trials(ev, m, list(range(trials)), s, max(budgets)):
            rho = np.concatenate(lg.rho)
            table["method"] += [m] * len(rho)
            table["trial"] += [lg.trial] * len(rho)
            table["index"] += list(range(len(rho)))
            table["sims"] += list(np.cumsum(np.concatenate(lg.cost)))
            table["objective"] += list(rho)
            table["falsified"] += list(rho < 0)
            table["diverged"] += [False] * len(rho)
        wall[m] = time.perf_counter() - t0
    table = {k: np.asarray(v) for k, v in table.items()}
    return {
        "config": "tests/test_falsify_rare.py",
        "grad_cost": 1.0,
        "monte_carlo": {
            "n": len(u),
            "rate": p,
            "wilson95": wilson(int(p * len(u)), len(u)),
            "sampling_falsifies_at": {str(b): 1 - (1 - p) ** b for b in budgets},
        },
        "wall_s": wall,
        "budgets": {str(b): {m: at_budget(table, m, b) for m in methods} for b in budgets},
    }


def cma_compare(seeds: int = 20, budget: int = 3000) -> dict:
    """The hand-written CMA-ES (`anfc_jax.falsify.methods.CMAES`) against pycma's
    ``CMAEvolutionStrategy`` (ask/tell, bounds [0, 1]), both from the centre of the cube with
    step 0.3 and 16 candidates: evaluations until f - f* < 1e-6 on analytic functions of the
    unit cube (6-D), and on the needle, the share of trials that find f < 0 within 300."""
    import cma

    from anfc_jax.falsify.methods import CMAES

    sys.path.insert(0, str(ROOT))
    from tests.test_falsify_rare import Needle

    d = 6
    c = np.linspace(0.2, 0.8, d)
    scales = 10.0 ** np.linspace(0, 3, d)
    fns = {
        "sphere": (lambda u: np.sum((u - c) ** 2, -1), 0.0),
        "ellipsoid_1e3": (lambda u: np.sum(scales * (u - c) ** 2, -1), 0.0),
        "rosenbrock": (lambda u: np.sum(100 * ((4 * u[..., 1:] - 2) - (4 * u[..., :-1] - 2) ** 2)
                                        ** 2 + (1 - (4 * u[..., :-1] - 2)) ** 2, -1), 0.0),
        "needle4d": (lambda u: Needle().f(u), None),
    }  # fmt: skip

    def run(kind: str, f, target, seed: int, dim: int) -> tuple[float, float]:
        t0 = time.perf_counter()
        if kind == "ours":
            es = CMAES(np.full(dim, 0.5), 0.3, 16, np.random.default_rng(seed))
        else:
            es = cma.CMAEvolutionStrategy(np.full(dim, 0.5), 0.3, {
                "popsize": 16, "bounds": [0, 1], "seed": seed + 1, "verbose": -9,
                "tolfun": 0, "tolx": 0, "tolfunhist": 0, "tolstagnation": 10**9})  # fmt: skip
        n, hit = 0, np.inf
        while n < budget and np.isinf(hit):
            x = np.array(es.ask())
            v = f(np.clip(x, 0, 1))
            n += len(x)
            ok = v < 0 if target is None else v - target < 1e-6
            if ok.any():
                hit = n - len(x) + 1 + int(np.argmax(ok))
            es.tell(x if kind == "ours" else list(x), v if kind == "ours" else list(v))
        return hit, (time.perf_counter() - t0) / max(n, 1) * 16

    out: dict = {}
    for name, (f, target) in fns.items():
        dim = 4 if name == "needle4d" else d
        for kind in ("ours", "pycma"):
            res = [run(kind, f, target, sd, dim) for sd in range(seeds)]
            hits = np.array([r[0] for r in res])
            lim = 300 if target is None else budget
            out.setdefault(name, {})[kind] = {
                "solved": float(np.mean(hits <= lim)),
                "median_evaluations": float(np.median(hits)) if np.isfinite(hits).any() else None,
                "host_s_per_generation": float(np.median([r[1] for r in res])),
            }
    out["pycma_version"] = cma.__version__
    return out


def run_problem(name: str, path: Path, trials: int, budgets: list[int], out: Path,
                reverse_ratio: bool, margin: bool, methods: list[str] | None = None
                ) -> dict:  # fmt: skip
    from anfc_jax.falsify import find_worst, load_config, make_evaluator, robustness_margin
    from anfc_jax.sweep.store import read_table

    top = max(budgets)
    base = [f"falsify.budget={top}", f"falsify.trials={trials}", f"falsify.batch_trials={trials}"]
    if methods is not None:
        base.append("falsify.methods=[" + ", ".join(f'"{m}"' for m in methods) + "]")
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


def render_compact(results: dict) -> str:
    """One table per problem: each method's falsification rate at every budget, median
    simulations to the first violation and worst rho (at the largest budget); with the Monte
    Carlo rate where measured."""
    lines = []
    for name, r in results["problems"].items():
        budgets = list(r["budgets"])
        mc = r.get("monte_carlo")
        head = f"### {name} (`{r['config']}`, grad_cost {r['grad_cost']})"
        lines += [head, ""]
        if mc is not None:
            lo, hi = mc["wilson95"]
            lines.append(
                f"Monte Carlo: {100 * mc['rate']:.3f}% of {mc['n']:,} plants fail "
                f"[{100 * lo:.3f}, {100 * hi:.3f}]% (Wilson 95%); sampling falsifies "
                + ", ".join(
                    f"{100 * v:.0f}% at {b}" for b, v in mc["sampling_falsifies_at"].items()
                )
                + "."
            )
            if "working_min_margin" in mc:
                lines.append(
                    f"Smallest margin of a working plant: rho {mc['working_min_margin']:.3f}, "
                    f"{mc['working_min_distance_to_failures']:.2f} from the nearest failure "
                    f"(unit cube, diagonal {mc['diagonal']:.2f})."
                )
            lines.append("")
        top = budgets[-1]
        lines += ["| method | " + " | ".join(f"falsified at {b}" for b in budgets)
                  + f" | median sims to falsify ({top}) | worst rho ({top}): min, median |",
                  "|---|" + "---|" * (len(budgets) + 2)]  # fmt: skip
        for m in r["budgets"][top]:
            cells = [f"{100 * r['budgets'][b][m]['falsification_rate']:.0f}%" for b in budgets]
            s = r["budgets"][top][m]
            med = s["median_sims_to_falsify"]
            lines.append(
                f"| {m} | " + " | ".join(cells) + f" | {'-' if med is None else f'{med:.0f}'} | "
                f"{s['worst_value_min']:.3f}, {s['worst_value_median']:.3f} |"
            )
        lines.append(f"\n{r['budgets'][top][m]['trials']} trials per method.\n")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--trials", type=int, default=30, help="trials per method (ANFC problems)")
    ap.add_argument("--trials-ctm", type=int, default=50, help="trials per method (ctm)")
    ap.add_argument("--budgets", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--out", type=Path, default=None, help="run directories (default: a temp dir)")
    ap.add_argument("--no-margin", action="store_true")
    ap.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help="methods (default: each config's own list; 'all': every method)",
    )
    ap.add_argument(
        "--mc",
        action="store_true",
        help="the rare problems' Monte Carlo rates (their _mc.toml sweeps)",
    )
    ap.add_argument("--mc-n", type=int, default=None, help="rows of those sweeps [100000]")
    ap.add_argument(
        "--subset",
        nargs="*",
        default=[],
        metavar="PROBLEM",
        help="subset-simulation estimates of these problems' failure probability",
    )
    ap.add_argument("--subset-runs", type=int, default=10)
    ap.add_argument("--render", action="store_true", help="only print the tables of --json")
    ap.add_argument(
        "--cma-compare",
        action="store_true",
        help="only compare the hand-written CMA-ES with pycma, and print",
    )
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "falsify_bench.json")
    ap.add_argument(
        "--rescore",
        type=Path,
        metavar="RUNS",
        help="only recompute the budget rows of --json from the run directories in RUNS, and print",
    )
    args = ap.parse_args()
    if args.render:
        print(render_compact(json.loads(args.json.read_text())))
        return
    if args.cma_compare:
        print(json.dumps(cma_compare(), indent=2))
        return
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
    from anfc_jax.falsify.methods import ALL_METHODS

    methods = list(ALL_METHODS) if args.methods == ["all"] else args.methods
    if args.json.is_file():  # add to what an earlier run of this json measured
        earlier = json.loads(args.json.read_text())
        results = {**earlier, **results, "problems": earlier.get("problems", {})}
    for name in args.subset:
        results.setdefault("subset", {})[name] = subset_check(
            name, PROBLEMS[name], args.subset_runs, 1000
        )
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    for name in args.problems:
        trials = args.trials_ctm if name.startswith("ctm") else args.trials
        if name == "needle4d":
            res = run_needle(trials, args.budgets, methods or list(ALL_METHODS))
        else:
            first = name == "working_r100k_box"  # the reverse-mode cost: on this one
            res = run_problem(name, PROBLEMS[name], trials, args.budgets, out, first,
                              not args.no_margin, methods)  # fmt: skip
            if args.mc and name.startswith("rare"):
                res["monte_carlo"] = monte_carlo(name, PROBLEMS[name], out, args.mc_n)
        results["problems"][name] = res
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(render(results))
    print(f"results: {args.json}; runs: {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
