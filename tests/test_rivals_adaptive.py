"""The impedance and Slotine-Li rivals: tracking, force loop, regressor, Lyapunov, gradients.

One module-scoped `simulate_batch` of the six paper cases per controller (4 s, the change moved
to 2 s, metrics from 1 s); a free-motion scan of the Slotine-Li law on the bare arm; one
float64 subprocess for the regressor identity and the gradient checks.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import arm
from anfc_jax.controllers import ImpedanceGains, SlotineLiGains, registry, regressor
from anfc_jax.controllers.slotine_li import adaptive_law
from anfc_jax.gains_io import gains_from_dict, gains_to_dict
from anfc_jax.scenario import PAPER_CASES, paper_scenario, stack_scenarios
from anfc_jax.sim import simulate_batch
from anfc_jax.tune.params import tunable_fields

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"
DT, DURATION, CHANGE = 1e-3, 4.0, 2.0
CASES = stack_scenarios(
    [dataclasses.replace(paper_scenario(c), change_time=CHANGE) for c in PAPER_CASES]
)


def _run(name: str, gains) -> dict:  # noqa: ANN001
    tr = simulate_batch(CASES, name, gains, dt=DT, duration=DURATION,
                        key=jax.random.PRNGKey(0), transient=1.0)  # fmt: skip
    return {"metrics": {k: np.asarray(v) for k, v in tr.metrics.items()}, "f_e": np.asarray(tr.f_e)}


@pytest.fixture(scope="module")
def impedance_runs() -> dict:
    """The default gains and pure impedance (k_i = 0): the same compiled rollout."""
    kind = registry.get("impedance")
    return {p: _run("impedance", kind.preset(p)) for p in ("default", "pure_impedance")}


@pytest.fixture(scope="module")
def slotine_run() -> dict:
    return _run("slotine_li", SlotineLiGains())


def _tail_force(run: dict, case: str, seconds: float = 0.5) -> float:
    """Mean force (N) over the last `seconds` of a case."""
    n = int(round(seconds / DT))
    return float(np.mean(run["f_e"][PAPER_CASES.index(case), -n:]))


@pytest.mark.parametrize("controller", ["impedance", "slotine_li"])
def test_tracks_the_nominal_plant(controller, impedance_runs, slotine_run):
    run = impedance_runs["default"] if controller == "impedance" else slotine_run
    m = run["metrics"]
    i = PAPER_CASES.index("nominal")
    assert m["rms_position_error"][i] < 5e-3, m["rms_position_error"]
    assert m["rms_force_error"][i] < 0.5, m["rms_force_error"]
    assert not np.any(m["diverged"]), m["diverged"]  # and none of the six cases diverges


def test_impedance_force_loop_removes_the_stiffness_offset(impedance_runs):
    g = ImpedanceGains()
    k_nom, K3, f_d = float(g.k_nominal), float(g.K[2]), 10.0
    # with the loop: f_e -> f_d on the nominal surface and after the stiffness doubles
    for case in ("nominal", "stiffness"):
        assert abs(_tail_force(impedance_runs["default"], case) - f_d) < 0.05, case
    # without it (a fixed reference): exact on the nominal surface, and on k_e = 2 k_nominal
    # the static balance K3 (x3 - x3_r) = f_e = k_e (-x3) of the module docstring
    pure = impedance_runs["pure_impedance"]
    assert abs(_tail_force(pure, "nominal") - f_d) < 0.05
    k_e = 2.0 * k_nom
    offset = f_d * (K3 / k_nom + 1.0) / (1.0 + K3 / k_e)  # 12 N for the defaults
    assert offset - f_d > 1.0
    assert abs(_tail_force(pure, "stiffness") - offset) < 0.1


def test_slotine_li_removes_the_force_error_after_the_mass_change(slotine_run):
    for case in ("nominal", "mass", "stiffness"):
        assert abs(_tail_force(slotine_run, case) - 10.0) < 0.1, case


# ---------------------------------------------------------------- Slotine-Li in free motion

NOMINAL = arm.ArmParams()
TRUE = arm.ArmParams(m1=3.0, m2=1.5, m3=1.5, joint_viscous=(3.0, 3.0, 3.0),
                   joint_coulomb=(1.5, 1.5, 1.5))  # fmt: skip
KD, LAM, DT_FREE, N_FREE = (20.0, 20.0, 2.0), 5.0, 2e-4, 5000


@jax.jit
def _free_motion(gains: SlotineLiGains, sign: jax.Array) -> tuple[jax.Array, jax.Array]:
    """V and s^T K_D s along a joint-space tracking run of the bare arm (no contact), the true
    arm heavier and more frictional than the nominal a_hat(0); `sign` = -1 flips the law."""
    a_true = regressor.parameters(TRUE)
    leaves = [sign * x if x is gains.Gamma else x for x in jax.tree_util.tree_leaves(gains)]
    law = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(gains), leaves)  # unchecked
    q0 = arm.inverse_kinematics(NOMINAL, jnp.array([0.8, 0.0, 0.3]))
    amp, w = jnp.array([0.5, 0.3, 0.4]), 2.0

    def step(carry, i):
        q, qd, a_hat = carry
        t = i * DT_FREE
        qdes, qd_des = q0 + amp * jnp.sin(w * t), amp * w * jnp.cos(w * t)
        qdd_des = -amp * w**2 * jnp.sin(w * t)
        k = arm.kinematics(TRUE, *q)
        qr_d = tuple(qd_des[j] - LAM * (q[j] - qdes[j]) for j in range(3))
        qr_dd = tuple(qdd_des[j] - LAM * (qd[j] - qd_des[j]) for j in range(3))
        tau_m, s, a_new = adaptive_law(k, qd, qr_d, qr_dd, a_hat, law, DT_FREE, NOMINAL)
        tau = tuple(tau_m[j] - KD[j] * s[j] for j in range(3))
        m = arm.mass_entries(TRUE, k)
        V = 0.5 * (m.m11 * s[0] ** 2 + m.m22 * s[1] ** 2 + 2 * m.m23 * s[1] * s[2]
                   + m.m33 * s[2] ** 2)  # fmt: skip
        V = V + 0.5 * sum((a_hat[j] - a_true[j]) ** 2 / gains.Gamma[j] for j in range(12))
        sks = sum(KD[j] * s[j] ** 2 for j in range(3))
        qdd = arm.joint_accelerations(TRUE, k, qd, tau, (0.0, 0.0, 0.0))
        qd_n = tuple(qd[j] + DT_FREE * qdd[j] for j in range(3))
        q_n = tuple(q[j] + DT_FREE * qd_n[j] for j in range(3))
        return (q_n, qd_n, a_new), (V, sks)

    z = jnp.zeros(())
    carry0 = ((q0[0], q0[1], q0[2]), (z, z, z), regressor.parameters(NOMINAL))
    return jax.lax.scan(step, carry0, jnp.arange(N_FREE))[1]


def test_slotine_li_lyapunov_function_decreases_in_free_motion():
    gains = SlotineLiGains()  # the default box [0.1, 5] x nominal holds the true parameters
    a_true, a_box = (
        np.asarray(regressor.parameters(TRUE)),
        np.asarray(regressor.parameters(NOMINAL)),
    )
    assert np.all((a_true > 0.1 * a_box) & (a_true < 5.0 * a_box))
    V, sks = (np.asarray(a) for a in _free_motion(gains, jnp.asarray(1.0)))
    dV = np.diff(V)
    # V' = -s^T K_D s <= 0: every step's change is negative, and matches -dt s^T K_D s
    # to the first-order discretisation error (measured 3% at dt = 0.2 ms)
    assert dV.max() <= 0.0, dV.max()
    assert np.max(np.abs(dV + DT_FREE * sks[:-1])) < 0.1 * np.max(DT_FREE * sks)
    assert V[-1] < 0.2 * V[0]
    # the wrong sign of the adaptation makes V grow (so the check above can fail)
    V_bad = np.asarray(_free_motion(gains, jnp.asarray(-1.0))[0])
    assert V_bad[0] == pytest.approx(V[0])
    assert V_bad.max() > 1.3 * V_bad[0] and np.diff(V_bad).max() > 0.0


# ------------------------------------------------------- float64: regressor and gradients

SCRIPT = r"""
import dataclasses, json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from anfc_jax import arm as A
from anfc_jax.controllers import regressor as R
from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import registry
from anfc_jax.scenario import paper_scenario, stack_scenarios
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad

out = {}
# Y a(params) against M u + C v + G + D, C the autodiff Christoffel matrix of arm.mass_matrix
rng = np.random.default_rng(0)
worst = 0.0
for _ in range(10):
    p = A.ArmParams(l1=rng.uniform(0.2, 1), l2=rng.uniform(0.5, 1), l3=rng.uniform(0.2, 0.5),
                    m1=rng.uniform(1, 3), m2=rng.uniform(0.5, 2), m3=rng.uniform(0.5, 2),
                    waist_inertia=rng.uniform(0, 0.3), g=rng.uniform(9, 10),
                    joint_viscous=rng.uniform(0, 3, 3), joint_coulomb=rng.uniform(0, 2, 3),
                    coulomb_width=rng.uniform(0.01, 0.1))
    q, qd, v, u = (rng.normal(size=3) for _ in range(4))
    cols = R.regressor(A.kinematics(p, *q), tuple(qd), tuple(v), tuple(u), p.coulomb_width)
    y = np.asarray(R.apply(cols, R.parameters(p)))
    ref = np.asarray(A.mass_matrix(p, q) @ u + A.coriolis_matrix(p, q, qd) @ v
                     + A.gravity(p, q) + A.joint_friction(p, qd))
    worst = max(worst, float(np.max(np.abs(y - ref)) / (1.0 + np.max(np.abs(ref)))))
    # and at v = qd the regressor's C v is the arm's own coriolis_vector
    cols = R.regressor(A.kinematics(p, *q), tuple(qd), tuple(qd), (0., 0., 0.), p.coulomb_width)
    y0 = np.asarray(R.apply(cols, R.parameters(p)))
    k = A.kinematics(p, *q)
    ref0 = sum(np.asarray(f) for f in (A.coriolis_vector(p, k, *qd), A.gravity_terms(p, k),
                                        A.joint_friction_terms(p, *qd)))
    worst = max(worst, float(np.max(np.abs(y0 - ref0)) / (1.0 + np.max(np.abs(ref0)))))
out["regressor"] = worst

f64 = jnp.float64
sc = cast_floats(stack_scenarios([
    paper_scenario("nominal"), dataclasses.replace(paper_scenario("mass"), change_time=0.15),
]), f64)
keys = jax.random.split(jax.random.PRNGKey(0), 2)
rev = GradSpec(mode="reverse", remat="none", plant_clip=0.0)  # the values of "segment"
for name in sys.argv[1:]:
    cfg = load_config(f"sweeps/tune_rivals_{name}.toml")
    gains = cast_floats(registry.get(name).default_gains(), f64)
    sim = SimSpec(controller=name, n_steps=200, transient=0.0, noisy=False)
    kw = dict(space=cfg.space, loss=cfg.loss, sim=sim)
    u = cfg.space.from_gains(gains, f64)
    loss, g, _ = batch_value_and_grad(u, gains, sc, keys, grad=rev, **kw)
    L = lambda w: float(batch_value_and_grad(w, gains, sc, keys, grad=rev, **kw)[0])
    d = rng.normal(size=u.shape)
    d /= np.linalg.norm(d)
    fd = {h: (L(u + h * d) - L(u - h * d)) / (2 * h) for h in (1e-5, 1e-6)}
    out[name] = {"loss": float(loss), "directional": float(np.dot(np.asarray(g), d)),
                 "fd": list(fd.values()), "finite": bool(np.all(np.isfinite(np.asarray(g)))),
                 "grad_norm": float(np.linalg.norm(np.asarray(g)))}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def float64_checks() -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, "impedance", "slotine_li"],
        capture_output=True, text=True, timeout=600, cwd=SWEEPS.parent,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_regressor_reproduces_the_arm_dynamics(float64_checks):
    assert float64_checks["regressor"] < 1e-12


@pytest.mark.parametrize("controller", ["impedance", "slotine_li"])
def test_gradients_match_central_differences(controller, float64_checks):
    c = float64_checks[controller]
    assert c["finite"] and c["grad_norm"] > 0.0 and c["loss"] > 0.0
    best = min(abs(f - c["directional"]) for f in c["fd"])
    assert best <= 1e-5 * max(abs(c["directional"]), 1e-3 * c["grad_norm"]), c


# ------------------------------------------------------------------- gains and registry


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (ImpedanceGains, "K", (5000.0, -1.0, 5000.0)),
        (ImpedanceGains, "B", (1.0, 1.0, np.nan)),
        (ImpedanceGains, "k_i", -1e-3),
        (ImpedanceGains, "depth_max", 1.0),
        (ImpedanceGains, "k_nominal", 0.0),
        (SlotineLiGains, "Lambda", (20.0, 0.0, 20.0)),
        (SlotineLiGains, "K", (1.0, 1.0, -1.0)),
        (SlotineLiGains, "Gamma", (1.0,) * 11 + (-1.0,)),
        (SlotineLiGains, "box_lo", 2.0),
        (SlotineLiGains, "box_hi", 0.5),
        (SlotineLiGains, "i_max", -1.0),
    ],
)
def test_bad_gains_raise_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} = .* out of range"):
        cls(**{field: value})


def test_wrong_lengths_raise():
    with pytest.raises(ValueError, match=r"ImpedanceGains\.K must have 3"):
        ImpedanceGains(K=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"SlotineLiGains\.Gamma must have 12"):
        SlotineLiGains(Gamma=(1.0,) * 3)


@pytest.mark.parametrize("name", ["impedance", "slotine_li"])
def test_gains_round_trip_and_tunable_fields(name):
    kind = registry.get(name)
    for preset in kind.presets:
        g = kind.preset(preset)
        d = json.loads(json.dumps(gains_to_dict(g)))
        assert d["controller"] == name
        back = gains_from_dict(d)
        assert type(back) is kind.gains_cls
        for f in dataclasses.fields(g):
            np.testing.assert_array_equal(np.asarray(getattr(back, f.name)),
                                          np.asarray(getattr(g, f.name)))  # fmt: skip
    fields = {f.name for f in dataclasses.fields(kind.gains_cls)}
    assert set(tunable_fields(kind.default_gains())) == fields
    assert kind.default_preset == "default"
    assert kind.knows == ("nominal model" if name == "impedance" else "model structure")
