"""The divergence surrogate (``loss.divergence = "barrier"``): a diverging plant's gradient
points away from the divergence, where masking gives none.

The planted case is a divergence with a known cause and a smooth onset: the hybrid PD/PI-force
rival (`controllers/pid_force.py`) with its normal damping Kd_3 at 1500 N s/m on two light
(mass x0.5-0.6), soft plants, noiseless, 0.5 s. That damping is beyond what the explicit 1 ms
step keeps stable on such a light arm (about 2 m / dt along the normal; the default 100 and
the tuned 496 N s/m run), so both plants run away within the horizon, whatever the rounding.
Masking then gives no gradient at all; the barrier's gradient lies along log Kd_3 (measured:
0.998 of its norm, in float32 and float64 alike), and two normalised steps of 0.2 in u along it
take both plants out of divergence (Kd_3 1500 -> 1006 N s/m).

An earlier planted case (the ANFC with a 10x force-adaptation rate Phi, noisy) was dropped: its
runaway is chaotic (the surrogate jumps by 10% for a step of 1e-4 in u, in float64 too), so
whether the barrier's steps left it was decided by rounding, and another CPU or fusion setting
failed it.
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

CONFIG = Path(__file__).resolve().parents[1] / "sweeps" / "tune_rivals_pid_force.toml"
SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"
LIGHT = {  # soft, light plants
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 4000.0},
    "mass_factor": {"dist": "uniform", "low": 0.5, "high": 0.6},
}
KD_NORMAL = 1500.0  # N s/m: beyond the explicit step's stability limit on these plants


@pytest.fixture(scope="module")
def planted():
    space = ParameterSpace.from_dict(LIGHT)
    idx = np.array([0, 1])
    sc, _ = space.sample(7, idx)
    keys = jnp.asarray(space.keys(7, idx), jnp.uint32)
    cfg = load_config(CONFIG)
    start = dataclasses.replace(cfg.start_gains, Kd=jnp.asarray([200.0, 200.0, KD_NORMAL]))
    u = jnp.asarray(cfg.space.from_gains(start), jnp.float32)
    sim = SimSpec("pid_force", 1e-3, 500, 0.05, "semi_implicit_euler", False)
    grad = GradSpec(mode="reverse", remat="segment", segment_steps=100, plant_clip=0.0)

    def kw(divergence):
        loss = dataclasses.replace(
            cfg.loss, divergence=divergence, smooth_width=0.0, divergence_penalty=1e3,
            cvar_alpha=0.0,
        )  # fmt: skip
        return dict(space=cfg.space, loss=loss, sim=sim, grad=grad)

    kd_index = cfg.space.labels().index("Kd[2]")
    return (u, cast_floats(start, jnp.float32), cast_floats(sc, jnp.float32), keys), kw, kd_index


def test_masking_gives_no_gradient(planted):
    args, kw, _ = planted
    loss, g, info = batch_value_and_grad(*args, **kw("mask"))
    assert np.all(info["diverged"]) and np.array_equal(info["masked"], info["diverged"])
    assert float(loss) == 1e3 and not np.any(np.asarray(g))


def test_barrier_gradient_steps_out_of_divergence(planted):
    """The barrier's gradient says "less normal damping"; normalised steps of 0.2 in u along it
    leave the divergence within four steps, the surrogate falling at every step."""
    (u, *rest), kw, kd_index = planted
    loss, g, info = batch_value_and_grad(u, *rest, **kw("barrier"))
    assert np.all(info["diverged"]) and not np.any(info["masked"])
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    assert g[kd_index] > 0.9 * np.linalg.norm(g)  # descent lowers log Kd_3
    losses = [float(loss)]
    for _ in range(4):
        u = u - 0.2 * jnp.asarray(g / np.linalg.norm(g), u.dtype)
        loss, g, info = batch_value_and_grad(u, *rest, **kw("barrier"))
        losses.append(float(loss))
        if not np.any(info["diverged"]):
            break
        g = np.asarray(g)
    assert not np.any(info["diverged"]), losses
    assert all(b < a for a, b in zip(losses, losses[1:], strict=False)), losses


def test_divergence_key_keeps_earlier_hashes():
    base = load_config(SMOKE)
    assert load_config(SMOKE, ['loss.divergence="mask"']).hash == base.hash
    assert load_config(SMOKE, ['loss.divergence="barrier"']).hash != base.hash
    with pytest.raises(ValueError, match="loss.divergence"):
        LossSpec(divergence="clip")
