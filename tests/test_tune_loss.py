"""The tuning loss: the simulator's model, right gradients, divergence contained.

Everything runs at the smoke config's shapes and settings (the six paper cases, 0.2 s, forward
mode, no smoothing), so that the compiled loss and the exact-model evaluation are built once and
shared with tests/test_tune_loop.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import AnfcGains
from anfc_jax.scenario import PAPER_CASES
from anfc_jax.tune.config import load_config
from anfc_jax.tune.evaluate import batch_metrics
from anfc_jax.tune.loss import SimSpec, batch_value_and_grad, smooth_twin, tracking_cost
from anfc_jax.tune.plants import paper_batch

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(SMOKE)


@pytest.fixture(scope="module")
def setup(cfg):
    stage = cfg.stages[0]
    batch = paper_batch(jnp.float32)
    sim = SimSpec(
        cfg["controller"],
        cfg["dt"],
        int(round(stage.duration / cfg["dt"])),
        stage.transient,
        cfg["integrator"],
        batch.noisy,
    )
    kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=cfg.grad)
    return batch, sim, kw


def _at(cfg, gains):
    """(u, base) of the given gains, as the loop builds them."""
    base = cast_floats(gains, jnp.float32)
    return cfg.space.from_gains(gains), base


def test_training_loss_is_the_simulators_cost(cfg, setup):
    """The checkpointed closed loop is loop.rollout's model: same per-plant cost."""
    batch, sim, kw = setup
    assert cfg.loss.smooth_width == 0  # so that training runs the exact model
    u, base = _at(cfg, AnfcGains.working())
    _, _, info = batch_value_and_grad(u, base, batch.scenarios, batch.keys, **kw)
    m = batch_metrics(cfg.space.to_gains(u, base), batch.scenarios, batch.keys, sim=sim)
    np.testing.assert_allclose(info["losses"], tracking_cost(m, cfg.loss), rtol=2e-4)
    assert not np.any(np.asarray(m["diverged"]))


def test_forward_mode_gradient_matches_finite_differences(cfg, setup):
    """float32 check of the forward mode (the float64 check of reverse mode is its own file)."""
    batch, _, kw = setup
    assert cfg.grad.mode == "forward" and cfg.grad.plant_clip == 0
    u, base = _at(cfg, AnfcGains.working())

    def loss(v):
        return float(batch_value_and_grad(v, base, batch.scenarios, batch.keys, **kw)[0])

    _, g, _ = batch_value_and_grad(u, base, batch.scenarios, batch.keys, **kw)
    d = np.random.default_rng(1).normal(size=u.shape).astype(np.float32)
    d /= np.linalg.norm(d)
    h = 1e-2  # float32: truncation ~1e-3 relative, rounding ~eps * L / h ~ 1e-4
    fd = (loss(u + h * d) - loss(u - h * d)) / (2 * h)
    exact = float(np.dot(np.asarray(g), d))
    assert abs(fd - exact) < 1e-2 * abs(exact), (fd, exact)


def test_gradients_finite_for_every_paper_scenario(cfg, setup):
    """From the printed gains: every paper case gives a finite, non-zero gradient."""
    batch, _, kw = setup
    u, base = _at(cfg, cfg.start_gains)
    loss, g, info = batch_value_and_grad(u, base, batch.scenarios, batch.keys, **kw)
    assert np.isfinite(float(loss))
    div = np.asarray(info["diverged"])
    assert not np.any(div), dict(zip(PAPER_CASES, div, strict=True))
    assert not np.any(np.asarray(info["masked"]))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0


def test_diverging_plant_is_contained(cfg, setup):
    """A plant that blows up costs the penalty, its gradient is dropped, the rest survive."""
    batch, _, kw = setup
    u, base = _at(cfg, cfg.start_gains)
    sc = batch.scenarios
    # the mass case with a 50x surface stiffness step at 0.1 s: the printed gains cannot hold it
    stiff = np.asarray(sc.stiffness_factor).copy()
    stiff[2] = 50.0
    change = np.asarray(sc.change_time).copy()
    change[2] = 0.1
    bad = dataclasses.replace(
        sc,
        stiffness_factor=jnp.asarray(stiff, jnp.float32),
        change_time=jnp.asarray(change, jnp.float32),
    )
    loss, g, info = batch_value_and_grad(u, base, bad, batch.keys, **kw)
    div = np.asarray(info["diverged"])
    assert div[2] and div.sum() == 1
    assert np.asarray(info["masked"])[2]
    losses = np.asarray(info["losses"])
    assert losses[2] == cfg.loss.divergence_penalty
    np.testing.assert_allclose(float(loss), losses.mean(), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0


def test_smooth_twin_widens_only_the_boundary_layer():
    g = smooth_twin(AnfcGains.paper(), 0.005)
    np.testing.assert_allclose(g.boundary_layer, [0.005] * 3)
    np.testing.assert_array_equal(g.K, AnfcGains.paper().K)
    np.testing.assert_array_equal(smooth_twin(AnfcGains.paper(), 0.0).boundary_layer, [0.0] * 3)
