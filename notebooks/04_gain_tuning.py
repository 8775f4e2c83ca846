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
# # 04 - Tuning the gains by gradient descent through the closed loop
#
# The whole closed loop is differentiable, so the gains can be *tuned*: a loss (weighted
# mean-square position and force error over a batch of plant variations) is differentiated
# with respect to the gains through every time step and minimised with optax, over a
# curriculum of horizons.
#
# This notebook tunes the working preset for robustness: on a small batch of plants whose
# stiffness, masses, noise and change time vary (`sweeps/tune_smoke.toml`, edited below; the
# same as `anfc tune CONFIG --out DIR`), then draws the loss curve and compares the gains
# before and after on held-out plants the tuner never saw. Tuning from the paper's printed
# gains, which diverge within about a second, needs the long curriculum of
# `sweeps/tune_paper_start.toml` (up to 10 s, 64 plants): a short run on a small batch does
# not get far, since most plants diverge and a diverged plant has no gradient.

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os
from pathlib import Path

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
ROOT = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "sweeps").is_dir())
CONFIG = ROOT / "sweeps" / "tune_smoke.toml"
# where the run writes (runs/ is git-ignored); the test suite points ANFC_NB_OUT elsewhere
OUT = Path(os.environ.get("ANFC_NB_OUT", ROOT / "runs" / "notebooks")) / "04_gain_tuning"
# edits of the config (like `--set KEY=VALUE` overrides): start from the working preset; a
# few steps when small, else 16 plants over a 1 s horizon with the change inside it
if SMALL:
    EDITS = {
        "start": "working",
        "stages": [{"duration": 0.2, "steps": 3, "transient": 0.05}],
        "loop": {"validate_every": 3},
        "evaluate": {"paper_cases": False},
    }
else:
    EDITS = {
        "start": "working",
        "batch": {"train": 16, "validation": 8, "heldout": 32},
        "space": {"change_time": {"dist": "uniform", "low": 0.3, "high": 0.7}},
        "stages": [{"duration": 1.0, "steps": 30, "transient": 0.2, "learning_rate": 0.02}],
        # reverse mode through checkpointed segments for the longer horizon, smoothed sgn(s)
        "grad": {"mode": "reverse", "remat": "segment", "segment_steps": 50},
        "loss": {"smooth_width": 0.005},
        "loop": {"validate_every": 5},
        "evaluate": {"durations": [1.0], "transient": 0.2, "paper_cases": False},
    }

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import dataclasses
import shutil
import time
import tomllib

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import anfc_jax as anfc
from anfc_jax import tune
from anfc_jax.gains_io import load_gains

# %% [markdown]
# ## The config
#
# `[params]` lists the tuned gains, each with a transform and a box: `log` keeps a gain
# positive and makes a step a relative change (the same for K = 30 and Gamma = 5000),
# `linear` suits gains that start at a bound (the paper's boundary layer and leakage are 0).
# `[space]` describes the plant variations, sampled like a sweep; `[batch]` the sizes of the
# training, validation and held-out sets (different seeds); `[[stages]]` the curriculum.
# `tune.load_config(path, overrides)` reads a file as `anfc tune` does; here the TOML is read
# and edited as a dict, then validated by `tune.build_config`.

# %%
print(CONFIG.read_text())


def edited(table: dict, edits: dict) -> dict:
    """`table` with `edits` applied: nested tables merged, anything else replaced."""
    out = dict(table)
    for k, v in edits.items():
        out[k] = edited(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


raw = tomllib.loads(CONFIG.read_text())
cfg = tune.build_config(edited(raw, EDITS), CONFIG.parent)  # validated: errors name the key
print(f"start: {cfg['start']} gains; {cfg.space.size} tuned entries:")
print(", ".join(cfg.space.labels()))
print(f"stages: {[(s.duration, s.steps) for s in cfg.stages]} (horizon s, steps)")

# %% [markdown]
# ## Tune
#
# `run_tuning` runs the optax loop (clipped Adam, a step with a non-finite gradient is
# skipped, the parameters are projected back into their box), validates on its own plants
# with the exact model every few steps, checkpoints (`resume=True` continues a killed run),
# then evaluates the printed, start, tuned and working gains on the held-out plants and writes
# `tuned_gains.json`, which `anfc paper --gains` and a sweep's `controllers.NAME.gains` read.

# %%
shutil.rmtree(OUT, ignore_errors=True)  # start afresh (or pass resume=True to continue)
t0 = time.perf_counter()
result = tune.run_tuning(cfg, OUT, quiet=True)
print(f"tuned in {time.perf_counter() - t0:.1f} s (compilation included)")
print(sorted(p.name for p in OUT.iterdir()))
tuned = result["gains"]
start = cfg.start_gains

# %% [markdown]
# ## The loss curve
#
# Training loss (on the smoothed model the gradients flow through) per optimiser step, and
# the validation cost (exact model) where it was computed; 1 is a threshold-level error
# (5 mm RMS position or 0.5 N RMS force).

# %%
history = pd.DataFrame(result["state"].history)
values = pd.DataFrame(history.pop("values").tolist(), columns=cfg.space.labels())
fig, axes = plt.subplots(1, 2, figsize=(14, 3.8))
axes[0].semilogy(history.step, history.loss, "-o", ms=3, label="training loss")
val = history.dropna(subset=["validation"])
val = val[np.isfinite(val.validation)]
axes[0].semilogy(val.step, val.validation, "s", label="validation cost")
axes[0].set(xlabel="optimiser step", ylabel="loss", title="loss curve")
axes[0].legend()
for name in ("K", "Lambda", "Gamma"):
    cols = [c for c in values.columns if c.split("[")[0] == name]
    if cols:
        axes[1].semilogy(history.step, values[cols].to_numpy(), label=cols)
axes[1].set(xlabel="optimiser step", ylabel="gain value", title="K, Lambda, Gamma per channel")
axes[1].legend(fontsize=6, ncol=3)
fig.tight_layout()
plt.show()
history.drop(columns=["learning_rate"]).tail()

# %% [markdown]
# Each stage first validates its starting point and hands the best *validated* parameters on
# (to the next stage, and at the end to `tuned_gains.json`), so a run that never beats its
# start on the validation plants returns the start: the three steps of the small run
# (`ANFC_NB_SMALL=1`) are a check of the pipeline and usually do.

# %%
pd.DataFrame(result["state"].stages)

# %% [markdown]
# ## Before and after
#
# The gains themselves, then the held-out evaluation that `run_tuning` wrote
# (`OUT/evaluation.csv`): mean, 95th percentile and worst RMS errors over plants it never
# trained or validated on.

# %%
labels = cfg.space.labels()
u_tuned = np.asarray(cfg.space.from_gains(tuned))
u_start = np.asarray(cfg.space.from_gains(start))
before_after = pd.DataFrame(
    {
        "start": np.concatenate([np.ravel(v) for v in cfg.space.values(u_start).values()]),
        "tuned": np.concatenate([np.ravel(v) for v in cfg.space.values(u_tuned).values()]),
    },
    index=labels,
)
before_after.T.round(4)

# %%
evaluation = pd.DataFrame(result["evaluation"])
evaluation.set_index(["plants", "duration_s", "gains"]).round(4)

# %% [markdown]
# Plant by plant: rebuild the held-out set from the config (`cfg.plants` is the
# `anfc_jax.sweep.ParameterSpace` of `[space]`; the held-out plants are indices 0..n-1 at their
# own seed, with their own sensor-noise keys) and compute every plant's exact metrics with
# `tune.batch_metrics` (a vmapped `anfc.rollout` without recording, the function the
# evaluation used, so nothing compiles again). At the evaluation horizon the change times are
# not rescaled (`scale_change_time` scales them for the shorter training horizons only).

# %%
batch = cfg["batch"]
idx = np.arange(batch["heldout"])
sc, sampled = cfg.plants.sample(batch["heldout_seed"], idx)
dtype = jnp.float64 if cfg["dtype"] == "float64" else jnp.float32


def as_dtype(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


horizon, transient = max(cfg["evaluate"]["durations"]), cfg["evaluate"]["transient"]
sim = tune.SimSpec(
    controller=cfg["controller"],
    dt=cfg["dt"],
    n_steps=int(round(horizon / cfg["dt"])),
    transient=transient,
    integrator=cfg["integrator"],
    noisy=bool(np.any(np.asarray(sc.noise) > 0)),
)
keys = jnp.asarray(cfg.plants.keys(batch["heldout_seed"], idx), jnp.uint32)
metrics = {
    label: tune.batch_metrics(as_dtype(g), as_dtype(sc), keys, sim=sim)
    for label, g in {"start": start, "tuned": tuned}.items()
}
per_plant = pd.DataFrame(sampled)
for label, m in metrics.items():
    per_plant[f"{label} pos (mm)"] = 1e3 * np.asarray(m["rms_position_error"])
    per_plant[f"{label} force (N)"] = np.asarray(m["rms_force_error"])
    per_plant[f"{label} diverged"] = np.asarray(m["diverged"])
per_plant.round(4)

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
for ax, (col, unit) in zip(axes, (("pos", "mm"), ("force", "N")), strict=True):
    xy = per_plant[[f"start {col} ({unit})", f"tuned {col} ({unit})"]].replace(np.inf, np.nan)
    ax.scatter(xy.iloc[:, 0], xy.iloc[:, 1], s=18, label="held-out plant")
    top = 1.05 * np.nanmax(xy.to_numpy())
    ax.plot([0, top], [0, top], "k--", lw=0.8, label="no change")
    ax.set(
        xlabel=f"start: RMS {col} error ({unit})",
        ylabel=f"tuned: RMS {col} error ({unit})",
        title=f"held-out plants, {horizon:g} s (below the diagonal: better)",
    )
    ax.legend(fontsize=8)
fig.tight_layout()
plt.show()
better = (per_plant["tuned pos (mm)"] < per_plant["start pos (mm)"]).mean()
print(f"tuned gains better on position for {better:.0%} of the held-out plants")

# %% [markdown]
# ## Using the tuned gains
#
# `OUT/tuned_gains.json` is an ordinary gains file:
#
# ```bash
# anfc paper --gains runs/notebooks/04_gain_tuning/tuned_gains.json --out anfc-paper-tuned
# ```
#
# or in Python `anfc_jax.gains_io.load_gains(path)`, then `anfc.simulate(sc, gains=...)`
# (below: the paper's mass case, over a longer horizon than the tuning one, where the tuned
# gains may or may not keep their edge). A real tuning run uses a curriculum up to the full
# 10 s and more plants: `sweeps/tune_paper_start.toml` (from the printed gains) and
# `sweeps/tune_ctm.toml` (computed torque); see `anfc tune --help`.

# %%
loaded = load_gains(OUT / "tuned_gains.json")
case = dataclasses.replace(anfc.paper_scenario("mass"), change_time=1.0 if SMALL else 5.0)
duration, window = (2.0, 0.5) if SMALL else (10.0, 2.0)
rows = {}
for label, gains in {"working": anfc.AnfcGains.working(), "tuned": loaded}.items():
    r = anfc.simulate(case, gains=gains, duration=duration, transient=window)
    rows[label] = {
        "RMS pos (mm)": 1e3 * float(r.metrics["rms_position_error"]),
        "RMS force (N)": float(r.metrics["rms_force_error"]),
        "diverged": bool(r.metrics["diverged"]),
    }
pd.DataFrame(rows).transpose().rename_axis(f"paper case 'mass', {duration:g} s")
