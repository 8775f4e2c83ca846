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
# # 02 - Inside the controller
#
# The ANFC of the paper has, per Cartesian channel i (x1, x2 and the penetration
# delta = f_e / k_hat), a neuro-fuzzy **subcontroller** h_i(||x||, s_i) = w_i^T eta_i with 9
# rules (table 1, eqs 24-25), and, along x1 and x2, a friction **subcompensator**
# f_s_hat_i = theta_i^T xi_i(xdot_i) f_e with 7 rules (table 2, eqs 26-30). The control law
# (eq. 58) is f = w^T eta + f_e + f_s_hat + K s + Q sgn(s), and the weights adapt by eq. (46):
# dw_i/dt = Gamma_i s_i eta_i, dtheta_i/dt = Phi_i s_i f_e xi_i.
#
# This notebook draws the membership functions and rule surfaces, then runs the six paper cases
# and looks at how w and theta adapt after the change, at the estimated against the actual
# friction and stiffness, and at the Lyapunov terms (eq. 33, Fig. 27).

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
DT = 1e-3  # time step (s)
DURATION = 2.0 if SMALL else 10.0  # simulated time (s)
CHANGE_TIME = 1.0 if SMALL else 5.0  # time of the step change (s); the paper's is 5 s
TRANSIENT = 0.5 if SMALL else 2.0  # the metrics window starts here (s)
SEED = 0  # PRNG seed of the sensor noise
N_GRID = 31 if SMALL else 121  # resolution of the rule-surface plots
CHANNEL = 0  # subcontroller shown in detail: 0 = x1, 1 = x2, 2 = force (penetration)

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import dataclasses

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import anfc_jax as anfc
from anfc_jax import plots
from anfc_jax.controllers import fuzzy

gains = anfc.AnfcGains.working()
mf = gains.memberships
CHANNELS = ("x1", "x2", "delta (force)")
S_SETS, NORM_SETS = ("N", "Z", "P"), ("P", "PM", "PB")
V_SETS = ("NB", "NM", "N", "Z", "P", "PM", "PB")
RULES = [f"s {a} / |x| {b}" for a in S_SETS for b in NORM_SETS]  # table 1, row by row

# %% [markdown]
# ## Membership functions
#
# The paper's Figs 7-10 are lost, so the input sets are our choice (`anfc.Memberships`):
# Gaussians, normalised in log space (a softmax of log-memberships) so that far from every
# centre the nearest set takes the whole weight instead of 0/0. Solid lines are the normalised
# memberships the controller uses, dashed the raw Gaussians.


# %%
def draw_sets(ax, x, centres, widths, names, xlabel):
    raw = np.exp(np.asarray(fuzzy.gaussian_log_membership(x, centres, widths)))
    norm = np.asarray(fuzzy.normalised_memberships(x, centres, widths))
    for j, name in enumerate(names):
        (line,) = ax.plot(x, norm[:, j], label=name)
        ax.plot(x, raw[:, j], "--", color=line.get_color(), lw=0.7)
    ax.set(xlabel=xlabel, ylabel="membership")
    ax.legend(fontsize=7, ncol=2)


fig, axes = plt.subplots(1, 4, figsize=(18, 3.2))
draw_sets(
    axes[0], np.linspace(0.0, 2.0, 400), mf.norm_centres, mf.norm_widths, NORM_SETS, "||x|| (m)"
)
axes[0].set_title("||x||, every subcontroller")
for i in (0, 2):
    s = np.linspace(
        -3 * float(mf.s_widths[i].max()) - float(mf.s_centres[i].max()),
        3 * float(mf.s_widths[i].max()) + float(mf.s_centres[i].max()),
        400,
    )
    ax = axes[1 if i == 0 else 2]
    draw_sets(ax, s, mf.s_centres[i], mf.s_widths[i], S_SETS, f"s{i + 1} (m/s)")
    ax.set_title(f"s_{i + 1}, subcontroller {CHANNELS[i]}")
draw_sets(
    axes[3],
    np.linspace(-1.0, 1.0, 400),
    mf.velocity_centres,
    mf.velocity_widths,
    V_SETS,
    "tip velocity component (m/s)",
)
axes[3].set_title("xdot_1, xdot_2, friction subcompensators")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Rule surfaces before adaptation
#
# With singleton fuzzification, product inference and the centre-average defuzzifier, a
# subcontroller's output is `w_i . firing(||x||, s_i)` (`fuzzy.grid_firing_strengths`,
# `fuzzy.defuzzify`). The initial weights w(0) = [-4 ... 4] (sec. 6), in the order of table 1,
# make the surface increase with s_i: the "prior knowledge" the paper mentions.

# %%
norm_grid = np.linspace(0.3, 1.7, N_GRID)


def s_grid(i: int) -> np.ndarray:
    half = 2.0 * float(np.max(np.abs(mf.s_centres[i]))) + float(np.max(mf.s_widths[i]))
    return np.linspace(-half, half, N_GRID)


def rule_surface(w_i, i: int) -> np.ndarray:
    """Subcontroller i's output (N) on the grid (rows: s_i, columns: ||x||), eq. (25)."""
    nrm = fuzzy.normalised_memberships(norm_grid, mf.norm_centres, mf.norm_widths)
    ss = fuzzy.normalised_memberships(s_grid(i), mf.s_centres[i], mf.s_widths[i])
    firing = fuzzy.grid_firing_strengths(ss[:, None, :], nrm[None, :, :])
    return np.asarray(fuzzy.defuzzify(jnp.asarray(w_i), firing))


def draw_surface(ax, z, i, title):
    im = ax.pcolormesh(norm_grid, s_grid(i), z, shading="auto", cmap="RdBu_r")
    ax.set(xlabel="||x|| (m)", ylabel=f"s{i + 1} (m/s)", title=title)
    plt.colorbar(im, ax=ax, label="N")


fig, axes = plt.subplots(1, 3, figsize=(16, 3.8))
for i in range(3):
    draw_surface(axes[i], rule_surface(gains.w0[i], i), i, f"w(0): subcontroller {CHANNELS[i]}")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Run the six cases
#
# One compiled `vmap` over the six paper cases, recording every step (the same call as
# notebook 01, so a persistent compilation cache shares it).

# %%
cases = anfc.PAPER_CASES
scenarios = [dataclasses.replace(anfc.paper_scenario(c), change_time=CHANGE_TIME) for c in cases]
runs = anfc.simulate_batch(
    anfc.stack_scenarios(scenarios),
    "anfc",
    gains=gains,
    dt=DT,
    duration=DURATION,
    key=jax.random.PRNGKey(SEED),
    transient=TRANSIENT,
)
traj = {c: plots.member(runs, i) for i, c in enumerate(cases)}
pd.DataFrame(
    {
        c: {
            "RMS pos (mm)": 1e3 * float(t.metrics["rms_position_error"]),
            "RMS force (N)": float(t.metrics["rms_force_error"]),
            "diverged": bool(t.metrics["diverged"]),
        }
        for c, t in traj.items()
    }
).transpose()

# %% [markdown]
# ## How the weights adapt after the change
#
# The paper's Fig. 26: the weights of one subcontroller when the arm masses double. Before the
# change the weights have settled; after it they move to take up the extra gravity and inertia.
# (The working preset has a small sigma-leakage `leak_w` on x1, x2 pulling w back toward w(0).)

# %%
mass = traj["mass"]
fig, axes = plt.subplots(1, 3, figsize=(16, 3.5), sharex=True)
for i, ax in enumerate(axes):
    plots.plot_weights(ax, mass, channel=i)
    ax.axvline(CHANGE_TIME, color="grey", ls="--", lw=0.8)
    ax.set_title(f"mass case: w, subcontroller {CHANNELS[i]}")
axes[0].legend(RULES, fontsize=6, ncol=3)
fig.tight_layout()
plt.show()

k_change = int(round(CHANGE_TIME / DT))
w_mass = mass.extras["w"]  # what the ANFC records: its weights, (T, 3, 9)
drift = pd.DataFrame(
    {
        "before change": np.linalg.norm(w_mass[k_change - 1] - gains.w0, axis=-1),
        "end": np.linalg.norm(w_mass[-1] - gains.w0, axis=-1),
        "moved after change": np.linalg.norm(w_mass[-1] - w_mass[k_change - 1], axis=-1),
    },
    index=CHANNELS,
)
drift.round(3).rename_axis("|w - w(0)| (N)")

# %% [markdown]
# The subcontroller of the detail channel as a rule surface: at the change, at the end, and
# the difference (what the adaptation learnt about the heavier arm).

# %%
i = CHANNEL
z_change = rule_surface(w_mass[k_change - 1, i], i)
z_end = rule_surface(w_mass[-1, i], i)
fig, axes = plt.subplots(1, 3, figsize=(16, 3.8))
draw_surface(axes[0], z_change, i, f"t = {CHANGE_TIME:g} s (change)")
draw_surface(axes[1], z_end, i, f"t = {DURATION:g} s")
draw_surface(axes[2], z_end - z_change, i, "difference")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## The friction subcompensators
#
# theta_i adapts with s_i f_e xi_i (eq. 46): in the paper the compensator learns the friction
# coefficient f_s / f_e as a function of the tip velocity component (only where the tip moves:
# the circle at 0.5 rad/s keeps each component within +-0.5 m/s). Below: theta over time in
# the surface-friction case, and the learnt curve y_i(v) = theta_i . xi_i(v) against the true
# one after the change (eq. 9 with g0, g1, g2 doubled, along one axis).
#
# It does not converge to the true curve here: the subcontrollers' weights w adapt to the
# same load, and with both adapting the split between them is not identifiable (tracking is
# good either way). The working preset's Phi = 1 (the printed 50 runs away, see
# docs/DEVIATIONS.md) also makes theta slow.

# %%
sf = traj["surface_friction"]
fig, axes = plt.subplots(1, 3, figsize=(17, 3.5))
for i in range(2):
    axes[i].plot(sf.t, sf.extras["theta"][:, i, :], lw=0.8)
    axes[i].axvline(CHANGE_TIME, color="grey", ls="--", lw=0.8)
    axes[i].set(xlabel="t (s)", ylabel="theta", title=f"surface friction case: theta_{i + 1}")
axes[0].legend(V_SETS, fontsize=6, ncol=4)

v = np.linspace(-0.8, 0.8, 4 * N_GRID)
xi = np.asarray(fuzzy.normalised_memberships(v, mf.velocity_centres, mf.velocity_widths))
after = scenarios[cases.index("surface_friction")]
surface_after = dataclasses.replace(
    after.surface,
    g0=after.surface.g0 * after.surface_friction_factor,
    g1=after.surface.g1 * after.surface_friction_factor,
    g2=after.surface.g2 * after.surface_friction_factor,
)
true_mu, _ = anfc.surface.stribeck_friction(surface_after, v, np.zeros_like(v), 1.0)
axes[2].plot(v, np.asarray(true_mu), "k", label="true f_s / f_e (after change)")
axes[2].plot(v, xi @ gains.theta0[0], ":", label="theta(0)")
for i in range(2):
    axes[2].plot(v, xi @ sf.extras["theta"][-1, i], "--", label=f"learnt y_{i + 1}")
axes[2].set(xlabel="tip velocity component (m/s)", ylabel="f_s / f_e", title="friction curve")
axes[2].legend(fontsize=7)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Estimated against actual friction and stiffness
#
# The friction estimate f_s_hat against the true surface friction (the paper's Fig. 17), and
# the online stiffness estimate k_hat = f_e / penetration (eq. 10, guarded and low-passed)
# against the true k_e when the surface doubles its stiffness.

# %%
fig, axes = plt.subplots(1, 2, figsize=(14, 3.8))
plots.plot_friction(axes[0], sf)
plots.plot_stiffness(axes[1], traj["stiffness"])
for ax in axes:
    ax.axvline(CHANGE_TIME, color="grey", ls="--", lw=0.8)
fig.tight_layout()
plt.show()

window = sf.t >= TRANSIENT
err = np.sqrt(np.mean((sf.extras["f_s_hat"][window] - sf.f_s[window]) ** 2, axis=0))
print(f"RMS friction estimate error over t >= {TRANSIENT:g} s: {err.round(3)} N (x1, x2)")
st = traj["stiffness"]
print(f"k_hat at the end: {st.extras['k_hat'][-1]:.0f} N/m (true {st.stiffness[-1]:.0f} N/m)")

# %% [markdown]
# ## Lyapunov terms
#
# Eq. (33) is V = 1/2 s^T M_x s + (weight-error terms). The weight errors need the unknown
# optimal weights w*, theta*, so only V_s = 1/2 s^T M_x s is computed (with the true M_x);
# the proof ends at eq. (49), dV/dt = -s^T K s + s^T eps. The paper's Fig. 27 shows dV/dt < 0
# in the mass case; here dV_s/dt (a finite difference of the recorded V_s) and -s^T K s.

# %%
fig, axes = plt.subplots(1, 2, figsize=(14, 3.8))
axes[0].plot(mass.t, mass.extras["V_s"], lw=0.8)
axes[0].set(xlabel="t (s)", ylabel="J", title="V_s = 1/2 s^T M_x s (mass case)", yscale="log")
plots.plot_lyapunov(axes[1], mass)
for ax in axes:
    ax.axvline(CHANGE_TIME, color="grey", ls="--", lw=0.8)
fig.tight_layout()
plt.show()

w = mass.t >= TRANSIENT
v_s, v_dot = mass.extras["V_s"], mass.extras["V_s_dot"]
print(
    f"over t >= {TRANSIENT:g} s: dV_s/dt < 0 at {np.mean(v_dot[w] < 0):.0%} of steps, "
    f"max dV_s/dt = {v_dot[w].max():.2e} W, max V_s = {v_s[w].max():.2e} J"
)
