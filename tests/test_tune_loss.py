"""The tuning loss: same model as sim.rollout, finite gradients, divergence contained.

Everything runs at the smoke config's shapes (6 plants, 0.2 s) so that the compiled loss is
shared with tests/test_tune_loop.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.controllers import Gains
from anfc_jax.scenario import PAPER_CASES
from anfc_jax.tune.closed_loop import closed_loop_metrics
from anfc_jax.tune.config import load_config
from anfc_jax.tune.evaluate import batch_metrics
from anfc_jax.tune.loss import SimSpec, batch_value_and_grad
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
    u = cfg.space.from_gains(cfg.start_gains)
    return batch, sim, kw, u


def test_closed_loop_matches_rollout(cfg, setup):
    """The checkpointed closed loop is the simulator's model: same metrics as sim.rollout."""
    batch, sim, _, _ = setup
    gains = Gains.working()
    ref = batch_metrics(gains, batch.scenarios, batch.keys, sim=sim)

    @jax.jit
    def ours(sc, keys):
        return jax.vmap(
            lambda s, k: closed_loop_metrics(
                s,
                gains,
                k,
                sim.dt,
                sim.transient,
                controller=sim.controller,
                n_steps=sim.n_steps,
                integrator=sim.integrator,
                noisy=sim.noisy,
                remat="segment",
                segment_steps=64,
            )
        )(sc, keys)

    got = ours(batch.scenarios, batch.keys)
    for name in ("rms_position_error", "rms_force_error", "max_force_error", "peak_torque"):
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-4, err_msg=name)
    np.testing.assert_array_equal(got["diverged"], ref["diverged"])
    # the loss terms are the squares of the RMS metrics
    np.testing.assert_allclose(
        got["mean_square_force_error"], ref["rms_force_error"] ** 2, rtol=1e-3
    )
    np.testing.assert_allclose(
        got["mean_square_position_error"], ref["rms_position_error"] ** 2, rtol=1e-3
    )


def test_gradients_finite_for_every_paper_scenario(setup):
    """From the printed gains: every paper case gives a finite, non-zero gradient."""
    batch, _, kw, u = setup
    loss, g, info = batch_value_and_grad(u, Gains.paper(), batch.scenarios, batch.keys, **kw)
    assert np.isfinite(float(loss))
    assert not np.any(np.asarray(info["diverged"])), dict(
        zip(PAPER_CASES, info["diverged"], strict=True)
    )
    assert not np.any(np.asarray(info["masked"]))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0


def test_diverging_plant_is_contained(cfg, setup):
    """A plant that blows up costs the penalty, its gradient is dropped, the rest survive."""
    batch, _, kw, u = setup
    sc = batch.scenarios
    # the mass case with a 50x surface stiffness step at 0.1 s: the paper gains cannot hold it
    stiff = np.asarray(sc.stiffness_factor).copy()
    stiff[2] = 50.0
    change = np.asarray(sc.change_time).copy()
    change[2] = 0.1
    bad = dataclasses.replace(
        sc,
        stiffness_factor=jnp.asarray(stiff, jnp.float32),
        change_time=jnp.asarray(change, jnp.float32),
    )
    loss, g, info = batch_value_and_grad(u, Gains.paper(), bad, batch.keys, **kw)
    div = np.asarray(info["diverged"])
    assert div[2] and div.sum() == 1
    assert np.asarray(info["masked"])[2]
    losses = np.asarray(info["losses"])
    assert losses[2] == cfg.loss.divergence_penalty
    np.testing.assert_allclose(float(loss), losses.mean(), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0
