"""The divergence surrogate (``loss.divergence = "barrier"``): a diverging plant's gradient
points away from the divergence, where masking gives none.

The planted case: the paper's gains on two soft, light plants (k_e about 3 kN/m, masses x0.6
and x0.75, noisy) that both diverge within 1 s. One normalised step of 0.1 in u along the
barrier's gradient takes them both out of divergence (measured: they then run the whole
second); the masked loss has a zero gradient there.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax._pytree import cast_floats
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, LossSpec, SimSpec, batch_value_and_grad

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"
CORNER = {  # the soft-and-light corner of the robustness box
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 4000.0},
    "mass_factor": {"dist": "uniform", "low": 0.5, "high": 0.8},
    "noise": {"dist": "uniform", "low": 0.0, "high": 0.2},
}


@pytest.fixture(scope="module")
def planted():
    space = ParameterSpace.from_dict(CORNER)
    idx = np.array([3, 7])  # of seed 7: the paper gains diverge at 0.73 s and 0.92 s
    sc, _ = space.sample(7, idx)
    keys = jnp.asarray(space.keys(7, idx), jnp.uint32)
    cfg = load_config(SMOKE)
    u = cfg.space.from_gains(cfg.start_gains)
    base = cast_floats(cfg.start_gains, jnp.float32)
    sim = SimSpec("anfc", 1e-3, 1000, 0.2, "semi_implicit_euler", True)
    grad = GradSpec(mode="reverse", remat="segment", segment_steps=100)

    def kw(divergence):
        loss = dataclasses.replace(
            cfg.loss, divergence=divergence, smooth_width=0.005, divergence_penalty=1e3
        )
        return dict(space=cfg.space, loss=loss, sim=sim, grad=grad)

    return (u, base, cast_floats(sc, jnp.float32), keys), kw


def test_masking_gives_no_gradient(planted):
    args, kw = planted
    loss, g, info = batch_value_and_grad(*args, **kw("mask"))
    assert bool(np.all(info["diverged"])) and bool(np.all(info["masked"]))
    assert float(loss) == 1e3 and not np.any(np.asarray(g))


def test_barrier_gradient_steps_out_of_divergence(planted):
    (u, *rest), kw = planted
    loss, g, info = batch_value_and_grad(u, *rest, **kw("barrier"))
    assert bool(np.all(info["diverged"])) and not np.any(info["masked"])
    assert 1e3 < float(loss) < 2e3  # penalty (1 + B), B in (0, 1): the early steps alive
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    u1 = u - 0.1 * jnp.asarray(g / np.linalg.norm(g), u.dtype)
    _, _, info1 = batch_value_and_grad(u1, *rest, **kw("barrier"))
    assert not np.any(info1["diverged"])


def test_divergence_key_keeps_earlier_hashes():
    base = load_config(SMOKE)
    assert load_config(SMOKE, ['loss.divergence="mask"']).hash == base.hash
    assert load_config(SMOKE, ['loss.divergence="barrier"']).hash != base.hash
    with pytest.raises(ValueError, match="loss.divergence"):
        LossSpec(divergence="clip")
