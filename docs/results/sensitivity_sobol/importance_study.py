"""Rare failures: importance sampling against plain Monte Carlo at the same number of runs.

The box is `sweeps/sensitivity_sobol.toml`'s (the robustness_100k box) with the surface
stiffness from 4 kN/m up, where the working ANFC preset fails in under 1% of plants. Steps:

1. a plain Monte Carlo pass of N runs (random design, seed 1);
2. `anfc_jax.sweep.importance.fit_proposal` on its failures (unit-cube coordinates) gives an
   ``importance`` design;
3. an importance-sampling pass of N runs with that design (seed 2), weighted by 1 / q(u);
4. both estimates, their variances and the variance ratio go to ``importance.json`` and
   ``importance.md`` beside this file, with the rate of the Saltelli sweep's rows inside the box
   as an independent reference (when ``--sobol-dir`` holds that sweep);
5. with ``--repeats R``, R more independent passes of each (other seeds, the same proposal):
   the spread of the 1 + R estimates of each estimator measures its variance directly.

    python docs/results/sensitivity_sobol/importance_study.py --runs runs/importance \\
        --sobol-dir runs/sensitivity_sobol --n 4096
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import numpy as np

from anfc_jax.sweep import importance, intervals, sobol, table
from anfc_jax.sweep.config import load_config
from anfc_jax.sweep.report import write_report
from anfc_jax.sweep.run import run_sweep
from anfc_jax.sweep.store import write_json

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
LOW_STIFFNESS = 4000.0  # N/m


def box_config(n: int, seed: int, design: object = "random") -> dict:
    """The sensitivity sweep's settings on the box, with this size, seed and design."""
    raw = tomllib.loads((ROOT / "sweeps" / "sensitivity_sobol.toml").read_text())
    space = dict(raw["space"])
    space["surface.stiffness"] = {**space["surface.stiffness"], "low": LOW_STIFFNESS}
    space["design"] = design
    name = f"importance_{'mc' if design == 'random' else 'is'}"
    return {**raw, "name": name, "n": n, "seed": seed, "space": space, "report": False}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True, help="directory for the two sweeps")
    ap.add_argument("--sobol-dir", type=Path, help="the sensitivity_sobol sweep (reference)")
    ap.add_argument("--n", type=int, default=4096, help="runs per pass")
    ap.add_argument("--repeats", type=int, default=0, help="more passes of each, other seeds")
    args = ap.parse_args()

    mc_cfg = box_config(args.n, 1)
    mc = table.as_columns(run_sweep(mc_cfg, args.runs / "mc", resume=(args.runs / "mc").exists()))
    cfg = load_config(mc_cfg)
    success = cfg.success
    fail_mc = sobol.sensitivity_outputs(mc, success)["failure"]
    u = cfg.space.unit_points(cfg.seed, mc["index"])
    proposal = importance.fit_proposal(u, fail_mc.astype(bool), cfg.space.random_names)

    is_cfg = box_config(args.n, 2, proposal)
    is_dir = args.runs / "is"
    tab = table.as_columns(run_sweep(is_cfg, is_dir, resume=is_dir.exists()))
    write_report(is_dir)
    is_space = load_config(is_cfg).space
    w = importance.importance_weights(is_space, 2, tab["index"])
    fail_is = sobol.sensitivity_outputs(tab, success)["failure"]

    out = {
        "box": {"surface.stiffness low (N/m)": LOW_STIFFNESS, "config": mc_cfg["space"]},
        "runs_per_pass": args.n,
        "proposal": proposal,
        "plain_mc": importance.importance_estimate(fail_mc, np.ones(len(fail_mc))),
        "plain_mc_wilson": intervals.rate_interval(int(fail_mc.sum()), len(fail_mc)),
        "importance": importance.importance_estimate(fail_is, w),
    }
    if args.repeats:
        out["repeats"] = repeats(args, proposal, success, out)
    if args.sobol_dir:
        _, sob = table.load_results(args.sobol_dir)
        inside = sob["surface.stiffness"] >= LOW_STIFFNESS
        f = sobol.sensitivity_outputs(sob, success)["failure"][inside]
        out["reference_saltelli_rows_in_box"] = intervals.rate_interval(int(f.sum()), len(f))
    write_json(HERE / "importance.json", out)
    (HERE / "importance.md").write_text(markdown(out))
    print(markdown(out))


def repeats(args: argparse.Namespace, proposal: dict, success: dict, out: dict) -> dict:
    """1 + R independent estimates per estimator, and their empirical variance."""
    est: dict[str, list[float]] = {
        "plain_mc": [out["plain_mc"]["rate"]],
        "importance": [out["importance"]["rate"]],
    }
    for r in range(args.repeats):
        for kind, seed, design in (
            ("plain_mc", 101 + r, "random"),
            ("importance", 201 + r, proposal),
        ):
            cfg = box_config(args.n, seed, design)
            d = args.runs / f"{kind}_{seed}"
            tab = table.as_columns(run_sweep(cfg, d, resume=d.exists()))
            fail = sobol.sensitivity_outputs(tab, success)["failure"]
            w = np.ones(len(fail))
            if kind == "importance":
                w = importance.importance_weights(load_config(cfg).space, seed, tab["index"])
            est[kind].append(float(np.mean(w * fail)))
    res = {
        k: {"estimates": v, "empirical_variance": float(np.var(v, ddof=1))} for k, v in est.items()
    }
    res["empirical_variance_ratio"] = (
        res["plain_mc"]["empirical_variance"] / res["importance"]["empirical_variance"]
    )
    return res


def markdown(out: dict) -> str:
    """The comparison as a Markdown table."""
    mc, imp = out["plain_mc"], out["importance"]
    lines = [
        "| estimator | runs | failures seen | failure rate [95% interval] | variance of the "
        "estimate | equivalent plain-MC runs |",
        "|---|---|---|---|---|---|",
        f"| plain Monte Carlo | {mc['n']} | {mc['failures']} | {100 * mc['rate']:.3f}% "
        f"[{100 * out['plain_mc_wilson']['lo']:.3f}, {100 * out['plain_mc_wilson']['hi']:.3f}] "
        f"(Wilson) | {mc['variance']:.3g} | {mc['n']} |",
        f"| importance sampling | {imp['n']} | {imp['failures']} | {100 * imp['rate']:.3f}% "
        f"[{100 * imp['lo']:.3f}, {100 * imp['hi']:.3f}] (normal) | {imp['variance']:.3g} | "
        f"{imp['equivalent_mc_runs']:.0f} |",
    ]
    ref = out.get("reference_saltelli_rows_in_box")
    if ref:
        lines.append(
            f"| reference: Saltelli rows in the box | {ref['n']} | {ref['k']} | "
            f"{100 * ref['rate']:.3f}% [{100 * ref['lo']:.3f}, {100 * ref['hi']:.3f}] (Wilson, "
            "rows of a block are correlated) | | |"
        )
    lines += [
        "",
        f"Variance ratio (plain MC p(1 - p) / N over importance sampling, at the same N and "
        f"the importance estimate of p): {imp['variance_ratio']:.2f}; Kish's effective sample "
        f"size of the weights {imp['ess']:.0f} of {imp['n']}; proposal "
        f"`{json.dumps(out['proposal']['proposal'])}` with defensive weight "
        f"{out['proposal']['defensive']}.",
        "",
    ]
    rep = out.get("repeats")
    if rep:
        mc_r, is_r = rep["plain_mc"], rep["importance"]
        passes = len(mc_r["estimates"])

        def fmt(v: list[float]) -> str:
            return ", ".join(f"{100 * x:.3f}%" for x in v)

        lines += [
            f"Independent repeats ({passes} passes of {out['runs_per_pass']} runs each): "
            f"plain Monte Carlo {fmt(mc_r['estimates'])} (empirical variance "
            f"{mc_r['empirical_variance']:.3g}); importance sampling {fmt(is_r['estimates'])} "
            f"(empirical variance {is_r['empirical_variance']:.3g}); ratio "
            f"{rep['empirical_variance_ratio']:.2f}.",
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
