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
# # 01 - Reproducing the paper's simulation study
#
# The paper (sec. 6) runs a 3-DoF arm that slides its tip on a circle of radius 1 m over a
# surface while pressing on it with 10 N, and changes the plant at t = 5 s: +100% surface
# stiffness, arm masses, joint friction or surface friction, or runs with 10% sensor noise.
# It compares the adaptive neuro-fuzzy controller (ANFC) with computed torque (CTM).
#
# This notebook runs the six cases with three controllers:
#
# * `anfc`: the ANFC with the **working preset** `anfc.AnfcGains.working()` (the default);
# * `anfc_paper`: the ANFC with the gains **printed in the paper**, `anfc.AnfcGains.paper()`, read
#   literally (they do not work: see docs/model.md and docs/DEVIATIONS.md);
# * `ctm`: computed torque on the nominal model, `anfc.CtmGains()`.
#
# then shows the metrics table, the figures, and how to change a scenario and re-run it in
# about a second. The command line equivalent is `anfc paper --out anfc-paper`.

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
DT = 1e-3  # time step (s)
DURATION = 2.0 if SMALL else 10.0  # simulated time (s); the paper shows 10 s
CHANGE_TIME = 1.0 if SMALL else 5.0  # time of the step change (s); the paper's is 5 s
TRANSIENT = 0.5 if SMALL else 2.0  # the metrics window starts here (s)
SEED = 0  # PRNG seed of the sensor noise
DETAIL_CASE = "mass"  # the case shown panel by panel

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import dataclasses
import time

import jax
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import anfc_jax as anfc
from anfc_jax import plots

print(f"anfc-jax {anfc.__version__}, jax {jax.__version__} on {jax.devices()[0].platform}")

# %% [markdown]
# ## The six cases
#
# `anfc.paper_scenario(name)` builds one case; every change is a factor applied from
# `change_time` on. `anfc.stack_scenarios` stacks them into one batched `Scenario`, so that
# `anfc.simulate_batch` runs all six with one compiled `vmap`.

# %%
cases = anfc.PAPER_CASES
scenarios = [dataclasses.replace(anfc.paper_scenario(c), change_time=CHANGE_TIME) for c in cases]
batch = anfc.stack_scenarios(scenarios)
pd.DataFrame(
    [
        {
            "case": c,
            "stiffness x": float(s.stiffness_factor),
            "mass x": float(s.mass_factor),
            "joint friction x": float(s.joint_friction_factor),
            "surface friction x": float(s.surface_friction_factor),
            "noise": float(s.noise),
            "change at (s)": float(s.change_time),
        }
        for c, s in zip(cases, scenarios, strict=True)
    ]
).set_index("case")

# %% [markdown]
# ## Run the three controllers
#
# The first call of each controller compiles the closed loop (one `lax.scan` over time, vmapped
# over the six cases); the ANFC with the paper's gains reuses the working preset's compiled
# function, since only the gain *values* differ. The same key gives every case the same noise
# sequence (only the `noise` case has noise switched on).

# %%
controllers = {
    "anfc": ("anfc", anfc.AnfcGains.working()),
    "anfc_paper": ("anfc", anfc.AnfcGains.paper()),
    "ctm": ("ctm", anfc.CtmGains()),
}
key = jax.random.PRNGKey(SEED)
runs = {}
for label, (kind, gains) in controllers.items():
    t0 = time.perf_counter()
    runs[label] = anfc.simulate_batch(
        batch, kind, gains=gains, dt=DT, duration=DURATION, key=key, transient=TRANSIENT
    )
    jax.block_until_ready(runs[label].x)
    print(f"{label:>10}: {len(cases)} cases x {DURATION:g} s in {time.perf_counter() - t0:.1f} s")

# %% [markdown]
# ## The metrics table
#
# The metrics (see `anfc.METRIC_NAMES`) are reduced inside the scan over `t >= transient`:
# RMS and max position error in the plane, RMS and max normal-force error, the fraction of
# steps off the surface, the peak joint torque, and whether (and when) the rollout diverged.
# A diverged rollout has infinite error metrics, so it always ranks worst.

# %%
rows = []
for label, traj in runs.items():
    m = {k: np.asarray(v) for k, v in traj.metrics.items()}
    for i, case in enumerate(cases):
        rows.append(
            {
                "case": case,
                "controller": label,
                "RMS pos (mm)": 1e3 * m["rms_position_error"][i],
                "max pos (mm)": 1e3 * m["max_position_error"][i],
                "RMS force (N)": m["rms_force_error"][i],
                "max force (N)": m["max_force_error"][i],
                "contact loss": m["contact_loss_fraction"][i],
                "peak torque (N m)": m["peak_torque"][i],
                "diverged": bool(m["diverged"][i]),
                "diverged at (s)": m["divergence_time"][i],
            }
        )
table = pd.DataFrame(rows)
table.round(3)

# %% [markdown]
# The same numbers side by side: position and force error per case and controller.

# %%
table.pivot(index="case", columns="controller", values=["RMS pos (mm)", "RMS force (N)"]).loc[
    list(cases)
].round(3)

# %% [markdown]
# ## The figures
#
# Position error and force error over time, per case and controller (the paper's Figs 11-25
# show position, force and torques of one controller per figure). The change time is dashed.

# %%
fig, axes = plt.subplots(len(cases), 2, figsize=(12, 2.4 * len(cases)), sharex=True)
for i, case in enumerate(cases):
    for label, traj in runs.items():
        d = plots.member(traj, i)
        err = np.hypot(d.x[:, 0] - d.x_des[:, 0], d.x[:, 1] - d.x_des[:, 1])
        axes[i, 0].plot(d.t, 1e3 * err, lw=0.8, label=label)
        axes[i, 1].plot(d.t, d.f_e - d.f_des, lw=0.8, label=label)
    axes[i, 0].set(ylabel=f"{case}\npos. error (mm)", yscale="log")
    axes[i, 1].set(ylabel="f_e - f_d (N)", yscale="symlog")
    for ax in axes[i]:
        ax.axvline(CHANGE_TIME, color="grey", ls="--", lw=0.8)
axes[0, 0].legend(fontsize=8)
axes[-1, 0].set_xlabel("t (s)")
axes[-1, 1].set_xlabel("t (s)")
fig.tight_layout()
plt.show()

# %% [markdown]
# Every panel of one case for the working ANFC (`anfc_jax.plots.PANELS`; each panel function
# draws one quantity of a single, unbatched trajectory on a matplotlib `Axes`).

# %%
detail = plots.member(runs["anfc"], cases.index(DETAIL_CASE))
fig, axes = plt.subplots(3, 3, figsize=(15, 11))
for ax, panel in zip(axes.flat, plots.PANELS, strict=True):
    panel(ax, detail)
fig.suptitle(f"{DETAIL_CASE}: ANFC, working preset")
fig.tight_layout()
plt.show()

# %% [markdown]
# ### The printed gains
#
# With `AnfcGains.paper()` the force channel barely acts (its error is in metres against a
# 10 kN/m surface), the friction adaptation runs away, and some cases diverge: their curves
# stop where the rollout was flagged and frozen. This is a finding of the reproduction, not a
# bug to hide; docs/DEVIATIONS.md lists every change the working preset makes.

# %%
paper_rows = table[table.controller == "anfc_paper"].set_index("case")
paper_rows[["RMS pos (mm)", "RMS force (N)", "diverged", "diverged at (s)"]]

# %% [markdown]
# ## Change a scenario and re-run (compiled once)
#
# `anfc.simulate` is jit-compiled and cached on its *static* arguments: the controller, the
# number of steps (`duration / dt`), the integrator, `record`, and whether the scenario has
# noise at all. Every number inside the `Scenario` and the `AnfcGains` is a traced value, so any
# new value reuses the compiled code. Edit `changes` below and re-run the cell: only the first
# run compiles; later runs take about a second on a laptop CPU at the full 10 s.
# (Changing `duration`, `dt`, the controller or turning noise on or off compiles once more.)

# %%
base = dataclasses.replace(anfc.paper_scenario(DETAIL_CASE), change_time=CHANGE_TIME)


def run(sc: anfc.Scenario, gains: anfc.AnfcGains | None = None) -> tuple[anfc.Trajectory, float]:
    """One rollout of the working ANFC (or `gains`); returns it and its wall time (s)."""
    t0 = time.perf_counter()
    traj = anfc.simulate(sc, gains=gains, dt=DT, duration=DURATION, transient=TRANSIENT)
    jax.block_until_ready(traj.x)
    return traj, time.perf_counter() - t0


_, first = run(base)
print(f"first run (compiles): {first:.1f} s")

# %%
changes = {"mass_factor": 3.0, "angular_speed": 0.8}  # <- edit me: any Scenario field
edited = dataclasses.replace(base, **changes)
traj, wall = run(edited)
print(f"re-run with {changes}: {wall:.2f} s")
print({k: round(float(v), 4) for k, v in traj.metrics.items()})

fig, axes = plt.subplots(1, 3, figsize=(15, 3.5))
plots.plot_path(axes[0], traj)
plots.plot_position_error(axes[1], traj)
plots.plot_force(axes[2], traj)
fig.tight_layout()
plt.show()

# %% [markdown]
# Nested fields work the same way: the plant is `Scenario.arm` (`anfc.ArmParams`) and the
# surface `Scenario.surface` (`anfc.SurfaceParams`). Values out of their physical range are
# refused with a `ValueError` that names the field and the allowed range.

# %%
softer = dataclasses.replace(base, surface=anfc.SurfaceParams(stiffness=3.0e3))
traj, wall = run(softer)
print(
    f"surface stiffness 3 kN/m: {wall:.2f} s, RMS force error "
    f"{float(traj.metrics['rms_force_error']):.3f} N"
)
try:
    dataclasses.replace(base, radius=2.0)
except ValueError as err:
    print("refused:", err)

# %% [markdown]
# ### Optional: sliders
#
# With `ipywidgets` installed (`pip install ipywidgets`; not a dependency of anfc-jax), the
# cell below draws sliders that re-run the compiled rollout on every change.

# %%
try:
    import ipywidgets as widgets
except ImportError:
    widgets = None
    print("ipywidgets is not installed: no sliders (pip install ipywidgets)")

if widgets is not None:

    def _show(mass_factor: float, stiffness_factor: float, angular_speed: float) -> None:
        sc = dataclasses.replace(
            base,
            mass_factor=mass_factor,
            stiffness_factor=stiffness_factor,
            angular_speed=angular_speed,
        )
        tr, w = run(sc)
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.5))
        plots.plot_position_error(axes[0], tr)
        plots.plot_force(axes[1], tr)
        fig.suptitle(f"re-run in {w:.2f} s")
        plt.show()

    widgets.interact(
        _show,
        mass_factor=widgets.FloatSlider(value=2.0, min=0.5, max=4.0, step=0.1),
        stiffness_factor=widgets.FloatSlider(value=1.0, min=0.25, max=4.0, step=0.25),
        angular_speed=widgets.FloatSlider(value=0.5, min=0.1, max=1.5, step=0.1),
    )
