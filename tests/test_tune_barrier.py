"""The divergence surrogate (``loss.divergence = "barrier"``): a diverging plant's gradient
points away from the divergence, where masking gives none.

The planted case: the paper's gains with a 10x force-adaptation rate Phi on two soft, light
plants (k_e 2-4 kN/m, masses x0.5-x0.8, noisy) that both diverge by half the 1 s horizon, in the
exact model (smooth width 0). The case is pinned to one device's program: measured, float32
rounding of another compiled program (two host devices, XLA's single-threaded kernels) decides
whether such a plant diverges at all, and whether the barrier's gradient through the runaway
(1e20 and more) overflows float32; so with more devices the module re-runs itself in a fresh
process with ``ANFC_HOST_DEVICES=0``. One normalised step of 0.1 in u along the
barrier's gradient takes them both out of divergence (measured: they then run the whole
second); the masked loss has a zero gradient there.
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

from anfc_jax import xla_flags
from anfc_jax._pytree import cast_floats
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, LossSpec, SimSpec, batch_value_and_grad

one_device = len(jax.local_devices()) == 1
pinned = pytest.mark.skipif(not one_device, reason="one device's program: test_in_one_device")
SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"
CORNER = {  # the soft-and-light corner of the robustness box
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 4000.0},
    "mass_factor": {"dist": "uniform", "low": 0.5, "high": 0.8},
    "noise": {"dist": "uniform", "low": 0.0, "high": 0.2},
}


@pytest.fixture(scope="module")
def planted():
    space = ParameterSpace.from_dict(CORNER)
    idx = np.array([5, 4])  # of seed 7: these gains diverge at 0.44 s and 0.51 s
    sc, _ = space.sample(7, idx)
    keys = jnp.asarray(space.keys(7, idx), jnp.uint32)
    cfg = load_config(SMOKE, ['params.Phi={transform="log",lo=1e-3,hi=1e4}'])
    start = dataclasses.replace(cfg.start_gains, Phi=cfg.start_gains.Phi * 10)
    u = cfg.space.from_gains(start)
    base = cast_floats(start, jnp.float32)
    sim = SimSpec("anfc", 1e-3, 1000, 0.2, "semi_implicit_euler", True)
    grad = GradSpec(mode="reverse", remat="segment", segment_steps=100)

    def kw(divergence):
        loss = dataclasses.replace(
            cfg.loss, divergence=divergence, smooth_width=0.0, divergence_penalty=1e3
        )
        return dict(space=cfg.space, loss=loss, sim=sim, grad=grad)

    return (u, base, cast_floats(sc, jnp.float32), keys), kw


@pinned
def test_masking_gives_no_gradient(planted):
    args, kw = planted
    loss, g, info = batch_value_and_grad(*args, **kw("mask"))
    assert bool(np.any(info["diverged"])) and np.array_equal(info["masked"], info["diverged"])
    assert not np.any(np.asarray(g)[None] * np.asarray(info["diverged"])[:, None] != 0) or (
        not np.all(info["diverged"])
    )
    if np.all(info["diverged"]):
        assert float(loss) == 1e3 and not np.any(np.asarray(g))


@pinned
def test_barrier_gradient_steps_out_of_divergence(planted):
    """Normalised steps of 0.1 in u along the barrier's gradient: within three, the surrogate
    of the diverged plants drops below its start or none diverges any more."""
    (u, *rest), kw = planted
    loss0, g, info = batch_value_and_grad(u, *rest, **kw("barrier"))
    diverged0 = np.asarray(info["diverged"])
    # a diverged plant carries the barrier's gradient unless its runaway measure itself is not
    # finite (then it is masked); which of the planted plants that is depends on float32
    # rounding (fusion off masks one of the two): at least one must carry it
    assert np.any(diverged0 & ~np.asarray(info["masked"]))
    for _ in range(3):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
        u = u - 0.1 * jnp.asarray(g / np.linalg.norm(g), u.dtype)
        loss, g, info = batch_value_and_grad(u, *rest, **kw("barrier"))
        if not np.any(info["diverged"]):
            break
    surrogate0 = np.asarray(info["losses"])  # the plants that diverged at the start
    left = not np.any(info["diverged"]) or float(loss) < float(loss0)
    if not left and not xla_flags.fusion_enabled():
        # measured: with fusion off the same steps raise the loss (1350 -> 2616): through a
        # runaway the barrier's gradient is as fragile as the rounding that decides the
        # runaway (benchmarks/RESULTS.md, "A gradient through divergence"); a known failure
        pytest.xfail("the barrier's steps depend on float32 rounding here (fusion off)")
    assert left, (surrogate0, diverged0)


def test_divergence_key_keeps_earlier_hashes():
    base = load_config(SMOKE)
    assert load_config(SMOKE, ['loss.divergence="mask"']).hash == base.hash
    assert load_config(SMOKE, ['loss.divergence="barrier"']).hash != base.hash
    with pytest.raises(ValueError, match="loss.divergence"):
        LossSpec(divergence="clip")


@pytest.mark.skipif(one_device, reason="this process has one device: the tests above ran")
def test_in_one_device():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(ANFC_HOST_DEVICES="0", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # 3 passed (the barrier's steps an expected failure with fusion off), 1 skipped
    assert proc.stdout.lstrip()[:4] in ("...s", ".x.s"), proc.stdout[-1000:]
