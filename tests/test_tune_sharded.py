"""The tuning gradient on every local device: the same per-plant values and gradients, hence the
same CVaR-weighted, clipped batch gradient, as on one device.

Needs two host devices: if this process has one, the module re-runs itself in a subprocess with
``--xla_force_host_platform_device_count=2``. Tiny on purpose: 5 plants of the smoke config's
space (padded to 6 for 2 devices, 3 each, run 2 at a time: both paddings are exercised; one
device: 5 padded to 6, 2 at a time), 0.2 s, CVaR 0.5 and per-plant clipping on.

White-box in two places: `batching._devices` is stubbed to one device (the one-device layout,
in this two-device process), and JAX's count of compiled programs of the jitted gradient
(`tune_loss._batch_value_and_grad_jit._cache_size()`) is how a test sees that a new placement
compiled nothing new; no public name shows either.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import batching
from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import AnfcGains
from anfc_jax.tune import loss as tune_loss
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad
from anfc_jax.tune.plants import plant_batch

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"
STATICS = ("space", "loss", "sim", "grad")
# float32: the two runs' programs are compiled separately (one partitioned over 2 devices) and
# XLA may round a step's sums differently: 1 ulp of a plant's loss and gradient measured. (A
# plant near divergence amplifies ulps over the steps; the working gains keep these five tame.)
RTOL = 1e-5

two_devices = len(jax.local_devices()) >= 2


@pytest.fixture(scope="module")
def problem():
    cfg = load_config(SMOKE, ["batch.train=5", "loss.cvar_alpha=0.5"])
    train = plant_batch(cfg, "train", 0.2)
    sim = SimSpec(cfg["controller"], cfg["dt"], 200, 0.05, cfg["integrator"], train.noisy)
    grad = GradSpec(mode="reverse", remat="segment", segment_steps=50, plant_clip=3.0)
    loss = dataclasses.replace(cfg.loss, smooth_width=0.005)
    start = AnfcGains.working()  # well-behaved on these plants (the paper's gains nearly diverge)
    u = cfg.space.from_gains(start)
    base = cast_floats(start, jnp.float32)
    kw = dict(space=cfg.space, loss=loss, sim=sim, grad=grad)
    return (u, base, train.scenarios, train.keys), kw


@pytest.fixture(scope="module")
def sharded(problem):
    args, kw = problem
    mp = pytest.MonkeyPatch()
    mp.setattr(tune_loss, "grad_tile", lambda: 2)
    try:
        return jax.block_until_ready(batch_value_and_grad(*args, **kw))
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def one_device(problem):
    args, kw = problem
    mp = pytest.MonkeyPatch()
    mp.setattr(batching, "_devices", lambda: jax.local_devices()[:1])
    mp.setattr(tune_loss, "grad_tile", lambda: 2)
    try:  # a fresh jit: batch_value_and_grad's cache holds the sharded program
        fresh = jax.jit(tune_loss.traceable_batch_value_and_grad, static_argnames=STATICS)
        return jax.block_until_ready(fresh(*args, **kw))
    finally:
        mp.undo()


@pytest.mark.skipif(not two_devices, reason="needs 2 host devices (see test_in_two_devices)")
def test_sharded_gradient_equals_one_device(sharded, one_device):
    loss2, g2, info2 = sharded
    loss1, g1, info1 = one_device
    assert np.all(np.isfinite(np.asarray(g1))) and float(jnp.linalg.norm(g1)) > 0
    np.testing.assert_allclose(info2["losses"], info1["losses"], rtol=RTOL)
    np.testing.assert_array_equal(info2["diverged"], info1["diverged"])
    np.testing.assert_array_equal(info2["masked"], info1["masked"])
    np.testing.assert_allclose(loss2, loss1, rtol=RTOL)
    scale = float(jnp.max(jnp.abs(g1)))
    np.testing.assert_allclose(g2, g1, rtol=RTOL, atol=RTOL * scale)


@pytest.mark.skipif(not two_devices, reason="needs 2 host devices (see test_in_two_devices)")
def test_the_gradient_program_runs_on_both_devices(problem):
    """The per-plant program is partitioned over the two devices (not replicated on one)."""
    args, kw = problem
    fn = jax.jit(tune_loss.per_plant_value_and_grad, static_argnames=STATICS + ("tile",))
    text = fn.lower(*args, **kw, tile=2).as_text()
    assert "num_partitions = 2" in text or "mhlo.num_partitions = 2" in text


@pytest.mark.skipif(not two_devices, reason="needs 2 host devices (see test_in_two_devices)")
def test_the_next_step_reuses_the_compiled_gradient(problem, sharded):
    """An optimiser step's u (computed from the gradient, so placed on the devices' mesh) runs
    the program the first call compiled, not a second one for the new placement."""
    (u, *rest), kw = problem
    u_next = jax.jit(lambda a, g: a - 1e-3 * g)(u, sharded[1])
    before = tune_loss._batch_value_and_grad_jit._cache_size()
    mp = pytest.MonkeyPatch()
    mp.setattr(tune_loss, "grad_tile", lambda: 2)  # as the `sharded` fixture compiled it
    try:
        jax.block_until_ready(batch_value_and_grad(u_next, *rest, **kw))
    finally:
        mp.undo()
    assert tune_loss._batch_value_and_grad_jit._cache_size() == before


@pytest.mark.skipif(two_devices, reason="this process has 2 devices: the tests above ran")
def test_in_two_devices():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__],
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.lstrip().startswith("...s"), proc.stdout[-1000:]  # 3 passed, 1 skipped
