"""The rivals pid_force (hybrid PD + PI force) and ctm_i (computed torque + integral).

One recorded `simulate_batch` of the six paper cases (4 s, the change at 2 s) per controller
and gains set, sharing one compiled loop per controller; the float64 gradient check runs in a
subprocess (64-bit JAX is a process-wide switch) started first, beside the float32 rollouts.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc
from anfc_jax.controllers import (
    CTM_I,
    PID_FORCE,
    CtmIGains,
    PidForceGains,
    ctm_i,
    pid_force,
    registry,
    step_once,
)
from anfc_jax.controllers.base import Measurement, Reference
from anfc_jax.gains_io import load_gains, save_gains
from anfc_jax.tune.params import tunable_fields

ROOT = Path(__file__).resolve().parents[1]
DT, DURATION, CHANGE = 1e-3, 4.0, 2.0
RATE = 200.0  # N m/s: binds on the stiffness change
CASES = list(anfc.PAPER_CASES)

GRAD_SCRIPT = r"""
import dataclasses, json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from anfc_jax._pytree import cast_floats
from anfc_jax.scenario import paper_scenario, stack_scenarios
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad

f64 = jnp.float64
keys = jax.random.split(jax.random.PRNGKey(0), 2)
grad = GradSpec(mode="reverse", remat="none", plant_clip=0.0)
out = {}
for path, case, bases in json.loads(sys.argv[1]):
    cfg = load_config(path)
    sc = cast_floats(stack_scenarios([
        paper_scenario("nominal"), dataclasses.replace(paper_scenario(case), change_time=0.15),
    ]), f64)
    sim = SimSpec(controller=cfg["controller"], n_steps=300, transient=0.0, noisy=False)
    kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=grad)
    for label, extra in bases.items():
        base = cast_floats(dataclasses.replace(cfg.start_gains, **extra), f64)
        u = cfg.space.from_gains(base, f64)
        loss, g, _ = batch_value_and_grad(u, base, sc, keys, **kw)
        d = np.random.default_rng(0).normal(size=u.shape)
        d /= np.linalg.norm(d)
        L = lambda v: float(batch_value_and_grad(v, base, sc, keys, **kw)[0])
        steps = [1e-4, 1e-5]
        out[cfg["controller"] + ":" + label] = {
            "loss": float(loss), "grad": np.asarray(g).tolist(),
            "directional": float(np.asarray(g) @ d),
            "fd": [(L(u + h * d) - L(u - h * d)) / (2 * h) for h in steps],
        }
print(json.dumps(out))
"""
# pid_force with the rate limit off (inf, the default) and binding; ctm_i on a plant that keeps
# contact (the literal baseline's mass case bounces, and the contact's damping term jumps)
GRAD_PLAN = [
    ["sweeps/tune_rivals_pid_force.toml", "mass",
     {"off": {}, "limited": {"tau_rate_max": [100.0, 100.0, 100.0]}}],
    ["sweeps/tune_rivals_ctm_i.toml", "surface_friction", {"default": {}}],
]  # fmt: skip


@pytest.fixture(scope="module")
def gradcheck_proc():
    """The float64 gradient check, started before the rollouts so that both run at once."""
    proc = subprocess.Popen(
        [sys.executable, "-c", GRAD_SCRIPT, json.dumps(GRAD_PLAN)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def batch():
    return anfc.stack_scenarios(
        [dataclasses.replace(anfc.paper_scenario(c), change_time=CHANGE) for c in CASES]
    )


def _run(batch, kind, gains):
    return anfc.simulate_batch(batch, kind, gains, dt=DT, duration=DURATION,
                               key=jax.random.PRNGKey(0), transient=1.0)  # fmt: skip


@pytest.fixture(scope="module")
def pid_runs(gradcheck_proc, batch):
    g = PidForceGains()
    return {
        "default": _run(batch, "pid_force", g),
        "p_only": _run(batch, "pid_force", dataclasses.replace(g, Ki=0.0)),
        "limited": _run(batch, "pid_force", dataclasses.replace(g, tau_rate_max=RATE)),
    }


@pytest.fixture(scope="module")
def ctm_runs(gradcheck_proc, batch):
    g = CtmIGains()
    return {
        "default": _run(batch, "ctm_i", g),
        "no_integral": _run(batch, "ctm_i", dataclasses.replace(g, Ki=0.0)),
        "literal": _run(batch, "ctm", anfc.CtmGains()),
    }


def _metric(run, name, case="nominal"):
    return float(np.asarray(run.metrics[name])[CASES.index(case)])


@pytest.mark.parametrize("runs", ["pid_runs", "ctm_runs"])
def test_tracks_the_nominal_plant(runs, request):
    """The thresholds tests/test_paper_claims.py holds the ANFC to, and no case diverges."""
    r = request.getfixturevalue(runs)["default"]
    assert _metric(r, "rms_position_error") < 5e-3
    assert _metric(r, "rms_force_error") < 0.5
    assert not np.any(np.asarray(r.metrics["diverged"]))


def _tangential_error(r, case):
    """Signed error along the circle's tangent (m), desired minus actual, per step."""
    i = CASES.index(case)
    x, xd = np.asarray(r.x)[i], np.asarray(r.x_des)[i]
    phi = np.arctan2(xd[:, 1], xd[:, 0])
    return -np.sin(phi) * (xd[:, 0] - x[:, 0]) + np.cos(phi) * (xd[:, 1] - x[:, 1])


def test_ctm_i_without_integral_is_the_literal_ctm(ctm_runs):
    """Equal up to float32 rounding (XLA fuses the two programs differently: 1-ulp differences
    that the closed loop carries along, at most 8e-4 N m with fusion on and 1.3e-2 N m on a
    53 N m torque with fusion off, 2.5e-4 relative, measured). Except after the mass change:
    there the literal law's tip bounces off the surface, and the step at which the contact
    returns is decided by those same 1-ulp differences (a 2.3 N m, 4% difference was measured
    after it), so that case is compared up to the change."""
    a, b = ctm_runs["no_integral"], ctm_runs["literal"]
    ta, tb = np.asarray(a.tau), np.asarray(b.tau)
    bounce = CASES.index("mass")
    keep = [i for i in range(len(CASES)) if i != bounce]
    until = int(round(CHANGE / DT))
    # 10 mN m floor (the torque's rounding at small values) plus 1e-3 of large torques
    np.testing.assert_allclose(ta[keep], tb[keep], rtol=1e-3, atol=1e-2)
    np.testing.assert_allclose(ta[bounce, :until], tb[bounce, :until], rtol=1e-3, atol=1e-2)
    for name in ("rms_position_error", "rms_force_error"):
        assert_metrics_close(a.metrics[name], b.metrics[name], name, rtol=1e-3)  # 2 programs


def test_ctm_i_removes_the_literal_baselines_bias(ctm_runs):
    """Literal ctm lags the circle by ~4.4 mm on the nominal plant (the surface friction it
    does not model, against a PD); the integral removes that constant lag."""
    t = np.asarray(ctm_runs["default"].t)
    late = t >= 3.0  # the last second: past the ramp-in and the integral's transient
    lit = _tangential_error(ctm_runs["literal"], "nominal")[late]
    fair = _tangential_error(ctm_runs["default"], "nominal")[late]
    assert np.mean(lit) > 3e-3 and np.std(lit) < 0.2 * np.mean(lit)  # a steady lag
    assert abs(np.mean(fair)) < 0.05 * np.mean(lit)
    assert _metric(ctm_runs["default"], "rms_position_error") < 0.25 * _metric(
        ctm_runs["literal"], "rms_position_error"
    )


def test_pid_force_integral_removes_the_gravity_offset(pid_runs):
    """After the mass doubling the nominal gravity compensation misses G_nominal(q): the tip
    presses harder by F = (J^-T G_nominal)_3. P-only (Ki = 0) settles where (1 + Kf) times the
    force error balances it; the integral drives the mean force error to ~0."""
    i, t = CASES.index("mass"), np.asarray(pid_runs["default"].t)
    late = t >= 3.0
    arm = anfc.ArmParams()

    @jax.jit  # one program, not one per eager op
    def jacobian_and_gravity(x):  # x (T, 3) -> J (T, 3, 3), G (T, 3)
        q = anfc.arm.inverse_kinematics(arm, x.T).T
        return anfc.arm.jacobian(arm, q), anfc.arm.gravity(arm, q)

    J, g = map(np.asarray, jacobian_and_gravity(np.asarray(pid_runs["p_only"].x)[i][late]))
    tip = np.linalg.solve(J.transpose(0, 2, 1), g[..., None])[..., 0]  # J^-T G_nominal (N)
    predicted = np.mean(tip[:, 2]) / (1.0 + float(PidForceGains().Kf))
    offset = {k: np.mean(np.asarray(r.f_e)[i][late] - 10.0) for k, r in pid_runs.items()}
    assert predicted > 3.0  # N: a clear offset to remove
    assert abs(offset["p_only"] - predicted) < 0.1 * predicted
    assert abs(offset["default"]) < 0.03 * predicted


def test_torque_rate_limit_holds(pid_runs):
    rate = {k: np.max(np.abs(np.diff(np.asarray(r.tau), axis=1))) / DT for k, r in pid_runs.items()}
    assert rate["default"] > 2 * RATE  # the limit binds somewhere
    assert rate["limited"] <= RATE * (1 + 1e-4) + 1e-2  # float32 rounding of prev +- RATE dt
    assert not np.any(np.asarray(pid_runs["limited"].metrics["diverged"]))
    # the first command is never limited
    np.testing.assert_array_equal(pid_runs["limited"].tau[:, 0], pid_runs["default"].tau[:, 0])


def test_laws_against_the_matrix_forms():
    """One step at rest at the target against `jacobian`/`gravity`/`mass_matrix` (in NumPy)."""
    arm = anfc.ArmParams()
    qd = (0.0, 0.0, 0.0)
    ref = Reference(x_d=(1.0, 0.0), xd_d=(0.0, 0.0), xdd_d=(0.0, 0.0), f_d=10.0)
    g, gi = PidForceGains(), CtmIGains()

    @jax.jit  # one program, not one per eager op
    def steps_and_matrices(x):
        q = anfc.arm.inverse_kinematics(arm, x)
        meas = Measurement(q=tuple(q), qd=qd, f_e=12.0)
        pid = step_once(PID_FORCE.controller, pid_force.init(arm, g), meas, ref, g, DT, arm)
        cti = step_once(CTM_I.controller, ctm_i.init(arm, gi), meas, ref, gi, DT, arm)
        mats = (anfc.arm.jacobian(arm, q), anfc.arm.gravity(arm, q), anfc.arm.mass_matrix(arm, q),
                anfc.arm.joint_friction(arm, qd))  # fmt: skip
        return pid, cti, mats

    (cmd, st), (cmd_i, st_i), mats = steps_and_matrices(np.array([1.0, 0.0, -1e-3]))
    J, G, M, D = map(np.asarray, mats)
    z = float(g.Ki) * (10.0 - 12.0) * DT
    f3 = -(10.0 + float(g.Kf) * (10.0 - 12.0) + z)
    np.testing.assert_allclose(cmd.tau, J.T @ [0.0, 0.0, f3] + G, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(st.z, z, rtol=1e-6, atol=1e-6)
    e3 = -(10.0 - 12.0) / float(gi.k_nominal)
    z3 = float(gi.Ki[2]) * e3 * DT
    a = np.array([0.0, 0.0, float(gi.Kp[2]) * e3 + z3])
    expected = M @ np.linalg.solve(J, a) + G + D - J.T @ [0.0, 0.0, 12.0]
    np.testing.assert_allclose(cmd_i.tau, expected, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(st_i, (0.0, 0.0, z3), rtol=1e-6, atol=1e-6)


def test_gradients_match_central_differences(gradcheck_proc):
    out, err = gradcheck_proc.communicate(timeout=600)
    assert gradcheck_proc.returncode == 0, err[-3000:]
    check = json.loads(out.strip().splitlines()[-1])
    assert set(check) == {"pid_force:off", "pid_force:limited", "ctm_i:default"}
    for name, c in check.items():
        assert np.all(np.isfinite(c["grad"])) and np.isfinite(c["loss"]), name
        assert abs(c["directional"]) > 1e-3 * np.linalg.norm(c["grad"]), name
        best = min(abs(f - c["directional"]) for f in c["fd"]) / abs(c["directional"])
        assert best < 1e-6, (name, c)
    # the rate limit changes the gradient when it binds
    assert not np.allclose(check["pid_force:off"]["grad"], check["pid_force:limited"]["grad"])


@pytest.mark.parametrize(
    "cls, field, value",
    [
        (PidForceGains, "Kp", -1.0),
        (PidForceGains, "Kd", [1.0, 2.0, -3.0]),
        (PidForceGains, "Kf", float("nan")),
        (PidForceGains, "Ki", -0.1),
        (PidForceGains, "integral_limit", -1.0),
        (PidForceGains, "tau_rate_max", 0.0),
        (PidForceGains, "tau_rate_max", float("nan")),
        (PidForceGains, "Kp", [1.0, 2.0, 3.0]),  # 2 channels
        (CtmIGains, "Kp", -1.0),
        (CtmIGains, "Kd", -1.0),
        (CtmIGains, "Ki", [1.0, -1.0, 1.0]),
        (CtmIGains, "integral_limit", float("inf")),
        (CtmIGains, "k_nominal", 0.0),
        (CtmIGains, "dls_threshold", 0.0),
        (CtmIGains, "Ki", [1.0, 2.0]),  # 3 channels
    ],
)
def test_bad_gains_raise_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field}"):
        cls(**{field: value})


def test_numbers_broadcast_and_inf_means_no_limit():
    g = PidForceGains(Kp=100.0, Kd=5.0, tau_rate_max=np.inf)
    assert np.asarray(g.Kp).shape == (2,) and np.asarray(g.Kd).shape == (3,)
    assert np.all(np.isinf(np.asarray(g.tau_rate_max)))
    assert np.asarray(CtmIGains(Ki=7.0, integral_limit=3.0).Ki).tolist() == [7.0] * 3


@pytest.mark.parametrize(
    "gains",
    [
        PidForceGains(Kp=(1000.0, 2000.0), Ki=5.0, tau_rate_max=(50.0, np.inf, 70.0)),
        CtmIGains(Ki=(1.0, 2.0, 3.0), integral_limit=9.0, k_nominal=5e3),
    ],
)
def test_gains_files_round_trip_and_fields_are_tunable(gains, tmp_path):
    save_gains(gains, tmp_path / "g.json")
    back = load_gains(tmp_path / "g.json")
    assert type(back) is type(gains)
    for f in dataclasses.fields(gains):
        np.testing.assert_array_equal(np.asarray(getattr(back, f.name)),
                                      np.asarray(getattr(gains, f.name)))  # fmt: skip
    assert tunable_fields(gains) == tuple(f.name for f in dataclasses.fields(gains))
    kind = registry.get(registry.kind_of(gains))
    assert kind.default_preset == "default" and kind.knows == "nominal model"
