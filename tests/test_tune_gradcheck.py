"""Gradient check of the tuning loss in float64 against central finite differences.

Runs in a subprocess: 64-bit JAX is a process-wide switch, and the rest of the suite assumes
float32. Two plants (nominal, and a mass doubling at 0.15 s), a 0.3 s horizon, the working
preset (a smooth point: boundary layer 0.02 + the 0.005 training width, contact kept), all the
smoke config's tuned gains, the per-plant clip off (so the gradient is the loss's own).
Reverse mode with checkpointed segments and forward mode (jacfwd) are both compared.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SMOKE = Path(__file__).resolve().parents[1] / "sweeps" / "tune_smoke.toml"

SCRIPT = r"""
import dataclasses, json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import Gains
from anfc_jax.scenario import paper_scenario, stack_scenarios
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad

cfg = load_config(sys.argv[1])
f64 = jnp.float64
gains = cast_floats(Gains.working(), f64)
sc = cast_floats(stack_scenarios([
    paper_scenario("nominal"), dataclasses.replace(paper_scenario("mass"), change_time=0.15),
]), f64)
keys = jax.random.split(jax.random.PRNGKey(0), 2)
sim = SimSpec(n_steps=300, transient=0.0, noisy=False)
kw = dict(space=cfg.space, loss=cfg.loss, sim=sim)
rev = GradSpec(mode="reverse", remat="segment", segment_steps=64, plant_clip=0.0)
fwd = GradSpec(mode="forward", remat="none", plant_clip=0.0)
u = cfg.space.from_gains(gains, f64)
loss, g_rev, _ = batch_value_and_grad(u, gains, sc, keys, grad=rev, **kw)
_, g_fwd, _ = batch_value_and_grad(u, gains, sc, keys, grad=fwd, **kw)

def L(v):
    return float(batch_value_and_grad(v, gains, sc, keys, grad=rev, **kw)[0])

rng = np.random.default_rng(0)
d = rng.normal(size=u.shape)
d /= np.linalg.norm(d)
exact = float(np.dot(np.asarray(g_rev), d))
steps = [10.0 ** -k for k in range(1, 10)]
fd = [(L(u + h * d) - L(u - h * d)) / (2 * h) for h in steps]
print(json.dumps({
    "loss": float(loss), "directional": exact, "steps": steps, "fd": fd,
    "fwd_rev_rel": float(np.max(np.abs(np.asarray(g_fwd) - np.asarray(g_rev)))
                         / np.max(np.abs(np.asarray(g_rev)))),
    "grad_norm": float(np.linalg.norm(np.asarray(g_rev))),
}))
"""


@pytest.fixture(scope="module")
def check() -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(SMOKE)], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_reverse_gradient_matches_central_differences(check):
    rel = {
        h: abs(f - check["directional"]) / abs(check["directional"])
        for h, f in zip(check["steps"], check["fd"], strict=True)
    }
    # a step of 1e-4 to 1e-5 (in log-gain units) is in the smooth regime: the central
    # difference's O(h^2) truncation error is below 1e-6 and the float64 rounding error,
    # ~eps * L / h, is below 1e-8; far larger steps see the curvature, far smaller the rounding
    best = min(rel[1e-4], rel[1e-5])
    assert best < 1e-6, rel
    assert rel[1e-1] > best  # the check can tell a wrong step size apart


def test_forward_mode_equals_reverse_mode(check):
    assert check["fwd_rev_rel"] < 1e-8, check
