"""Worst-case search: a planted failure found by every method, objective gradients against
central differences, resume equals an uninterrupted run, the margin, and config validation.

Everything runs on one small problem (0.2 s horizon, tile 8), so the forward and the
value-and-grad programs compile once for the whole module and every search reuses them.
"""

from __future__ import annotations

import copy
import json
import tomllib

import jax
import numpy as np
import pytest

from anfc_jax.falsify import (
    METHODS,
    NOT_A_PROOF,
    find_worst,
    load_config,
    make_evaluator,
    robustness_margin,
)
from anfc_jax.sweep.store import read_table

# The planted failure: over the first 0.2 s the working ANFC's force error grows with the arm's
# mass and the surface's stiffness (overshoot when the step change lands at t = 0.05-0.1 s);
# RMS force error > 5 N in roughly the upper sixth of the box (heavy arm on a stiff surface) and
# at the light-arm, soft-surface corner (the sweep's known failure region). Elsewhere it passes.
CONFIG_TOML = """
name = "planted"
controller = "anfc"
gains = "working"
duration = 0.2
transient = 0.05
tile = 8

[success]
rms_force_error = 5.0

[space]
mass_factor = { dist = "uniform", low = 0.5, high = 3.0 }
"surface.stiffness" = { dist = "loguniform", low = 2000.0, high = 20000.0 }
change_time = { dist = "uniform", low = 0.05, high = 0.1 }

[falsify]
methods = ["random", "sobol", "cmaes", "gradient", "hybrid"]
budget = 40
trials = 2
batch_trials = 1
screen = 8
starts = 2
popsize = 8
grad_cost = 4.0
learning_rate = 0.1
nominal = { mass_factor = 1.0, "surface.stiffness" = 10000.0, change_time = 0.05 }

[margin]
method = "sobol"
budget = 24
alpha_max = 1.0
iterations = 2
"""
CONFIG = tomllib.loads(CONFIG_TOML)


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def search(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("falsify") / "run"
    summary = find_worst(cfg, out)
    return out, summary


def test_planted_failure_found_by_every_method(search):
    out, summary = search
    for m in METHODS:
        s = summary["methods"][m]
        assert s["falsification_rate"] == 1.0, m
        assert s["worst_value"] < 0, m
        assert s["n_simulations"] <= 2 * CONFIG["falsify"]["budget"], m
        assert s["median_sims_to_falsify"] <= CONFIG["falsify"]["budget"], m
        # the witness, re-simulated with its time series, violates the spec as the search said
        assert s["resim_objective"] == pytest.approx(s["worst_value"], abs=1e-4), m
        assert (out / "worst" / f"{m}.npz").is_file() and (out / "worst" / f"{m}.png").is_file()
    for f in ("summary.json", "report.md", "best_vs_simulations.png", "manifest.json"):
        assert (out / f).is_file(), f
    t = read_table(out / "evaluations.parquet")
    # every evaluated plant is logged with its point, values, noise key and objective
    for col in ("method", "trial", "index", "sims", "u.mass_factor", "mass_factor", "key0",
                "key1", "rms_force_error", "n_rms_force_error", "objective"):  # fmt: skip
        assert col in t, col
    bad = t["falsified"]
    assert np.all(t["rms_force_error"][bad] > 5.0 - 1e-6)
    assert np.all(t["rms_force_error"][~bad] < 5.0 + 1e-6)
    # the gradient method kept the black-box change time at its screen value along each chain
    g = (t["method"] == "gradient") & (t["phase"] == "gradient")
    assert g.any()
    for tr in (0, 1):
        ct = t["u.change_time"][g & (t["trial"] == tr)]
        assert len(np.unique(ct)) <= CONFIG["falsify"]["starts"]


def test_resumed_run_equals_uninterrupted(cfg, search, tmp_path, capsys):
    out, _ = search
    seen = []

    def crash(method, group):
        seen.append((method, group))
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        find_worst(cfg, tmp_path / "r", witnesses=False, on_group=crash)
    with pytest.raises(ValueError, match="--resume"):
        find_worst(cfg, tmp_path / "r", witnesses=False)
    # the first group's file torn from outside (truncated): resuming runs that group again
    torn = tmp_path / "r" / "groups" / f"{seen[0][0]}-{seen[0][1]:04d}.parquet"
    torn.write_bytes(torn.read_bytes()[:100])
    capsys.readouterr()
    redone = []
    find_worst(cfg, tmp_path / "r", resume=True, witnesses=False,
               on_group=lambda m, g: redone.append((m, g)))  # fmt: skip
    assert set(redone) & set(seen) == {seen[0]}, "a finished group was repeated"
    warned = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warned) == 1, warned
    assert warned[0].startswith(f"anfc falsify: warning: {torn} cannot be read (")
    assert warned[0].endswith(f"running group {seen[0][1]} of {seen[0][0]} again"), warned
    a = read_table(out / "evaluations.parquet")
    b = read_table(tmp_path / "r" / "evaluations.parquet")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    other = copy.deepcopy(CONFIG)
    other["falsify"]["budget"] = 30
    with pytest.raises(ValueError, match="different config"):
        find_worst(other, tmp_path / "r", resume=True, witnesses=False)


def test_gradient_matches_central_differences(cfg):
    """rho is smooth in mass and stiffness where one component is active and nothing diverges;
    the change time (black box) is excluded."""
    ev = make_evaluator(cfg)
    u0 = np.array([[0.6, 0.7, 0.5], [0.3, 0.5, 0.5]])
    rho, g, m = ev.value_and_grad(u0)
    assert not np.any(m["diverged"])
    h = 2e-3
    pts = []
    for x in u0:
        for j in range(2):
            e = np.zeros(3)
            e[j] = h
            pts += [x + e, x - e]
    r, _ = ev.forward(np.array(pts))
    fd = ((r[0::2] - r[1::2]) / (2 * h)).reshape(2, 2)
    np.testing.assert_allclose(g[:, :2], fd, rtol=0.03, atol=2e-3)
    assert np.all(np.abs(g[:, :2]) > 1e-2)  # a real signal, not two zeros agreeing
    np.testing.assert_allclose(rho, ev.forward(u0)[0], atol=1e-5)


def test_margin_bisects_and_says_it_is_not_a_proof(cfg):
    res = robustness_margin(cfg)
    assert res["note"] == NOT_A_PROOF
    assert res["alpha_fail"] is not None
    assert 0.0 <= res["alpha_margin"] < res["alpha_fail"] <= 1.0
    assert res["witness"]["objective"] < 0
    alphas = [h["alpha"] for h in res["history"]]
    assert alphas[:2] == [0.0, 1.0] and len(alphas) == 2 + CONFIG["margin"]["iterations"]


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"falsify": {"method": "random"}}, "falsify.method"),
        ({"falsify": {"methods": ["annealing"]}}, "falsify.methods"),
        ({"falsify": {"budget": 0}}, "falsify.budget"),
        ({"falsify": {"trials": 1.5}}, "falsify.trials"),
        ({"falsify": {"objective": "worst"}}, "falsify.objective"),
        ({"falsify": {"starts": 100}}, "falsify.starts"),
        ({"falsify": {"nominal": {"noise": 0.1}}}, "falsify.nominal.noise"),
        ({"margin": {"alpha_max": -1.0}}, "margin.alpha_max"),
        ({"margin": {"steps": 3}}, "margin.steps"),
        ({"controller": "pid"}, "controller"),
        ({"gains": "bogus_preset"}, "gains"),
        ({"dt": 0.5}, "dt"),
        ({"horizon": 3.0}, "horizon"),
        ({"success": {"rms_torque": 1.0}}, "success.rms_torque"),
        ({"space": {"case": {"dist": "choice", "values": ["mass"]}}}, "space['case']"),
        ({"space": {"mass_factor": {"dist": "uniform", "low": 0.5}}}, "space['mass_factor']"),
    ],
)
def test_bad_configs_name_the_key(change, key):
    raw = copy.deepcopy(CONFIG)
    for k, v in change.items():
        if isinstance(v, dict) and isinstance(raw.get(k), dict) and k != "space":
            raw[k].update(v)
        else:
            raw[k] = v
    with pytest.raises(ValueError) as e:
        load_config(raw)
    assert key in str(e.value)


def test_margin_refuses_a_nominal_outside_the_box():
    raw = copy.deepcopy(CONFIG)
    raw["falsify"]["nominal"]["change_time"] = 5.0
    with pytest.raises(ValueError, match=r"falsify\.nominal\.change_time"):
        robustness_margin(raw)


def test_cli_user_error_is_one_line(tmp_path, capsys):
    from anfc_jax.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('controller = "anfc"\n[falsify]\nbudget = -3\n')
    assert main(["--no-cache", "falsify", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "falsify.budget" in err[0]


def test_cli_runs_a_search(search, tmp_path, capsys):
    """The CLI on the module's problem (compiled programs reused): one trial per method."""
    from anfc_jax.cli import main

    path = tmp_path / "planted.toml"
    path.write_text(CONFIG_TOML)
    out = tmp_path / "o"
    args = ["--no-cache", "falsify", str(path), "--out", str(out), "--set", "falsify.trials=1"]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]) == set(METHODS)
    assert all(s["trials"] == 1 for s in summary["methods"].values())
    printed = capsys.readouterr().out
    assert "falsified" in printed and str(out / "report.md") in printed


def test_two_process_distributed_search_gives_the_same_rows(tmp_path):
    """Two `anfc falsify` processes on localhost (jax.distributed): process p runs the groups
    g with g % 2 == p and process 0 merges; every evaluation equals a one-process run's."""
    import os
    import socket
    import subprocess
    import sys

    path = tmp_path / "planted.toml"
    path.write_text(CONFIG_TOML)
    sets = ['falsify.methods=["random", "sobol"]', "falsify.budget=16"]
    find_worst(path, tmp_path / "one", overrides=sets, witnesses=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        addr = f"127.0.0.1:{s.getsockname()[1]}"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    out = tmp_path / "two"
    # each process with as many host devices as this one: the same program, so bitwise rows
    n_dev = str(jax.local_device_count())
    cmd = [sys.executable, "-m", "anfc_jax.cli", "--no-cache", "--host-devices", n_dev,
           "falsify", str(path), "--out", str(out), "--quiet",
           *(a for s in sets for a in ("--set", s)), "--coordinator", addr,
           "--num-processes", "2", "--process-id"]  # fmt: skip
    procs = [
        subprocess.Popen(
            [*cmd, str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for i in (1, 0)
    ]
    logs = [p.communicate(timeout=300)[0] for p in procs]
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log
    assert json.loads((out / "summary.json").read_text())["processes"] == 2
    assert sorted(x.name for x in (out / "groups").iterdir()) == [
        "random-0000.parquet", "random-0001.parquet", "sobol-0000.parquet", "sobol-0001.parquet"
    ]  # fmt: skip
    a = read_table(tmp_path / "one" / "evaluations.parquet")
    b = read_table(out / "evaluations.parquet")
    assert a.keys() == b.keys() and len(a["index"]) > 0
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
