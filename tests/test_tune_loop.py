"""The tuning loop and `anfc tune`: outputs, NaN-step skip, resume after a crash.

All runs use sweeps/tune_smoke.toml (6 plants, 0.2 s, 4 steps), so the compiled loss and the
exact-model evaluation are built once and shared with tests/test_tune_loss.py.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from matplotlib.image import imread

from anfc_jax.cli import main
from anfc_jax.controllers import AnfcGains
from anfc_jax.gains_io import load_gains
from anfc_jax.plots import file_subplots
from anfc_jax.scenario import PAPER_CASES
from anfc_jax.tune import evaluate
from anfc_jax.tune.config import load_config
from anfc_jax.tune.evaluate import DEFAULT_THRESHOLD, THRESHOLDS
from anfc_jax.tune.loop import (
    apply_update,
    clip_by_safe_global_norm,
    make_optimizer,
    safe_global_norm,
    tune,
)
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
    assert isinstance(tuned, AnfcGains)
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


# ------------------------------------------------------- steps that cannot move are counted

HUGE = {"a": jnp.full(4, 3e19, jnp.float32), "b": jnp.float32(-4e19)}  # |g|^2 > float32 max


def _flat(tree) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(tree["a"])), np.ravel(np.asarray(tree["b"]))])


def test_the_norm_of_a_gradient_whose_square_overflows_is_finite():
    exact = np.linalg.norm(_flat(HUGE).astype(np.float64))  # 6.7e19
    assert not np.isfinite(float(optax.tree.norm(HUGE)))  # optax squares first: inf
    np.testing.assert_allclose(float(safe_global_norm(HUGE)), exact, rtol=1e-6)
    assert float(safe_global_norm({"a": jnp.zeros(3)})) == 0.0
    assert np.isnan(float(safe_global_norm({"a": jnp.array([1.0, jnp.nan])})))
    assert float(safe_global_norm({"a": jnp.array([1.0, -jnp.inf])})) == np.inf


def test_clipping_keeps_the_direction_of_a_gradient_whose_square_overflows():
    exact = _flat(HUGE).astype(np.float64)
    theirs, _ = optax.clip_by_global_norm(1.0).update(HUGE, optax.EmptyState())
    assert not np.any(_flat(theirs))  # scaled by 1 / inf: the step cannot move
    clip = clip_by_safe_global_norm(1.0)
    ours, _ = clip.update(HUGE, clip.init(HUGE))
    np.testing.assert_allclose(_flat(ours), exact / np.linalg.norm(exact), rtol=1e-6)
    small = {"a": jnp.array([0.3, -0.4]), "b": jnp.float32(0.0)}  # norm 0.5: left alone
    kept, _ = clip.update(small, clip.init(small))
    np.testing.assert_array_equal(_flat(kept), _flat(small))


def test_a_huge_finite_gradient_moves_the_gains_and_a_nan_one_never_does(cfg):
    opt = make_optimizer(cfg, cfg.stages[0])
    project = jax.jit(cfg.space.project)
    u0 = jnp.asarray(cfg.space.from_gains(cfg.start_gains, jnp.float32))
    u, state, skipped = apply_update(opt, project, u0, opt.init(u0), jnp.full_like(u0, 1e20))
    assert not skipped and np.all(np.isfinite(np.asarray(u)))
    # Adam's first step moves each entry by the learning rate (those on the box edge stay)
    step = np.abs(np.asarray(u) - np.asarray(u0))
    lr = cfg["optimizer"]["learning_rate"]
    np.testing.assert_allclose(step[:3], lr, rtol=1e-4)  # K, log-scaled, inside its box
    # more non-finite steps in a row than optax's limit: still none applied
    for _ in range(cfg["optimizer"]["max_consecutive_errors"] + 2):
        u_next, state, skipped = apply_update(opt, project, u, state, jnp.full_like(u0, jnp.nan))
        assert skipped
        np.testing.assert_array_equal(np.asarray(u_next), np.asarray(u))


def _non_finite(u, base, sc, keys, **kwargs):
    """A stand-in for the gradient: NaN at every step (nothing compiled)."""
    n = keys.shape[0]
    info = {"losses": jnp.full(n, jnp.nan), "diverged": np.zeros(n, bool),
            "masked": np.zeros(n, bool), "grad_norm": jnp.nan}  # fmt: skip
    return jnp.nan, jnp.full_like(u, jnp.nan), info


def test_a_run_whose_steps_all_skip_ends_with_an_error(monkeypatch, capsys, tmp_path):
    import anfc_jax.tune.loop as loop

    monkeypatch.setattr(loop, "batch_value_and_grad", _non_finite)
    rc = main(["--no-cache", "tune", str(SMOKE), "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    assert capsys.readouterr().err == (
        "anfc tune: error: all 4 steps were skipped: the gradient was not finite (NaN or inf) "
        "at every step, so the gains never moved (last step: loss nan, gradient norm nan, "
        "0 plants masked, 0 diverged)\n"
    )
    with open(tmp_path / "history.csv") as f:
        hist = list(csv.DictReader(f))
    assert [r["skipped"] for r in hist] == ["1", "1", "1", "1"]
    assert len({r["K[0]"] for r in hist}) == 1
    assert not (tmp_path / "tuned_gains.json").exists()


def test_too_many_skipped_steps_in_a_row_stop_the_run(monkeypatch, tmp_path):
    import anfc_jax.tune.loop as loop

    postfix = []

    class Bar:  # records the progress line's skipped count, shows nothing
        def __getattr__(self, name):
            return lambda *args, **kwargs: None

        def set_postfix(self, **kwargs):
            postfix.append(kwargs["skipped"])

    monkeypatch.setattr(loop, "progress", lambda *a, **k: Bar())
    two = load_config(SMOKE, ["optimizer.max_consecutive_errors=2"])
    with pytest.raises(loop.SkippedStepsError) as e:
        tune(two, tmp_path, value_and_grad=_non_finite)
    assert str(e.value) == (
        "3 steps in a row were skipped (steps 1 to 3, stage 1): the gradient was not finite "
        "(NaN or inf), so the gains did not move, and optimizer.max_consecutive_errors = 2 "
        "allows 2 in a row (last step: loss nan, gradient norm nan, 0 plants masked, "
        f"0 diverged); the run so far is in {tmp_path / 'checkpoint.npz'}"
    )
    assert postfix == [1, 2, 3]  # the progress line counts them
    meta = json.loads(str(np.load(tmp_path / "checkpoint.npz")["meta"]))
    assert meta["step"] == 3 and [r["skipped"] for r in meta["history"]] == [1, 1, 1]
