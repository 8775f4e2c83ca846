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
# # 05 - The worst case, not only how often
#
# A sweep (notebook 03) says how often a controller fails over a distribution of plants. A
# worst-case search asks which plant in a *box* fails worst, and how far the box can grow
# around the nominal plant before the first failure. This notebook searches a box with
# `anfc_jax.falsify.find_worst` (the same as `anfc falsify CONFIG --out DIR`), looks at the
# witness, compares a directed search (CMA-ES) with plain Monte Carlo on the same budget, and
# runs the robustness margin (`--margin`).

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os
from pathlib import Path

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
ROOT = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "sweeps").is_dir())
CONFIG = ROOT / "sweeps" / ("falsify_smoke.toml" if SMALL else "falsify_working.toml")
OUT = Path(os.environ.get("ANFC_NB_OUT", ROOT / "runs" / "notebooks")) / "05_worst_case"
# forward-only methods in small mode: one compiled program (no value-and-grad)
METHODS = ["random", "cmaes"] if SMALL else ["random", "sobol", "cmaes", "gradient", "hybrid"]
OVERRIDES = [
    f"falsify.methods={METHODS}".replace("'", '"'),
    f"falsify.budget={32 if SMALL else 300}",
    f"falsify.trials={2 if SMALL else 10}",
    f"falsify.batch_trials={2 if SMALL else 10}",
    f"margin.budget={16 if SMALL else 200}",
    f"margin.iterations={2 if SMALL else 6}",
    'margin.method="random"' if SMALL else 'margin.method="cmaes"',
]

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import json
import shutil

import numpy as np
import pandas as pd
from IPython.display import Image, Markdown, display

from anfc_jax import falsify

# %% [markdown]
# ## The problem
#
# The config is a sweep's `[space]` read as a box (each entry's `low`/`high`), a controller and
# its gains, a horizon, the spec (`[success]`) and a `[falsify]` table. The search minimises
# the spec margin rho: positive when the plant meets the spec, negative when it violates it.

# %%
cfg = falsify.load_config(CONFIG, OVERRIDES)
print(CONFIG.read_text())
display(pd.DataFrame(cfg.box.to_dict()).T)

# %% [markdown]
# ## Search

# %%
shutil.rmtree(OUT, ignore_errors=True)
summary = falsify.find_worst(cfg, OUT / "search")
display(Markdown((OUT / "search" / "report.md").read_text().split("## Witnesses")[0]))

# %% [markdown]
# Every evaluated plant is logged with its point in the box and its noise key: the search is
# a table like a sweep's.

# %%
ev = pd.read_parquet(OUT / "search" / "evaluations.parquet")
display(
    ev[["method", "trial", "index", "sims", *cfg.box.names, "rms_force_error", "objective"]].head()
)

# %% [markdown]
# ## Directed search against Monte Carlo on the same budget
#
# `random` is Monte Carlo sampling of the box; `cmaes` spends the same number of simulations
# adapting where it looks. The best value found after each simulation (median over trials):

# %%
display(Image(str(OUT / "search" / "best_vs_simulations.png")))
display(ev.groupby(["method", "trial"]).objective.min().groupby("method").median())

# %% [markdown]
# ## The witness
#
# The worst plant of the directed search, re-simulated with its full time series
# (`falsify.resimulate` replays any row of the table the same way).

# %%
w = summary["methods"]["cmaes"]
print(json.dumps({k: w[k] for k in ("worst_value", "resim_objective", "worst_params")}, indent=1))
display(Image(str(OUT / "search" / "worst" / "cmaes.png")))

# %%
row = ev[ev.method == "cmaes"].sort_values("objective").iloc[0]
u = np.array([[row[f"u.{n}"] for n in cfg.box.names]])
traj = falsify.resimulate(cfg, cfg.box, u)
replayed = falsify.spec_margin({k: np.asarray(v) for k, v in traj.metrics.items()}, cfg.spec)
print("replayed rho:", float(replayed[0]), " logged:", row.objective)

# %% [markdown]
# ## The robustness margin
#
# Bisection on the scale alpha of the box around the nominal plant: the largest alpha at which
# the search finds no violation, and the witness at the first alpha at which it does. It is a
# bound found by search, not a proof.

# %%
mg = falsify.robustness_margin(cfg, OUT / "margin")
print(f"alpha_margin = {mg['alpha_margin']:.3g}, alpha_fail = {mg['alpha_fail']}")
print(mg["note"])
display(pd.DataFrame(mg["history"])[["alpha", "falsified", "best_value", "simulations"]])
