"""The cache of exported closed-loop programs: the same results, reused across processes'
worth of state, bypassed under tracing, robust to a torn file."""

from __future__ import annotations

import jax
import numpy as np

import anfc_jax as anfc
from anfc_jax import export_cache


def _run():
    batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in ("nominal", "noise")])
    return anfc.simulate_batch(batch, "ctm", duration=0.05, transient=0.0,
                               key=jax.random.PRNGKey(3))  # fmt: skip


def _same(a, b):
    for name in ("x", "f_e", "tau", "f_meas"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k], err_msg=k)


def test_cached_program_gives_the_direct_results_and_is_reused(tmp_path, monkeypatch):
    direct = _run()
    export_cache.enable(tmp_path)
    monkeypatch.setattr(export_cache, "_LOADED", {})
    first = _run()
    files = list(tmp_path.glob("*.jaxexport"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    _same(first, direct)

    # a new process: nothing in memory, the file is deserialised, not exported again
    monkeypatch.setattr(export_cache, "_LOADED", {})
    exported = []
    monkeypatch.setattr(jax.export, "export", lambda *a, **k: exported.append(1))
    _same(_run(), direct)
    assert not exported

    # a torn file is exported again (the real export: undo the patch)
    monkeypatch.undo()
    export_cache.enable(tmp_path)
    monkeypatch.setattr(export_cache, "_LOADED", {})
    files[0].write_bytes(b"torn")
    _same(_run(), direct)
    assert files[0].stat().st_size > 1000


def test_traced_calls_bypass_the_cache(tmp_path):
    export_cache.enable(tmp_path)
    sc = anfc.paper_scenario("nominal")

    def peak(force):
        r = anfc.simulate(
            anfc.Scenario(force=force, radius=sc.radius), "ctm", duration=0.02, transient=0.0,
            record=False,
        )  # fmt: skip
        return r.metrics["peak_torque"]

    assert np.isfinite(float(jax.jit(peak)(10.0)))
    assert not list(tmp_path.glob("*.jaxexport"))
