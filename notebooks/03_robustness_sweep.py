# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 - A robustness sweep
#
# The paper tests six hand-picked cases. A sweep asks the broader question: over a whole
# *distribution* of plants (surface stiffness, arm masses, sensor noise, time of the change),
# how often does each controller succeed, where does it fail, and why?
#
# A sweep is a TOML file in `sweeps/` (copy one and edit it). This notebook runs the small
# `sweeps/smoke.toml` through `anfc_jax.sweep.run_sweep` (the same as
# `anfc sweep sweeps/smoke.toml --out DIR`), loads the results table with pandas, shows the
# report's plots, and finds and replays the worst scenarios with their full time series.

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os
from pathlib import Path

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
ROOT = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "sweeps").is_dir())
CONFIG = ROOT / "sweeps" / "smoke.toml"
# where the sweep writes (runs/ is git-ignored); the test suite points ANFC_NB_OUT elsewhere
OUT = Path(os.environ.get("ANFC_NB_OUT", ROOT / "runs" / "notebooks")) / "03_robustness_sweep"
# `--set KEY=VALUE` overrides of the config: sizes, durations, the window of the change (small:
# the ANFC only, one compilation less)
OVERRIDES = (
    [
        "n=32",
        "chunk_size=16",
        "tile=16",
        "duration=2.0",
        "transient=0.5",
        "worst_k=0",
        'controllers=["anfc"]',
    ]
    if SMALL
    else [
        "n=1024",
        "chunk_size=256",
        "tile=128",
        "duration=10.0",
        "transient=2.0",
        "worst_k=0",
        "space.change_time.low=3.0",
        "space.change_time.high=7.0",
    ]
)
K_WORST = 3  # worst scenarios replayed per controller

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import json
import shutil
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import Image, Markdown, display

import anfc_jax as anfc
from anfc_jax import plots, sweep

# %% [markdown]
# ## The config
#
# `[space]` says what varies and how (see `anfc_jax.sweep.space` for every distribution);
# `controllers` what is compared; `[success]` the bounds a row must meet. `load_config`
# validates everything before anything runs and names the key of any mistake.

# %%
print(CONFIG.read_text())
cfg = sweep.load_config(CONFIG, OVERRIDES)
print(f"{cfg.n} scenarios x {len(cfg.controllers)} controllers, {cfg.duration:g} s each;")
print("varied:", ", ".join(cfg.space.varied))

# %%
try:
    sweep.load_config(CONFIG, ["space.mass_factor.low=-1"])
except ValueError as err:
    print("refused:", err)

# %% [markdown]
# ## Run it
#
# One function per controller is compiled ahead of time, then the scenarios run chunk by
# chunk (sharded over the devices, `vmap` inside), each chunk written atomically to `OUT`. An
# interrupted sweep continues with `resume=True` (`anfc sweep ... --resume`); scenario i is
# always drawn from `fold_in(PRNGKey(seed), i)`, so results do not depend on chunking or
# devices.

# %%
shutil.rmtree(OUT, ignore_errors=True)  # start afresh (or pass resume=True to continue)
t0 = time.perf_counter()
table = sweep.run_sweep(CONFIG, OUT, overrides=OVERRIDES)
print(f"sweep done in {time.perf_counter() - t0:.1f} s")
summary = json.loads((OUT / "summary.json").read_text())
{k: summary[k] for k in ("rows", "compile_s", "run_s", "scenario_steps_per_s")}

# %% [markdown]
# ## The results table
#
# One row per (controller, scenario): the scenario index, the sampled values of every varied
# name, every metric and `success`. `run_sweep` returns it as a DataFrame; on disk it is
# `results.parquet` (or `.npz`), readable without this package.

# %%
results = pd.read_parquet(OUT / "results.parquet") if cfg.format == "parquet" else table
print(sorted(os.listdir(OUT)))
results.head()


# %%
def quantile(p: float, scale: float = 1.0):
    """Aggregation: the p-quantile without interpolation (a diverged row is +inf)."""
    return lambda v: scale * v.quantile(p, interpolation="higher")


per_controller = results.groupby("controller").agg(
    n=("index", "size"),
    success=("success", "mean"),
    diverged=("diverged", "mean"),
    pos_q50_mm=("rms_position_error", quantile(0.5, 1e3)),
    pos_q95_mm=("rms_position_error", quantile(0.95, 1e3)),
    force_q50_N=("rms_force_error", quantile(0.5)),
    force_q95_N=("rms_force_error", quantile(0.95)),
)
per_controller.round(3)

# %% [markdown]
# ## The report
#
# `run_sweep` writes `OUT/report/` at the end (or `anfc report DIR`, or
# `anfc_jax.sweep.write_report(DIR)` for a finished sweep): `report.md`, `stats.json` and the
# plots below.

# %%
report = sweep.write_report(OUT)
text = report.read_text()
display(Markdown(text.split("## Error distributions")[0]))
for png in sorted(report.parent.glob("*.png")):
    print(png.name)
    display(Image(filename=str(png)))

# %% [markdown]
# ## How sure are these numbers? Intervals
#
# A rate from n runs is uncertain: `anfc_jax.sweep.intervals` gives each rate (success,
# divergence, each `[success]` spec's violation) with a 95% interval (Wilson's score interval;
# Clopper-Pearson's exact one beside it) and the number of runs that would halve it, and each
# error quantile with a distribution-free (order-statistic) interval. They take the results
# table as it is.

# %%
from anfc_jax.sweep.dgsm import dgsm, metric_gradients
from anfc_jax.sweep.importance import fit_proposal
from anfc_jax.sweep.intervals import quantile_interval
from anfc_jax.sweep.sobol import sobol_table
from anfc_jax.sweep.summary import rate_table

rates = rate_table(results, cfg.success)
pd.DataFrame(
    [
        {
            "controller": c,
            "rate": what,
            "estimate": r["rate"],
            "wilson": tuple(np.round(r["wilson"], 4)),
            "clopper-pearson": tuple(np.round(r["clopper_pearson"], 4)),
            "runs to halve": r["runs_to_halve"],
        }
        for c, per in rates.items()
        for what, r in [("success", per["success"]), ("diverged", per["divergence"])]
    ]
)

# %%
pd.DataFrame(
    [
        {"controller": c, **quantile_interval(g["rms_position_error"] * 1e3, q)}
        for c, g in results.groupby("controller")
        for q in (0.5, 0.95)
    ]
).rename(columns={"value": "RMS position error (mm)"})

# %% [markdown]
# ## Which factors matter? Sobol' indices from a Saltelli design
#
# `[space] design = "saltelli"` lays the scenarios out in blocks of d + 2 rows (A, A with one
# column from B for each factor, B); the first-order index S1 of a factor is the share of an
# output's variance it explains alone, the total index ST its share with all its interactions.
# Other designs: `"sobol"`, `"halton"`, `"lhs"` (quasi-random, see `anfc_jax.sweep.design`).
# Rows stay pure functions of (seed, i): chunking and devices change nothing.

# %%
d = len(cfg.space.random_names)
BASE_POINTS = 8 if SMALL else 128
SALTELLI = OUT.parent / "03_saltelli"
shutil.rmtree(SALTELLI, ignore_errors=True)
sal_overrides = [*OVERRIDES, 'space.design="saltelli"', f"n={BASE_POINTS * (d + 2)}"]
sal = sweep.run_sweep(CONFIG, SALTELLI, overrides=sal_overrides)
sal_cfg = sweep.load_config(CONFIG, sal_overrides)
sobol = sobol_table(sal, cfg.space.random_names, cfg.success, "saltelli")
label = cfg.controllers[0].label
pd.DataFrame(
    {
        out: {f: f"{r[f]['S1']:.2f} / {r[f]['ST']:.2f}" for f in cfg.space.random_names}
        for out, r in sobol[label].items()
        if out in ("failure", "log10 rms_position_error", "log10 rms_force_error")
    }
)  # S1 / ST

# %% [markdown]
# ## And the gradients? Derivative-based measures (DGSM)
#
# The simulator is differentiable, so the derivative of every metric with respect to every
# plant factor costs one backward pass: `metric_gradients` re-runs rows of the sweep
# through `jax.vjp` (on the smooth mean-square loss terms), `dgsm` averages the squared
# gradients; normalised by a uniform factor's range, nu (b - a)^2 / (pi^2 V) bounds its total
# Sobol' index. (The change time is a switching time: a discrete-time metric is piecewise
# constant in it, so it has no DGSM.) `write_report(DIR, gradient_rows=K)` puts both rankings
# and a tornado chart into the report.

# %%
# small: a 0.5 s horizon keeps the gradient program quick to compile
short = ["duration=0.5", "transient=0.2"] if SMALL else []
grad_cfg = sweep.load_config(CONFIG, [*sal_overrides, *short])
rows = np.arange(4 if SMALL else 64) * (d + 2)  # the A rows of the first blocks
g = metric_gradients(grad_cfg, rows)
measures = dgsm(g, grad_cfg.space)
pd.DataFrame({out: {f: r[f]["normalised"] for f in g["names"]} for out, r in measures.items()})

# %%
report = sweep.write_report(SALTELLI)
tornado = report.parent / "sensitivity.png"
if tornado.exists():  # (absent when no output varies)
    display(Image(filename=str(tornado)))
display(Markdown(report.read_text().split("## Global sensitivity")[1].split("\n## ")[0]))

# %% [markdown]
# ## Rare failures: importance sampling
#
# Where failures are rare, plain Monte Carlo spends almost every run far from the failure
# boundary. `fit_proposal` fits an `importance` design (a defensive mixture of the
# nominal distribution and Beta densities on the unit cube) to the failures of a first pass;
# a sweep with that design, weighted by `importance_weights`, estimates the failure rate
# with `importance_estimate`, whose `variance_ratio` compares it with plain Monte Carlo
# at the same number of runs (`docs/results/sensitivity_sobol/importance_study.py` does it on a
# box where the working preset fails in under 1% of plants).

# %%
u = sal_cfg.space.unit_points(sal_cfg.seed, sal.loc[sal.controller == label, "index"].to_numpy())
fail = ~sal.loc[sal.controller == label, "success"].to_numpy()
try:
    print(fit_proposal(u, fail, sal_cfg.space.random_names))
except ValueError as err:  # too few failures in a small first pass
    print(err)

# %% [markdown]
# ## The worst scenarios, and how to replay them
#
# Rank the rows by a metric (a diverged row has +inf errors, so it ranks first), take the
# scenario indices, and rebuild those scenarios exactly from the config:
# `cfg.space.sample_with_keys(cfg.seed, indices)` gives the stacked `Scenario` and the sensor
# noise keys the sweep used. `anfc.simulate_batch` then replays them with `record=True`.
# (A config's `worst_k = k` makes the sweep itself store the k worst time series in
# `OUT/worst/<controller>.npz`.)

# %%
metric = cfg.worst_by
worst = (
    results.assign(_score=results[metric].fillna(np.inf))
    .sort_values(["controller", "_score", "index"], ascending=[True, False, True])
    .groupby("controller")
    .head(K_WORST)
    .drop(columns="_score")
)
worst[["controller", "index", *cfg.space.varied, "rms_position_error", metric, "diverged"]]

# %%
replays = {}
for spec in cfg.controllers:
    idx = worst.loc[worst.controller == spec.label, "index"].to_numpy(np.int64)
    sc, values, keys = cfg.space.sample_with_keys(cfg.seed, idx)
    replays[spec.label] = (
        idx,
        anfc.simulate_batch(
            sc,
            spec.kind,
            gains=spec.gains,
            dt=cfg.dt,
            duration=cfg.duration,
            key=jnp.asarray(keys),
            transient=cfg.transient,
            integrator=cfg.integrator,
            dtype=cfg.dtype,
        ),
    )
    jax.block_until_ready(replays[spec.label][1].x)

check = []
for label, (idx, traj) in replays.items():
    for i, index in enumerate(idx):
        row = results[(results.controller == label) & (results["index"] == index)].iloc[0]
        check.append(
            {
                "controller": label,
                "index": int(index),
                f"sweep {metric}": row[metric],
                f"replay {metric}": float(traj.metrics[metric][i]),
            }
        )
pd.DataFrame(check)

# %% [markdown]
# The replay reproduces the sweep's metrics (up to float rounding: the sweep ran the rows in
# tiles of a different batch shape). The worst scenario of each controller, panel by panel:

# %%
for label, (idx, traj) in replays.items():
    d = plots.member(traj, 0)
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.4))
    for ax, panel in zip(
        axes,
        (plots.plot_path, plots.plot_position_error, plots.plot_force, plots.plot_torques),
        strict=True,
    ):
        panel(ax, d)
    chosen = worst[(worst.controller == label) & (worst["index"] == idx[0])].iloc[0]
    desc = ", ".join(f"{n} = {chosen[n]:.3g}" for n in cfg.space.varied)
    fig.suptitle(f"{label}, worst by {metric}: scenario {idx[0]} ({desc})", fontsize=10)
    fig.tight_layout()
    plt.show()

# %% [markdown]
# ## Going further
#
# - Edit a copy of `sweeps/smoke.toml`: any `Scenario` field can vary (`arm.m2`,
#   `surface.g0`, `case = {dist = "choice", values = [...]}`, grids for full factorials).
# - Compare tuned gains: `[controllers.tuned] controller = "anfc", gains = "tuned.json"`
#   (see notebook 04).
# - `sweeps/robustness_100k.toml` is the large sweep; on a GPU or several hosts see
#   `anfc sweep --help`.
