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

from anfc_jax.cli import main
from anfc_jax.controllers import Gains
from anfc_jax.gains_io import load_gains
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loop import tune
from anfc_jax.tune.loss import batch_value_and_grad

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(SMOKE)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """`anfc tune sweeps/tune_smoke.toml --out DIR --quiet`, once for the module."""
    out = tmp_path_factory.mktemp("tune_cli")
    rc = main(["--no-cache", "tune", str(SMOKE), "--out", str(out), "--quiet"])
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
    for name in (
        "evaluation.csv",
        "evaluation.md",
        "paper_cases.csv",
        "loss_curve.png",
        "gains_history.png",
        "manifest.json",
        "checkpoint.npz",
    ):
        assert (out / name).stat().st_size > 0, name
    with open(out / "history.csv") as f:
        hist = list(csv.DictReader(f))
    assert len(hist) == cfg.stages[0].steps
    assert all(np.isfinite(float(r["loss"])) for r in hist)
    assert hist[0]["K[0]"] != hist[-1]["K[0]"]  # the optimiser moved the gains
    with open(out / "evaluation.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["gains"] for r in rows} == {"paper", "tuned", "working"}
    assert {r["plants"] for r in rows} == {"heldout", "paper_cases"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config_hash"] == cfg.hash
    marker = json.loads((out / "anfc-run.json").read_text())  # the directory says what it holds
    assert marker["kind"] == "tune" and marker["argv"][:3] == ["anfc", "--no-cache", "tune"]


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
