"""Min-max tuning against mean and CVaR tuning, checked independently.

From the same start (`AnfcGains.working()`) and the same budget of gradient steps on the
robustness_100k box (`sweeps/tune_minmax.toml`: 3 s horizon, 32 random plants, 30 Adam steps),
tune with four objectives: the batch mean, the CVaR 0.8, and two worst-case variants (a pool of
adversarial plants refreshed by a worst-case search every 3 steps, trained on with the batch:
the CVaR 0.8 over the union, `worst_case_cvar`, and the mean over the union, `worst_case`, the
committed config, which gave `AnfcGains.robust()`). Then check each result, and the working and
paper presets, with

1. a *fresh* worst-case search (`anfc_jax.falsify.find_worst`, hybrid and Sobol', budget 300,
   5 trials each, seed 101 and noise key 1: neither the inner search's seed 11 nor its key) on
   the box of `sweeps/falsify_working.toml` (3 s, change times 1-2.5 s, metrics from 1 s);
2. a held-out Monte Carlo set on the full robustness_100k box at 10 s (the first N plants of
   `sweeps/robustness_100k.toml`, seed 2024, metrics from 2 s; never seen in training, whose
   plants come from seeds 1 and 2);
3. the paper's six cases (10 s, noise key 0) against the thresholds of
   `tests/test_paper_claims.py`.

    .venv/bin/python benchmarks/tune_minmax.py --out /tmp/tune_minmax   # ~15 CPU-minutes
    .venv/bin/python benchmarks/tune_minmax.py --out /tmp/tune_minmax \
        --margin robust=/tmp/tune_minmax/tune_worst_case/tuned_gains.json paper=paper
writes benchmarks/tune_minmax.json (and the tuned gains files under --out); the second adds
the robustness margins and a fresh search with computed torque.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import jax
import numpy as np

from anfc_jax.controllers import AnfcGains
from anfc_jax.falsify import find_worst
from anfc_jax.gains_io import gains_to_dict, save_gains
from anfc_jax.scenario import PAPER_CASES, paper_scenario, stack_scenarios
from anfc_jax.sim import simulate_batch
from anfc_jax.sweep.run import run_sweep
from anfc_jax.tune.run import run_tuning

ROOT = Path(__file__).resolve().parent.parent
# label -> overrides of sweeps/tune_minmax.toml (objective worst_case, cvar_alpha 0)
OBJECTIVES = {
    "mean": ["loss.objective='mean'", "loss.cvar_alpha=0.0"],
    "cvar": ["loss.objective='cvar'", "loss.cvar_alpha=0.8"],
    # worst case, the CVaR 0.8 over the union: the pool is the worst 8 of 40 rows
    "worst_case_cvar": ["loss.cvar_alpha=0.8"],
    # worst case, the mean over the union (the config as committed: AnfcGains.robust())
    "worst_case": [],
}
CHANGE_CASES = ("nominal", "stiffness", "mass", "joint_friction", "surface_friction")


def paper_check(gains) -> dict:
    """The six paper cases with `gains` and the pass/fail of test_paper_claims' thresholds."""
    sc = stack_scenarios([paper_scenario(c) for c in PAPER_CASES])
    tr = simulate_batch(sc, "anfc", gains=gains, key=jax.random.PRNGKey(0))
    m = {k: np.asarray(v) for k, v in tr.metrics.items()}
    cases, ok = {}, True
    for i, c in enumerate(PAPER_CASES):
        row = {k: float(m[k][i]) for k in ("rms_position_error", "rms_force_error",
                                           "contact_loss_fraction")}  # fmt: skip
        row["diverged"] = bool(m["diverged"][i])
        if c == "noise":
            passed = (not row["diverged"] and row["rms_position_error"] < 1e-2
                      and row["rms_force_error"] < 1.0)  # fmt: skip
        else:
            passed = (
                not row["diverged"]
                and row["rms_position_error"] < 5e-3
                and row["rms_force_error"] < 0.5
                and row["contact_loss_fraction"] == 0.0
            )
        row["passes"] = bool(passed)
        ok = ok and passed
        cases[c] = row
    return {"cases": cases, "all_pass": ok}


def fresh_search(label: str, gains_file: str, out: Path, budget: int, trials: int) -> dict:
    raw = tomllib.loads((ROOT / "sweeps/falsify_working.toml").read_text())
    raw["name"] = f"fresh_{label}"
    raw["gains"] = gains_file
    raw.pop("margin", None)
    raw["falsify"].update(methods=["hybrid", "sobol"], budget=budget, trials=trials,
                          batch_trials=trials, seed=101, noise_seed=1)  # fmt: skip
    s = find_worst(raw, out / f"fresh_{label}", witnesses=False)
    return {
        m: {
            k: s["methods"][m][k]
            for k in (
                "worst_value",
                "worst_value_q50",
                "falsification_rate",
                "worst_diverged",
                "worst_params",
            )
        }  # fmt: skip
        for m in ("hybrid", "sobol")
    }


def margins_and_ctm(res: dict, out: Path, margins: list[str], budget: int, trials: int) -> None:
    """Margins (`--margin LABEL=GAINS`, the falsify_working box and [margin] settings) and a
    fresh search of the same box with computed torque, for docs/worst-case.md's per-preset
    table."""
    from anfc_jax.falsify import robustness_margin

    raw = tomllib.loads((ROOT / "sweeps/falsify_working.toml").read_text())
    for item in margins:
        label, _, gains = item.partition("=")
        r = dict(raw, name=f"margin_{label}", gains=gains)
        t0 = time.perf_counter()
        m = robustness_margin(r, out / f"margin_{label}")
        res.setdefault("margins", {})[label] = {
            "alpha_margin": m["alpha_margin"], "alpha_fail": m["alpha_fail"],
            "witness": m["witness"], "wall_s": time.perf_counter() - t0,
        }  # fmt: skip
        print("margin", label, m["alpha_margin"], m["alpha_fail"], flush=True)
    ctm = dict(raw, name="fresh_ctm", controller="ctm", gains="default")
    ctm.pop("margin", None)
    ctm["falsify"] = dict(raw["falsify"], methods=["hybrid", "sobol"], budget=budget,
                          trials=trials, batch_trials=trials, seed=101, noise_seed=1)  # fmt: skip
    s = find_worst(ctm, out / "fresh_ctm", witnesses=False)
    res["ctm_fresh_search"] = {
        m: {k: s["methods"][m][k] for k in ("worst_value", "worst_diverged", "worst_params")}
        for m in ("hybrid", "sobol")
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/tune_minmax")
    ap.add_argument("--mc", type=int, default=2000)
    ap.add_argument("--budget", type=int, default=300)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="override stages.0.steps (smoke)")
    ap.add_argument("--json", default=str(ROOT / "benchmarks/tune_minmax.json"))
    ap.add_argument("--objectives", nargs="*", default=list(OBJECTIVES))
    ap.add_argument("--presets", nargs="*", default=["working", "paper"])
    ap.add_argument("--merge", action="store_true", help="add to the existing --json results")
    ap.add_argument("--margin", nargs="*", default=[], help="LABEL=GAINS: margins only")
    args = ap.parse_args()
    if args.margin:
        res = json.loads(Path(args.json).read_text())
        margins_and_ctm(res, Path(args.out), args.margin, args.budget, args.trials)
        Path(args.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"config": "sweeps/tune_minmax.toml", "tuning": {}, "sets": {}}
    if args.merge:
        res = json.loads(Path(args.json).read_text())
    files = {k: k for k in args.presets}
    steps = [] if args.steps is None else [f"stages.0.steps={args.steps}"]
    for name in args.objectives:
        ov = OBJECTIVES[name]
        t0 = time.perf_counter()
        r = run_tuning(ROOT / "sweeps/tune_minmax.toml", out / f"tune_{name}", quiet=True,
                       overrides=ov + steps, evaluate=False)  # fmt: skip
        st = r["state"]
        path = out / f"tune_{name}" / "tuned_gains.json"
        save_gains(r["gains"], path)
        files[name] = str(path)
        res["tuning"][name] = {
            "wall_s": time.perf_counter() - t0,
            "steps": st.step,
            "final_loss": st.history[-1]["loss"],
            "best_validation": st.stages[-1]["best_validation"],
            "searches": st.searches,
            "gains": gains_to_dict(r["gains"]),
        }
        print(name, res["tuning"][name]["wall_s"], st.stages, flush=True)
    for label, f in files.items():
        g = AnfcGains.working() if f == "working" else AnfcGains.paper() if f == "paper" else None
        if g is None:
            from anfc_jax.gains_io import load_gains

            g = load_gains(f)
        t0 = time.perf_counter()
        res["sets"][label] = {"paper": paper_check(g)}
        res["sets"][label]["fresh_search"] = fresh_search(label, f, out, args.budget, args.trials)
        res["sets"][label]["check_wall_s"] = time.perf_counter() - t0
        print(label, json.dumps(res["sets"][label]["fresh_search"], default=str)[:300], flush=True)
    sweep = tomllib.loads((ROOT / "sweeps/robustness_100k.toml").read_text())
    ctrls = {k: {"controller": "anfc", "gains": v} for k, v in files.items()}
    sweep.update(name="tune_minmax_mc", n=args.mc, report=False, chunk_size=512, tile=256)
    sweep["controllers"] = ctrls
    t0 = time.perf_counter()
    table = run_sweep(sweep, out / ("mc_" + "_".join(files)))
    mc_wall = time.perf_counter() - t0
    for label in files:
        rows = table[table["controller"] == label]
        res["sets"][label]["mc"] = {
            "n": int(len(rows)),
            "success": float(rows["success"].mean()),
            "failure": float(1 - rows["success"].mean()),
            "diverged": float(rows["diverged"].mean()),
            "median_rms_force_error": float(np.nanmedian(rows["rms_force_error"])),
            "median_rms_position_error": float(np.nanmedian(rows["rms_position_error"])),
        }
    res.setdefault("mc_wall_s", {})[",".join(files)] = mc_wall
    res["sizes"] = {"mc": args.mc, "fresh_budget": args.budget, "fresh_trials": args.trials}
    Path(args.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
    for label, s in res["sets"].items():
        fw = min(v["worst_value"] for v in s["fresh_search"].values())
        mc = s.get("mc", {"failure": float("nan"), "diverged": float("nan")})
        print(
            f"{label:11s} fresh worst rho {fw:8.3f}  MC fail {mc['failure']:.4f} "
            f"(div {mc['diverged']:.4f})  paper all pass {s['paper']['all_pass']}"
        )


if __name__ == "__main__":
    main()
