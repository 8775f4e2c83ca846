"""Tuner parameterisation and config validation (no closed-loop compiles here)."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.controllers import AnfcGains, CtmGains
from anfc_jax.tune.config import apply_overrides, build_config, load_config
from anfc_jax.tune.loop import apply_update, make_optimizer
from anfc_jax.tune.loss import GradSpec, LossSpec, batch_weights
from anfc_jax.tune.params import ParamSpace

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "sweeps" / "tune_smoke.toml"

TABLE = {
    "K": {"transform": "log", "lo": 1.0, "hi": 1000.0},
    "boundary_layer": {"transform": "linear", "lo": 0.0, "hi": 0.2},
    "memberships.s_centres": {"transform": "linear", "lo": -2.0, "hi": 2.0},
    "memberships.s_widths": {"transform": "log", "lo": 0.01, "hi": 5.0},
}


@pytest.fixture(scope="module")
def space() -> ParamSpace:
    return ParamSpace.build(TABLE, AnfcGains.paper())


def test_transform_respects_bounds_for_any_u(space):
    lo_u, hi_u = space.bounds()
    rng = np.random.default_rng(0)
    for scale in (1.0, 1e3, 1e30):
        u = jnp.asarray(rng.normal(size=space.size) * scale, jnp.float32)
        vals = space.values(u)
        for s in space.specs:
            v = np.asarray(vals[s.name])
            assert v.shape == s.shape
            assert np.all(np.isfinite(v)), s.name
            tol = 1e-6 * max(abs(s.lo), abs(s.hi))
            assert np.all(v >= s.lo - tol) and np.all(v <= s.hi + tol), s.name
        p = np.asarray(space.project(u))
        assert np.all(p >= lo_u - 1e-6) and np.all(p <= hi_u + 1e-6)


def test_round_trip_and_zero_bound_reachable(space):
    g0 = AnfcGains.paper()
    u = space.from_gains(g0)
    g = space.to_gains(u, g0)
    np.testing.assert_allclose(g.K, g0.K, rtol=1e-5)
    # the paper's boundary layer 0 is the linear transform's lower bound: exactly reachable
    assert np.all(np.asarray(g.boundary_layer) == 0.0)
    np.testing.assert_allclose(g.memberships.s_widths, g0.memberships.s_widths, rtol=1e-5)
    assert len(space.labels()) == space.size == 3 + 3 + 9 + 9


def test_projected_step_stays_in_box(space):
    """A huge gradient step through the optimiser and projection stays inside the bounds."""
    cfg = load_config(SMOKE)
    opt = make_optimizer(cfg, cfg.stages[0])
    u = space.from_gains(AnfcGains.paper())
    state = opt.init(u)
    for sign in (1.0, -1.0):
        for _ in range(30):
            u, state, skipped = apply_update(opt, space.project, u, state, sign * jnp.ones_like(u))
            assert not skipped
    lo_u, hi_u = space.bounds()
    assert np.all(np.asarray(u) >= lo_u - 1e-6) and np.all(np.asarray(u) <= hi_u + 1e-6)


def test_non_finite_step_is_skipped_and_reported(space):
    cfg = load_config(SMOKE)
    opt = make_optimizer(cfg, cfg.stages[0])
    u = space.from_gains(AnfcGains.paper())
    state = opt.init(u)
    g = jnp.ones_like(u).at[3].set(jnp.nan)
    u1, state, skipped = apply_update(opt, space.project, u, state, g)
    assert skipped and np.array_equal(np.asarray(u1), np.asarray(u))
    u2, state, skipped = apply_update(opt, space.project, u1, state, jnp.ones_like(u))
    assert not skipped and not np.array_equal(np.asarray(u2), np.asarray(u1))
    assert int(state.total_notfinite) == 1


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"Kp": {"lo": 1.0, "hi": 2.0}}, "params.Kp is not a tunable field"),
        ({"K": {"transform": "exp", "lo": 1.0, "hi": 2.0}}, "params.K.transform"),
        ({"K": {"lo": 5.0, "hi": 2.0}}, "lo < hi"),
        ({"K": {"lo": 0.0, "hi": 2.0}}, "params.K.lo = 0 is out of range"),
        ({"K": {"lo": 1.0}}, "params.K.hi is missing"),
        ({"K": {"lo": 100.0, "hi": 200.0}}, "params.K: start value"),
        ({"K": {"transform": "linear", "lo": -5.0, "hi": 100.0}}, "AnfcGains.K"),
        ({"K": {"lo": 1.0, "hi": 100.0, "scale": 2}}, "params.K.scale is unknown"),
        ({}, "at least one"),
    ],
)
def test_bad_params_table_is_refused(table, match):
    with pytest.raises(ValueError, match=match):
        ParamSpace.build(table, AnfcGains.paper())


def test_ctm_gains_are_tunable():
    space = ParamSpace.build(
        {"Kp": {"lo": 1.0, "hi": 1e4}, "Kd": {"lo": 1.0, "hi": 1e3}}, CtmGains()
    )
    g = space.to_gains(space.from_gains(CtmGains()), CtmGains())
    np.testing.assert_allclose(g.Kp, CtmGains().Kp, rtol=1e-5)


def test_cvar_weights():
    losses = jnp.asarray([1.0, 5.0, 3.0, 10.0])
    np.testing.assert_allclose(batch_weights(losses, 0.0), [0.25] * 4)
    # alpha = 0.5: the worst ceil(0.5 * 4) = 2 plants, each weighted 1/2
    np.testing.assert_allclose(batch_weights(losses, 0.5), [0.0, 0.5, 0.0, 0.5])
    np.testing.assert_allclose(batch_weights(losses, 0.9), [0.0, 0.0, 0.0, 1.0])


def test_config_overrides_and_errors():
    cfg = load_config(SMOKE, ["batch.train=3", "stages.0.steps=2", "loss.cvar_alpha=0.5"])
    assert cfg["batch"]["train"] == 3 and cfg.stages[0].steps == 2 and cfg.loss.cvar_alpha == 0.5
    assert cfg.hash != load_config(SMOKE).hash
    d = apply_overrides({}, ["start=working"])
    assert d == {"start": "working"}
    base = load_config(SMOKE).raw
    for bad, match in [
        ({"bogus": 1}, "config.bogus is unknown"),
        ({"loss": {"wieght": 1}}, "loss.wieght is unknown"),
        ({"loss": {"cvar_alpha": 1.0}}, "loss.cvar_alpha"),
        ({"grad": {"remat": "all"}}, "grad.remat"),
        ({"stages": []}, "at least one"),
        ({"stages": [{"duration": 0.1, "steps": 0}]}, r"stages\[0\].steps"),
        ({"space": {"mass_factor": {"dist": "uniform", "low": 2, "high": 1}}}, "mass_factor"),
        ({"start": "nowhere.json"}, "start = 'nowhere.json'"),
        ({"optimizer": {"schedule": "step"}}, "optimizer.schedule"),
    ]:
        with pytest.raises(ValueError, match=match):
            build_config({**base, **bad}, ROOT / "sweeps")


def test_spec_validation():
    with pytest.raises(ValueError, match="loss.smooth_width"):
        LossSpec(smooth_width=-1.0)
    with pytest.raises(ValueError, match="grad.mode"):
        GradSpec(mode="sideways")


def test_hash_ignores_only_the_evaluation_settings():
    base = load_config(SMOKE)
    assert load_config(SMOKE, ["evaluate.seed=7"]).hash == base.hash
    assert load_config(SMOKE, ["loss.force_weight=5.0"]).hash != base.hash
