"""The tuning loop and `anfc tune`: outputs, NaN-step skip, resume after a crash.

All runs use sweeps/tune_smoke.toml (6 plants, 0.2 s, 4 steps), so the compiled loss and the
exact-model evaluation are built once and shared with tests/test_tune_loss.py.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.image import imread

from anfc_jax.cli import main
from anfc_jax.controllers import Gains
from anfc_jax.gains_io import load_gains
from anfc_jax.plots import file_subplots
from anfc_jax.scenario import PAPER_CASES
from anfc_jax.tune import evaluate
from anfc_jax.tune.config import load_config
from anfc_jax.tune.evaluate import DEFAULT_THRESHOLD, THRESHOLDS
from anfc_jax.tune.loop import tune
from anfc_jax.tune.loss import batch_value_and_grad

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(SMOKE)


# the axes of the figures the module's `anfc tune` run draws, in order
FIGURE_AXES: list = []


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """`anfc tune sweeps/tune_smoke.toml --out DIR --quiet`, once for the module (the axes its
    figures draw kept in `FIGURE_AXES`)."""
    out = tmp_path_factory.mktemp("tune_cli")

    def keep(*args, **kwargs):
        fig, ax = file_subplots(*args, **kwargs)
        FIGURE_AXES.append(ax)
        return fig, ax

    mp = pytest.MonkeyPatch()
    mp.setattr(evaluate, "file_subplots", keep)
    try:
        rc = main(["--no-cache", "tune", str(SMOKE), "--out", str(out), "--quiet"])
    finally:
        mp.undo()
    return rc, out


def test_cli_writes_gains_tables_and_figures(cli_run, cfg):
    rc, out = cli_run
    assert rc == 0
    tuned = load_gains(out / "tuned_gains.json")
    assert isinstance(tuned, Gains)
    # the written gains are the best validated parameters the loop ended with
    with np.load(out / "checkpoint.npz") as z:
        best = cfg.space.to_gains(jnp.asarray(z["u"]), cfg.start_gains)
    np.testing.assert_allclose(tuned.Lambda, best.Lambda, rtol=1e-6)
    with open(out / "history.csv") as f:
        hist = list(csv.DictReader(f))
    assert len(hist) == cfg.stages[0].steps
    assert all(np.isfinite(float(r["loss"])) for r in hist)
    assert hist[0]["K[0]"] != hist[-1]["K[0]"]  # the optimiser moved the gains
    # the figures draw the history: the loss curve its losses, a gains panel each gain's path
    loss_ax, gains_axes = FIGURE_AXES[-2], FIGURE_AXES[-1]
    steps, losses = loss_ax.lines[0].get_data()
    np.testing.assert_array_equal(steps, [int(r["step"]) for r in hist])
    np.testing.assert_allclose(losses, [float(r["loss"]) for r in hist], rtol=1e-6)
    (k_ax,) = [ax for ax in gains_axes.flat if ax.get_title() == "K"]
    for j, line in enumerate(k_ax.lines):
        np.testing.assert_allclose(line.get_ydata(), [float(r[f"K[{j}]"]) for r in hist],
                                   rtol=1e-6, err_msg=f"K[{j}]")  # fmt: skip
    for png, ax in (("loss_curve.png", loss_ax), ("gains_history.png", k_ax)):
        w, h = ax.figure.get_size_inches() * 120  # saved at 120 dpi: the PNG is that figure
        assert imread(out / png).shape[:2] == (round(h), round(w)), png
    with open(out / "evaluation.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["gains"] for r in rows} == {"paper", "tuned", "working"}
    assert {r["plants"] for r in rows} == {"heldout", "paper_cases"}
    md = (out / "evaluation.md").read_text()
    for r in rows:  # evaluation.md tabulates the same rows
        assert f"| {r['gains']} | {r['plants']} | {r['n']} |" in md, r
    with open(out / "paper_cases.csv") as f:
        paper = list(csv.DictReader(f))
    assert {(r["gains"], r["case"]) for r in paper} == {
        (g, c) for g in ("paper", "tuned", "working") for c in PAPER_CASES
    }
    for r in paper:  # the paper-case thresholds, applied here by hand
        pos, force = THRESHOLDS.get(r["case"], DEFAULT_THRESHOLD)
        met = r["diverged"] == "False" and float(r["rms_position_error_m"]) < pos
        met = met and float(r["rms_force_error_N"]) < force
        assert r["meets_threshold"] == str(met), r
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config_hash"] == cfg.hash


def test_resume_after_crash_matches_uninterrupted_run(cli_run, cfg, tmp_path):
    """Crash in step 4 (last checkpoint: step 2), resume: the same result as one clean run."""
    _, ref_dir = cli_run
    calls = {"n": 0}

    def crashing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("simulated crash")
        return batch_value_and_grad(*args, **kwargs)

    with pytest.raises(RuntimeError, match="simulated crash"):
        tune(cfg, tmp_path, quiet=True, value_and_grad=crashing)
    meta = json.loads(str(np.load(tmp_path / "checkpoint.npz")["meta"]))
    assert meta["step"] == 2
    resumed = tune(cfg, tmp_path, resume=True, quiet=True)
    assert resumed.step == cfg.stages[0].steps
    with np.load(ref_dir / "checkpoint.npz") as ref:
        np.testing.assert_array_equal(resumed.u, ref["u"])
        ref_hist = json.loads(str(ref["meta"]))["history"]
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in ref_hist]
    assert [r["values"] for r in resumed.history] == [r["values"] for r in ref_hist]


def test_resume_with_another_config_is_refused(cli_run):
    _, out = cli_run
    other = load_config(SMOKE, ["optimizer.learning_rate=0.2"])
    with pytest.raises(ValueError, match="different config"):
        tune(other, out, resume=True, quiet=True)


def test_nan_step_is_skipped_and_reported(cfg, tmp_path):
    """A NaN gradient at step 2 is not applied: the parameters stay and the row says so."""
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        loss, g, info = batch_value_and_grad(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            g = jnp.full_like(g, jnp.nan)
        return loss, g, info

    state = tune(cfg, tmp_path, quiet=True, value_and_grad=poisoned)
    skipped = [r["skipped"] for r in state.history]
    assert skipped == [0, 1, 0, 0]
    values = [r["values"] for r in state.history]
    assert values[1] == values[0] and values[2] != values[1]
    assert np.all(np.isfinite(state.u))
