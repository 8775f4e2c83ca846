"""The tuning gradient through the cache of exported programs: bitwise the uncached loss and
gradient, found again by a new process, missed when a static setting changes, bypassed under
tracing.

Tiny on purpose: 4 plants of the smoke config's space, 0.05 s, 10-step segments (the default
nested remat), CVaR 0.5 and per-plant clipping on; the program is spread over this process's
local devices (two host devices by default on two cores), so the exported program carries the
sharding of its inputs.

White-box: what is under test is that nothing is exported, loaded or compiled twice, which no
public name shows; so the tests empty `export_cache._LOADED` (the process's table of loaded
programs) for each test and count what it holds, stop `export_cache._exported` at the path it
would write, test `export_cache._static_token` (the cache key of a static setting) on its own,
stub `batching._devices` to one device, and read JAX's `_cache_size()` of the jitted step
(`loop._step`), validation and loaded programs (how many programs each compiled).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import batching, export_cache
from anfc_jax._pytree import cast_floats
from anfc_jax.controllers import AnfcGains
from anfc_jax.tune.config import load_config
from anfc_jax.tune.loss import GradSpec, SimSpec, batch_value_and_grad
from anfc_jax.tune.params import ParamSpace, ParamSpec
from anfc_jax.tune.plants import plant_batch

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "sweeps" / "tune_smoke.toml"


def problem() -> tuple[tuple, dict]:
    """(u, base, scenarios, keys) and the statics of the tiny gradient."""
    cfg = load_config(SMOKE, ["batch.train=4", "loss.cvar_alpha=0.5"])
    train = plant_batch(cfg, "train", 0.05)
    sim = SimSpec(cfg["controller"], cfg["dt"], 50, 0.01, cfg["integrator"], train.noisy)
    grad = GradSpec(mode="reverse", remat="nested", segment_steps=10, plant_clip=3.0)
    loss = dataclasses.replace(cfg.loss, smooth_width=0.005)
    start = AnfcGains.working()
    u = jnp.asarray(cfg.space.from_gains(start), jnp.float32)
    base = cast_floats(start, jnp.float32)
    return (u, base, train.scenarios, train.keys), dict(space=cfg.space, loss=loss, sim=sim,
                                                        grad=grad)  # fmt: skip


def flat(result) -> list[np.ndarray]:
    """loss, gradient and every info array, as numpy, in a fixed order."""
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(result)]


# A new process: the same problem through the same cache directory; writes its values and the
# cache's counts.
CHILD = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[3])
from test_tune_export_cache import flat, problem
from anfc_jax import export_cache
from anfc_jax.tune.loss import batch_value_and_grad
export_cache.enable(sys.argv[1])
args, kw = problem()
np.savez(sys.argv[2], *flat(batch_value_and_grad(*args, **kw)))
print(json.dumps(export_cache.counts()))
"""


@pytest.fixture(scope="module")
def direct():
    args, kw = problem()
    return flat(jax.block_until_ready(batch_value_and_grad(*args, **kw)))


@pytest.fixture(scope="module")
def cache(tmp_path_factory, direct):
    """A cache directory holding the tiny gradient's program, and the cached call's values."""
    path = tmp_path_factory.mktemp("exports")
    mp = pytest.MonkeyPatch()
    mp.setattr(export_cache, "_LOADED", {})
    export_cache.enable(path)
    try:
        before = export_cache.counts()
        args, kw = problem()
        cached = flat(batch_value_and_grad(*args, **kw))
        after = export_cache.counts()
    finally:
        export_cache.enable(None)
        mp.undo()
    assert after["exported"] == before["exported"] + 1
    return path, cached


def test_the_cached_gradient_is_bitwise_the_direct_one(cache, direct):
    path, cached = cache
    files = list(path.glob("*.jaxexport"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    assert np.all(np.isfinite(direct[1])) and np.linalg.norm(direct[1]) > 0
    assert len(cached) == len(direct)
    for a, b in zip(cached, direct, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_next_step_reuses_the_loaded_program(cache, monkeypatch):
    """A step's new u (placed as the last step's outputs are) runs the program loaded before,
    neither exporting nor loading it again."""
    path, cached = cache
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(path)
    args, kw = problem()
    first = batch_value_and_grad(*args, **kw)
    counts = export_cache.counts()
    u_next = jax.jit(lambda a, g: a - 1e-3 * g)(args[0], first[1])
    jax.block_until_ready(batch_value_and_grad(u_next, *args[1:], **kw))
    assert export_cache.counts() == counts
    ((_, call),) = export_cache._LOADED.items()
    assert call._cache_size() == 1  # compiled once: the new placement is the first one's
    assert len(list(path.glob("*.jaxexport"))) == 1


def test_on_one_device_the_next_step_reuses_the_compiled_program(tmp_path, monkeypatch):
    """On one device the first u is uncommitted and the next (an output) committed: the
    cache commits the first, so both run one compiled program."""
    monkeypatch.setattr(batching, "_devices", lambda: jax.local_devices()[:1])
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(tmp_path)
    args, kw = problem()
    first = batch_value_and_grad(*args, **kw)
    u_next = jax.jit(lambda a, g: a - 1e-3 * g)(args[0], first[1])
    jax.block_until_ready(batch_value_and_grad(u_next, *args[1:], **kw))
    ((_, call),) = export_cache._LOADED.items()
    assert call._cache_size() == 1


def test_a_new_process_loads_the_program_and_gets_the_same_values(cache, tmp_path):
    path, cached = cache
    out = tmp_path / "child.npz"
    # the child runs on as many host devices as this process (the device count keys the
    # program; an in-process `anfc` command of an earlier test may have changed this one's)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={len(jax.local_devices())}")
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(flags))
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), str(out), str(Path(__file__).parent)],
        env=env, capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert counts == {"loaded": 1, "exported": 0}
    assert len(list(path.glob("*.jaxexport"))) == 1
    with np.load(out) as z:
        child = [z[f"arr_{i}"] for i in range(len(z.files))]
    for a, b in zip(child, cached, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "change",
    [
        lambda kw: dict(kw, grad=dataclasses.replace(kw["grad"], segment_steps=25)),
        lambda kw: dict(kw, loss=dataclasses.replace(kw["loss"], position_weight=2.0e4)),
        lambda kw: dict(kw, sim=dataclasses.replace(kw["sim"], transient=0.02)),
    ],
    ids=["segment_steps", "position_weight", "transient"],
)
def test_a_changed_static_misses(cache, monkeypatch, change):
    """Another static setting is another program: not the stored file (the export is stopped
    at its path: it is the key that is tested here, not the program)."""
    path, _ = cache
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(path)
    asked = []

    def stop(fn, treedef, arrays, statics, file):
        asked.append(file)
        raise StopIteration

    monkeypatch.setattr(export_cache, "_exported", stop)
    args, kw = problem()
    with pytest.raises(StopIteration):
        batch_value_and_grad(*args, **kw)
    (same,) = asked
    assert same.exists()  # the unchanged settings find the stored program
    with pytest.raises(StopIteration):
        batch_value_and_grad(*args, **change(kw))
    assert len(asked) == 2 and not asked[1].exists() and asked[1] != same


def test_traced_calls_bypass_the_cache(tmp_path):
    export_cache.enable(tmp_path)
    args, kw = problem()
    jax.make_jaxpr(lambda u: batch_value_and_grad(u, *args[1:], **kw)[0])(args[0])
    assert not list(tmp_path.glob("*.jaxexport"))


def test_static_tokens_follow_content():
    token = export_cache._static_token
    a = ParamSpace((ParamSpec("K", "log", 1.0, 1000.0, (3,)),))
    assert token(a) == token(ParamSpace((ParamSpec("K", "log", 1.0, 1000.0, (3,)),)))
    assert token(a) != token(ParamSpace((ParamSpec("K", "log", 1.0, 1000.0 + 1e-9, (3,)),)))
    # arrays by their bytes, not their (rounded, elided) repr
    x = np.linspace(0.0, 1.0, 2000)
    assert token(x) != token(x + 1e-12) and token(x) == token(x.copy())
    assert token((1, 2)) != token([1, 2]) and token({"a": 1}) != token({"a": True})
    assert token(frozenset({"a", "b"})) == token(frozenset({"b", "a"}))
    # no stable content: never cached
    assert token(lambda: 0) is None and token((1, object())) is None


def test_every_step_of_the_loop_runs_the_programs_the_first_compiled(tmp_path, monkeypatch):
    """In `tune` the first step's parameters and optimiser state are placed as the later
    steps' (the outputs of the last): the gradient, the update and the validation compile once."""
    from anfc_jax.tune import evaluate, loop

    cfg = load_config(SMOKE, ["batch.train=4", "batch.validation=4", "stages.0.duration=0.05",
                              "stages.0.transient=0.01", "stages.0.steps=3",
                              "loop.validate_every=1"])  # fmt: skip
    monkeypatch.setattr(export_cache, "_LOADED", {})
    export_cache.enable(tmp_path / "exports")
    steps, validations = loop._step._cache_size(), evaluate.batch_metrics._cache_size()
    state = loop.tune(cfg, tmp_path / "run", quiet=True)
    assert len(state.history) == 3 and all(np.isfinite(r["loss"]) for r in state.history)
    ((_, call),) = export_cache._LOADED.items()
    assert call._cache_size() == 1
    assert loop._step._cache_size() == steps + 1
    assert evaluate.batch_metrics._cache_size() == validations + 1
