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
# # 06 - Your own controller, beside the six
#
# A controller here is a value: a gains dataclass, a pair of pure functions `init` and `step`,
# and a `ControllerKind` that names them. Nothing in `anfc_jax` needs editing. This notebook
# writes one (hybrid PD position + PI force through the Jacobian transpose, with nominal
# gravity compensation), runs it on one of the paper's cases, and ranks it against the six
# built-in controllers on the paper cases and a small Monte Carlo sweep with `anfc_jax.compare`
# (the same as `anfc compare`).
#
# The same controller, as an installable package with an entry point, is
# `examples/pd_force/`: once installed, every tool (`anfc sweep`, `tune`, `falsify`,
# `compare`, multi-process sweeps) finds it by name.

# %% tags=["parameters"]
# Parameters. The test suite sets ANFC_NB_SMALL=1 to run this notebook quickly.
import os
from pathlib import Path

SMALL = os.environ.get("ANFC_NB_SMALL", "0") not in ("", "0")
ROOT = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "sweeps").is_dir())
OUT = Path(os.environ.get("ANFC_NB_OUT", ROOT / "runs" / "notebooks")) / "06_your_controller"
CASE = "stiffness"  # the paper case simulated on its own
CASE_DURATION = 1.0 if SMALL else 10.0  # s
CHANGE_TIME = 0.5 if SMALL else 5.0  # s, when the case's change (stiffness x2) comes
CASES = ("nominal", "stiffness") if SMALL else None  # paper cases ranked (None: all six)
PAPER_DURATION = 0.5 if SMALL else 10.0  # s (the changes come at 5 s)
MC_CONFIG = ROOT / "sweeps" / ("smoke.toml" if SMALL else "robustness_100k.toml")
MC_PLANTS = 4 if SMALL else 500
MC_DURATION = 0.3 if SMALL else None  # s (None: the config's 10 s)

# %%
# ruff: noqa: E402 (the imports follow the parameters cell)
import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import anfc_jax as anfc
from anfc_jax.compare import MonteCarloPart, PaperPart, parse_entries, run_compare
from anfc_jax.controllers import (
    Command,
    Controller,
    ControllerKind,
    Measurement,
    Reference,
    StepContext,
    pytree_dataclass,
    register,
)

# %% [markdown]
# ## 1. The gains
#
# A frozen dataclass registered as a JAX pytree: `pytree_dataclass` does both. Every field is a
# leaf, so a batch of gains can be `vmap`ped and `anfc tune` can differentiate through them.
# Units in the docstring: they are what a reader checks first.


# %%
@pytree_dataclass
class MyGains:
    """kp: tangential stiffness (N/m); kd: tangential damping (N s/m); kd_normal: normal
    damping (N s/m); kf: proportional force gain (N/N); ki: integral force gain (1/s);
    integral_limit: clamp of the force integral (N)."""

    kp: jax.Array = 4000.0
    kd: jax.Array = 200.0
    kd_normal: jax.Array = 100.0
    kf: jax.Array = 0.5
    ki: jax.Array = 30.0
    integral_limit: jax.Array = 50.0


# %% [markdown]
# ## 2. `init` and `step`
#
# `init(model, gains)` gets the *nominal* arm (`anfc.ArmParams`: what the controller may know
# of the plant) and returns the state. `step(state, meas, ref, gains, ctx)` gets the measured
# joint angles and rates and the measured normal force (`Measurement`), the desired motion and
# force (`Reference`), and the loop's `StepContext`: the period `ctx.dt`, the nominal arm
# `ctx.model` and the tip position and velocity of the measured angles `ctx.tip` (computed once
# per step by the loop). It returns a `Command` (the joint torques, and by name whatever it
# wants recorded: they land in `Trajectory.extras`) and the new state. Both must be pure JAX:
# the loop jits, scans and `vmap`s them. Before a run the loop evaluates `step` abstractly and
# holds its result to one rule (`anfc_jax.controllers.base`): a `(Command, state)` pair, three
# floating torques (cast to the simulation's dtype), and a state of unchanged structure.
#
# The law: PD on the tip position along the surface (x1, x2), feed-forward plus PI on the force
# along the normal (x3 up: pressing is -x3), mapped to joint torques through J(q)^T, plus the
# nominal gravity torques:
#
# $$\tau = J(q)^T F + G_{nom}(q),\quad F_{1,2} = k_p e_x + k_d \dot e_x,\quad
#   F_3 = -(f_d + k_f e_f + z) - k_{d,n} \dot x_3,\quad \dot z = k_i e_f \ (|z| \le z_{max})$$


# %%
def my_init(model: anfc.ArmParams, gains: MyGains) -> jax.Array:
    return jnp.zeros_like(jnp.asarray(model.l2))  # the force integral z (N)


def my_step(z: jax.Array, meas: Measurement, ref: Reference, gains: MyGains,
            ctx: StepContext) -> tuple[Command, jax.Array]:  # fmt: skip
    model, dt, q = ctx.model, ctx.dt, jnp.stack(meas.q)
    x, v = ctx.tip.x, ctx.tip.xdot  # tip position (m) and velocity (m/s)
    jac = anfc.arm.jacobian(model, q)
    f1 = gains.kp * (ref.x_d[0] - x[0]) + gains.kd * (ref.xd_d[0] - v[0])
    f2 = gains.kp * (ref.x_d[1] - x[1]) + gains.kd * (ref.xd_d[1] - v[1])
    e_f = ref.f_d - meas.f_e  # force error (N)
    z = jnp.clip(z + gains.ki * e_f * dt, -gains.integral_limit, gains.integral_limit)
    f3 = -(ref.f_d + gains.kf * e_f + z) - gains.kd_normal * v[2]
    tau = jac.T @ jnp.stack([f1, f2, f3]) + anfc.arm.gravity(model, q)
    return Command(tau=(tau[0], tau[1], tau[2]), record={"force_integral": z}), z


# %% [markdown]
# ## 3. The controller as a value, registered
#
# `ControllerKind` names the gains class, the presets (the first is the default), the
# `Controller(init, step)` and what the controller assumes (`knows`: it uses the nominal
# link lengths and gravity, so "nominal model"). Its step is not elementwise (it stacks and
# multiplies matrices), so a batch runs it one member at a time through `vmap`, a little slower
# than the built-ins, whose steps are elementwise over the batch (`elementwise=True`).
#
# `register` makes its name usable wherever a controller name is (`parse_entries` below, a
# sweep config in this process). A name is taken once per process: after changing the code,
# restart the kernel (or pick another name). That is deliberate: two different controllers
# never share a name, so they never share a compiled program.

# %%
MY_PD = register(
    ControllerKind(
        name="my_pd",
        gains_cls=MyGains,
        presets={"default": MyGains, "stiff": lambda: MyGains(kp=8000.0, kd=280.0)},
        controller=Controller(init=my_init, step=my_step),
        knows="nominal model",
        summary="notebook 06: hybrid PD position + PI force, J^T with nominal gravity",
    )
)
print(MY_PD, "-", MY_PD.summary)

# %% [markdown]
# ## 4. One paper case
#
# `anfc.simulate` takes the object itself (or its name). The case doubles the surface
# stiffness at `CHANGE_TIME`; `pid_force`, the built-in with the same law and default gains,
# runs beside it: the two curves should lie on each other.

# %%
scenario = dataclasses.replace(anfc.paper_scenario(CASE), change_time=CHANGE_TIME)
mine = anfc.simulate(scenario, MY_PD, duration=CASE_DURATION)
builtin = anfc.simulate(scenario, "pid_force", duration=CASE_DURATION)
for label, r in (("my_pd", mine), ("pid_force", builtin)):
    m = r.metrics
    print(f"{label:10s} rms position error {1e3 * float(m['rms_position_error']):.3f} mm, "
          f"rms force error {float(m['rms_force_error']):.4f} N, "
          f"diverged {bool(m['diverged'])}")  # fmt: skip

fig, (ax_x, ax_f) = plt.subplots(1, 2, figsize=(11, 3.5))
for label, r, style in (("my_pd", mine, "-"), ("pid_force", builtin, "--")):
    err = 1e3 * np.linalg.norm(np.asarray(r.x[:, :2] - r.x_des[:, :2]), axis=1)
    ax_x.plot(r.t, err, style, label=label)
    ax_f.plot(r.t, r.f_e, style, label=label)
ax_f.plot(builtin.t, builtin.f_des, ":", color="k", label="desired")
for ax in (ax_x, ax_f):
    ax.axvline(CHANGE_TIME, color="grey", lw=0.5)
    ax.set_xlabel("t (s)")
    ax.legend()
ax_x.set_ylabel("tangential position error (mm)")
ax_f.set_ylabel("normal force (N)")
fig.suptitle(f"paper case '{CASE}': stiffness x2 at {CHANGE_TIME} s")
plt.show()

# %% [markdown]
# ## 5. Ranked against the six
#
# `run_compare` is `anfc compare` from Python: each controller (here each with its default
# preset) on the paper cases and on the first `MC_PLANTS` plants of a sweep config's space,
# with Wilson 95% intervals on the success rate. It writes `table.md`, `results.json` and
# figures, and stores each (controller, part) as it finishes (`resume=True` continues). The
# worst-case part (`WorstPart`) is left out here to keep the notebook short; `anfc compare
# --controllers my_pkg.module:MY_PD,...` runs all three.

# %%
shutil.rmtree(OUT, ignore_errors=True)
entries = parse_entries(["my_pd", "anfc", "ctm", "pid_force", "ctm_i", "impedance", "slotine_li"])
parts = [
    PaperPart(tuple(CASES or anfc.PAPER_CASES), duration=PAPER_DURATION),
    MonteCarloPart(MC_CONFIG, MC_PLANTS, duration=MC_DURATION),
]
doc = run_compare(entries, parts, OUT)
display(Markdown((OUT / "table.md").read_text()))

# %%
labels = list(doc["controllers"])
success = [doc["monte_carlo"]["controllers"][k]["success"] for k in labels]
rate = np.array([s["rate"] for s in success])
lo, hi = np.array([s["lo"] for s in success]), np.array([s["hi"] for s in success])
order = np.argsort(-rate, kind="stable")
cases = list(doc["paper_cases"][labels[0]])
rms = np.array([[doc["paper_cases"][k][c]["rms_position_error"] for c in cases] for k in labels])

fig, (ax_mc, ax_pc) = plt.subplots(1, 2, figsize=(12, 3.8))
colors = ["C3" if labels[i] == "my_pd" else "C0" for i in order]
ax_mc.bar(range(len(order)), 100 * rate[order], color=colors,
          yerr=100 * np.vstack([rate[order] - lo[order], hi[order] - rate[order]]),
          capsize=3)  # fmt: skip
ax_mc.set_xticks(range(len(order)), [labels[i] for i in order], rotation=30)
ax_mc.set_ylabel(f"Monte Carlo success (%), {MC_PLANTS} plants")
for i, k in enumerate(labels):
    ax_pc.semilogy(cases, 1e3 * rms[i], "o-" if k == "my_pd" else ".--", label=k)
ax_pc.set_ylabel("rms position error (mm)")
ax_pc.legend(fontsize=7, ncol=2)
fig.suptitle("my_pd against the six built-in controllers")
plt.show()

# %%
print(json.dumps(doc["controllers"]["my_pd"], indent=1))
print("results:", OUT)

# %% [markdown]
# ## From here
#
# - As a package: `examples/pd_force/` is this controller with its own `pyproject.toml` and an
#   entry point in the group `anfc_jax.controllers`; `pip install -e examples/pd_force` and
#   `anfc compare --controllers pd_force_example,anfc,...` finds it by name, as do
#   `controller = "pd_force_example"` in sweep, tune and falsify configs.
# - Without installing: the import string `"anfc_pd_force:CONTROLLER"` (with the package on
#   `PYTHONPATH`) works in the same places. A config that names an import string runs that
#   code: treat it like a script. `ANFC_BUILTIN_CONTROLLERS_ONLY=1` refuses import strings and
#   entry points, for configs that come from elsewhere.
# - Tuning: `anfc tune` differentiates through `step` like through the built-ins (a `[params]`
#   table naming `kp`, `ki`, ...); notebook 04 shows how.
