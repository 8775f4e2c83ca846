"""System identification from logs: recovery, intervals, the Jacobian, bad logs, the command.

One batch of synthetic 1 s logs (one closed-loop compile), each with its own noise key, gives
every test its data; one single-log fit and one vmapped fit of all the logs are shared.
"""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest

import anfc_jax as anfc
from anfc_jax import run_dir
from anfc_jax.cli import main
from anfc_jax.identify import fit as idfit
from anfc_jax.identify.logs import check_log, log_from_trajectory, read_log, write_log
from anfc_jax.sensors import SensorModel

N_LOGS = 24
PARAMS = ("stiffness", "damping", "g0", "mass_factor", "force_bias")
START = {"stiffness": 7000.0, "damping": 30.0, "g0": 0.3, "mass_factor": 1.3}
SEG = 100


@pytest.fixture(scope="module")
def logs() -> list:
    sc = anfc.Scenario(noise=0.05, sensors=SensorModel(force_bias=0.3))
    batch = anfc.stack_scenarios([sc] * N_LOGS)
    keys = jax.random.split(jax.random.PRNGKey(7), N_LOGS)
    traj = anfc.simulate_batch(batch, "anfc", dt=1e-3, duration=1.0, key=keys)
    return [log_from_trajectory(traj, sc, 1e-3, name=f"log{i}", member=i) for i in range(N_LOGS)]


@pytest.fixture(scope="module")
def single(logs):
    prob = idfit.build_problem([[logs[0]]], PARAMS, segment_steps=SEG, initial=START)
    fit = idfit.levenberg_marquardt(prob)
    return prob, fit, idfit.uncertainty(prob, fit, 0)


@pytest.fixture(scope="module")
def each(logs):
    return idfit.identify_each(logs, PARAMS, segment_steps=SEG)


def test_recovers_the_truth_within_its_intervals(logs, single):
    _, _, res = single
    truth = logs[0].meta["truth"]
    assert res["trustworthy"] and res["converged"] and not res["warnings"], res["warnings"]
    for name, p in res["parameters"].items():
        assert p["low95"] <= truth[name] <= p["high95"], (name, p, truth[name])
        assert p["low95"] < p["value"] < p["high95"]
    for ch in res["channels"].values():  # residuals at the noise level, white
        assert 0.7 < ch["rms_over_noise"] < 1.3
        assert abs(ch["lag1_autocorrelation"]) < 0.3
    corr = np.array(res["correlation"])
    np.testing.assert_allclose(np.diag(corr), 1.0, rtol=1e-6)
    assert np.all(np.abs(corr) <= 1.0 + 1e-6)


def test_jacobian_against_central_differences(logs, single):
    # in float64: a float32 rollout's rounding (1e-3 noise levels in q) swamps the finite
    # difference of the weakly seen damping
    _, fit, _ = single
    was = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        short = idfit.Log(t=logs[0].t[:301], q=logs[0].q[:301], tau=logs[0].tau[:301],
                          f_e=logs[0].f_e[:301], meta=logs[0].meta, name="short")
        prob = idfit.build_problem([[short]], PARAMS, segment_steps=SEG)
        theta, x0 = fit["theta"], fit["x0"][:, :3]
        _, jt, jx = prob.rj(theta, x0)
        h = 1e-4
        for k in range(theta.shape[1]):
            e = np.zeros_like(theta)
            e[:, k] = h
            fd = (prob.rj(theta + e, x0)[0] - prob.rj(theta - e, x0)[0]) / (2 * h)
            err = np.linalg.norm(fd - jt[..., k]) / np.linalg.norm(jt[..., k])
            assert err < 1e-5, (prob.names[k], err)
        e = np.zeros_like(x0)
        e[:, 0, 5] = h  # segment 0's elbow rate: only segment 0's residuals move
        fd = (prob.rj(theta, x0 + e)[0] - prob.rj(theta, x0 - e)[0]) / (2 * h)
        assert np.linalg.norm(fd[0, 1:]) == 0.0
        err = np.linalg.norm(fd[0, 0] - jx[0, 0, :, 5]) / np.linalg.norm(jx[0, 0, :, 5])
        assert err < 1e-5, err
        # the finite-difference Jacobian the benchmark compares against: the same columns
        central = idfit.build_problem([[short]], PARAMS, segment_steps=SEG, jacobian="central")
        _, jt_c, jx_c = central.rj(theta, x0)
        np.testing.assert_allclose(jt_c, jt, rtol=1e-4, atol=1e-6 * np.abs(jt).max())
        np.testing.assert_allclose(jx_c, jx, rtol=1e-4, atol=1e-6 * np.abs(jx).max())
    finally:
        jax.config.update("jax_enable_x64", was)


def test_coverage_of_the_95_intervals(logs, each):
    hits = {n: 0 for n in PARAMS}
    for log, res in zip(logs, each, strict=True):
        for n, p in res["parameters"].items():
            hits[n] += p["low95"] <= log.meta["truth"][n] <= p["high95"]
    total = sum(hits.values()) / (N_LOGS * len(PARAMS))
    assert total >= 0.8, hits
    assert min(hits.values()) >= 0.6 * N_LOGS, hits


def test_draws_follow_the_fitted_distribution(single):
    _, _, res = single
    d = idfit.draw(res, 4000, seed=1)
    assert set(d) == set(PARAMS) and all(v.shape == (4000,) for v in d.values())
    assert np.all(d["stiffness"] > 0)  # drawn as a logarithm
    z = np.stack([np.log(d[n]) if res["parameters"][n]["parametrisation"] == "log" else d[n]
                  for n in res["names"]], axis=1)  # fmt: skip
    cov = np.array(res["covariance_parametrised"])
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(z.std(axis=0), sd, rtol=0.06)
    inside = np.mean([(res["parameters"][n]["low95"] <= d[n])
                      & (d[n] <= res["parameters"][n]["high95"]) for n in res["names"]], axis=1)
    np.testing.assert_allclose(inside, 0.95, atol=0.02)
    with pytest.raises(ValueError, match=r"^n = 0 is out of range: allowed an integer >= 1"):
        idfit.draw(res, 0)


def test_a_waist_angle_wrapped_at_pi_fits_as_the_unwrapped_one(logs, single):
    # the flat surface and gravity do not see the waist's angle: turned by 3.04 rad and wrapped
    # at +-pi (q1 crosses pi within the log), the log gives the same fit
    log = logs[0]
    q = log.q.copy()
    q[:, 0] = np.angle(np.exp(1j * (q[:, 0] + np.pi - 0.1)))
    assert np.abs(np.diff(q[:, 0])).max() > 6.0  # it does wrap
    turned = idfit.Log(t=log.t, q=q, tau=log.tau, f_e=log.f_e, meta=log.meta, name="turned")
    res = idfit.identify(turned, PARAMS, segment_steps=SEG, initial=START)
    for n, p in single[2]["parameters"].items():
        half = 0.5 * (p["high95"] - p["low95"])
        assert abs(res["parameters"][n]["value"] - p["value"]) < 0.05 * half, n


def test_a_parametric_bootstrap_agrees_with_the_covariance(logs):
    # where the problem is nearly linear (a relative sd under 10%) the bootstrap's spread
    # matches the Gauss-Newton one; 1 s of sliding hardly sees the damping (a relative sd near
    # 40%), and some refits run to its bound: there the bootstrap is the wider
    res = idfit.bootstrap(logs[3], PARAMS, n=N_LOGS, seed=2, segment_steps=SEG)
    for n in PARAMS:
        sd = res["parameters"][n]["sd_parametrised"]
        ratio = res["bootstrap"][n]["sd_parametrised"] / sd
        if n == "damping":
            assert sd > 0.2 and ratio > 1.0, (n, sd, ratio)
        else:
            assert sd < 0.1 and 0.6 < ratio < 1.5, (n, sd, ratio)


def test_a_model_that_cannot_fit_says_so(logs):
    bad = logs[1]
    t = bad.t
    f = bad.f_e + 3.0 * np.sin(2 * np.pi * 7.0 * t)  # an unmodelled 7 Hz force
    bad = idfit.Log(t=t, q=bad.q, tau=bad.tau, f_e=f, meta=bad.meta, name="bad")
    res = idfit.identify(bad, PARAMS, segment_steps=SEG, initial=START)
    assert not res["trustworthy"]
    assert any(w.startswith("f_e: residual RMS") for w in res["warnings"]), res["warnings"]


STRIBECK = ("g0", "g1", "g2", "b1", "b2")


def test_what_the_data_cannot_see_is_named(logs):
    # one second of sliding near one speed does not tell eq. (9)'s five terms apart: the
    # smallest direction is named, and its leading parameter's interval is wide
    res = idfit.identify(logs[0], STRIBECK, segment_steps=SEG)
    assert res["unseen"], res["singular_values_relative"]
    combo = res["unseen"][-1]["combination"]
    lead = re.search(r"log\((\w+)\)", combo).group(1)  # the largest component comes first
    assert lead in STRIBECK, combo
    p = res["parameters"][lead]
    assert p["high95"] / p["low95"] > 3.0, (combo, p)
    assert any(w.startswith("the data hardly see ") for w in res["warnings"])
    assert res["trustworthy"]  # a direction unseen is no misfit: the intervals say it


def test_huber_loss_resists_outliers(logs, single):
    log = logs[0]
    f = log.f_e.copy()
    f[::37] += 40.0  # spikes of 80 noise levels
    spiky = idfit.Log(t=log.t, q=log.q, tau=log.tau, f_e=f, meta=log.meta, name="spiky")
    truth = log.meta["truth"]
    l2 = idfit.identify(spiky, PARAMS, segment_steps=SEG, initial=START)
    hub = idfit.identify(spiky, PARAMS, segment_steps=SEG, initial=START, loss="huber")
    err_l2 = abs(l2["parameters"]["force_bias"]["value"] - truth["force_bias"])
    err_hub = abs(hub["parameters"]["force_bias"]["value"] - truth["force_bias"])
    assert err_hub < 0.25 * err_l2, (err_hub, err_l2)


# ------------------------------------------------------------------------------- bad logs


def _cols(log) -> dict[str, np.ndarray]:
    return {k: np.array(v, np.float64) for k, v in log.columns().items()}


def _bad(cols, meta, match, **kw):
    with pytest.raises(ValueError, match=match):
        check_log(cols, meta, name="L", **kw)


def test_bad_logs_are_refused_with_column_row_and_range(logs):
    log = logs[0]
    meta = log.meta
    c = _cols(log)
    c["q2"][17] = np.nan
    _bad(c, meta, r"^L: column 'q2' row 17 is nan: allowed finite values$")
    c = _cols(log)
    c["q3"] = np.degrees(c["q3"])
    _bad(c, meta, r"^L: column 'q3' row 0 = -\d+\.?\d* is out of range: allowed \[-6\.28319, "
         r"6\.28319\] rad \(degrees\? the log is in radians\)$")
    c = _cols(log)
    c["t"][40] = c["t"][39]
    _bad(c, meta, r"^L: column 't' row 40 = 0\.039 s is not after row 39 = 0\.039 s: allowed "
         r"strictly increasing$")
    c = _cols(log)
    c["t"][500:] += 0.01
    _bad(c, meta, r"^L: column 't' row 500 = 0\.51 s follows row 499 = 0\.499 s, a step of "
         r"0\.011 s \(a gap\?\): allowed 0\.001 s \+- 1%$")
    _bad(_cols(log), {**meta, "sampling_period": 0.002},
         r"^L: column 't' steps by 0\.001 s \(median\) but the sidecar's sampling_period is "
         r"0\.002 s: allowed within 1%$")
    c = _cols(log)
    c["force"] = c.pop("f_e")
    _bad(c, meta, r"^L: column 'force' is unknown: allowed t, q1, q2, q3, tau1, tau2, tau3, "
         r"f_e, qd1")
    c = _cols(log)
    del c["tau2"]
    _bad(c, meta, r"^L: column 'tau2' is missing: required t, q1, q2, q3, tau1, tau2, tau3, f_e$")
    short = {k: v[:30] for k, v in _cols(log).items()}
    _bad(short, meta, r"^L: 30 rows is too short for segments of 100 steps: allowed at least "
         r"segment_steps \+ 1 = 101 rows$", segment_steps=100)
    _bad(_cols(log), {**meta, "units": {**meta["units"], "q": "deg"}},
         r"^L: sidecar units\.q = 'deg': allowed 'rad'$")


def test_parquet_and_csv_round_trip(logs, tmp_path):
    log = logs[2]
    for suffix in (".parquet", ".csv"):
        back = read_log(write_log(tmp_path / f"run{suffix}", log))
        np.testing.assert_array_equal(back.q, log.q)
        np.testing.assert_array_equal(back.f_e, log.f_e)
        assert back.meta == json.loads(json.dumps(log.meta))


# -------------------------------------------------------------------------------- the CLI


def test_cli_identify_writes_report_and_refuses_bad_input(logs, tmp_path, capsys):
    write_log(tmp_path / "run.csv", logs[0])
    cfg = tmp_path / "id.toml"
    cfg.write_text(f'logs = ["run.csv"]\nparams = {json.dumps(list(PARAMS))}\n'
                   f"segment_steps = {SEG}\n[initial]\nstiffness = 7000.0\n")
    out = tmp_path / "out"
    assert main(["identify", str(cfg), "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert set(result["parameters"]) == set(PARAMS)
    assert (out / "report.md").read_text().startswith("# System identification")
    capsys.readouterr()
    assert main(["identify", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (f"anfc identify: error: {out} already holds an identification "
                   "(anfc-run.json, written by anfc identify): pass --overwrite to replace it, "
                   "or choose another --out\n")
    assert main(["identify", str(cfg), "--out", str(out), "--quiet", "--overwrite"]) == 0
    swept = tmp_path / "swept"
    run_dir.claim(swept, "sweep")
    (swept / "chunks").mkdir()  # a run, not just a marker
    assert main(["identify", str(cfg), "--out", str(swept), "--overwrite"]) == 2
    assert capsys.readouterr().err == (
        f"anfc identify: error: {swept} holds a sweep (anfc-run.json, written by anfc sweep); "
        "anfc identify writes its own directory: choose another --out\n")
    bad = _cols(logs[0])
    bad["q1"][3] = 200.0
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table(bad), tmp_path / "deg.parquet")
    (tmp_path / "deg.json").write_text(json.dumps(logs[0].meta))
    rc = main(["identify", str(cfg), "--out", str(tmp_path / "o2"), "--set",
               'logs=["deg.parquet"]'])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert "column 'q1' row 3 = 200 is out of range: allowed [-6.28319, 6.28319] rad" in err
    assert main(["identify", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o4")]) == 2
    err = capsys.readouterr().err
    assert err == f"anfc identify: error: identify config {str(tmp_path / 'none.toml')!r} " \
        "does not exist\n"
    assert main(["identify", str(cfg), "--out", str(tmp_path / "o5"), "--set", "seg=3"]) == 2
    assert capsys.readouterr().err == ("anfc identify: error: seg is unknown: allowed logs, "
                                       "params, segment_steps, smooth_steps, loss, "
                                       "max_iterations, integrator, jacobian, initial, bounds\n")
    rc = main(["identify", str(cfg), "--out", str(tmp_path / "o3"), "--set", "params=['mass']"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("anfc identify: error: params: 'mass' is unknown: allowed "
                                      "stiffness, damping"), err
