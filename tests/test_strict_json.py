"""Every JSON file the tools write is strict JSON: no NaN / Infinity tokens (`anfc_jax.jsonio`).

One tiny run of each command (`anfc paper`, `sweep`, `report`, `tune`, `falsify`, `bench`) into
one directory, once for the module; then every *.json under it goes through a strict parser.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import jsonio
from anfc_jax.cli import main

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> Path:
    """A directory with the output of one tiny run of every command (each compiles once)."""
    root = tmp_path_factory.mktemp("strict_json")
    runs = {
        "paper": ["paper", "--out", str(root / "paper"), "--cases", "nominal",
                  "--controllers", "ctm", "--duration", "0.3", "--transient", "0.1",
                  "--no-figures"],
        # no run diverges in 0.3 s: a constant divergence output, whose Sobol' indices are
        # undefined; 16 rows leave the outer quantile intervals open
        "sweep": ["sweep", str(SWEEPS / "smoke.toml"), "--out", str(root / "sweep"), "--quiet",
                  "--set", "n=16", "--set", "duration=0.3", "--set", "transient=0.1",
                  "--set", 'controllers=["ctm"]', "--set", "worst_k=0"],
        "report": ["report", str(root / "sweep")],
        "tune": ["tune", str(SWEEPS / "tune_smoke.toml"), "--out", str(root / "tune"),
                 "--quiet", "--no-evaluate", "--set", "stages.0.steps=2"],
        "falsify": ["falsify", str(SWEEPS / "falsify_smoke.toml"), "--out",
                    str(root / "falsify"), "--quiet", "--set", 'falsify.methods=["random"]',
                    "--set", "falsify.budget=16", "--set", "falsify.trials=1"],
        "bench": ["bench", "--sections", "numpy", "--controllers", "ctm", "--dtypes", "float32",
                  "--integrators", "semi_implicit_euler", "--batches", "4", "--devices", "1",
                  "--steps", "20", "--repeats", "1", "--json", str(root / "bench.json")],
    }  # fmt: skip
    for name, argv in runs.items():
        assert main(["--no-cache", *argv]) == 0, name
    return root


def test_every_written_json_file_is_strict(outputs):
    files = sorted(outputs.rglob("*.json"))
    names = {str(p.relative_to(outputs)) for p in files}
    for want in ("paper/metrics.json", "sweep/manifest.json", "sweep/summary.json",
                 "sweep/report/stats.json", "tune/manifest.json", "tune/tuned_gains.json",
                 "falsify/manifest.json", "falsify/summary.json", "bench.json"):  # fmt: skip
        assert want in names, f"{want} was not written (got {sorted(names)})"
    bad = []
    for path in files:
        try:
            jsonio.loads(path.read_text())
        except ValueError as e:
            bad.append(f"{path.relative_to(outputs)}: {e}")
    assert not bad, "\n".join(bad)


def test_undefined_statistics_are_null_with_their_reason(outputs):
    st = json.loads((outputs / "sweep" / "report" / "stats.json").read_text())
    diverged = st["sobol"]["ctm"]["diverged"]
    assert diverged["_variance"] == 0 and "zero variance" in diverged["_note"]
    assert all(diverged[f]["S1"] is None for f in st["sobol_factors"])
    q99 = st["quantiles"]["ctm"]["rms_force_error"][-1]
    assert q99["hi"] is None and "hi: +inf" in q99["note"]
    q50 = st["quantiles"]["ctm"]["rms_force_error"][2]
    assert "note" not in q50 and None not in q50.values()


def test_to_strict_turns_non_finite_values_into_null_and_arrays_into_lists():
    obj = {
        "nan": math.nan,
        "inf": (np.float32(np.inf), -math.inf, 1.5),
        "nested": [{"a": np.array([1.0, np.nan])}, np.int64(3), np.bool_(True)],
        "jax": jnp.array([[0.5, jnp.inf]]),
        "scalar": jnp.float32(2.0),
        "plain": ["s", None, 7, False],
    }
    want = {
        "nan": None,
        "inf": [None, None, 1.5],
        "nested": [{"a": [1.0, None]}, 3, True],
        "jax": [[0.5, None]],
        "scalar": 2.0,
        "plain": ["s", None, 7, False],
    }
    got = jsonio.to_strict(obj)
    assert got == want
    assert type(got["nested"][1]) is int and type(got["nested"][2]) is bool
    assert jsonio.loads(jsonio.dumps(obj)) == want
    with pytest.raises(ValueError, match="NaN"):
        jsonio.loads('{"x": NaN}')
    with pytest.raises(ValueError, match="-Infinity"):
        jsonio.loads("[-Infinity]")
    back = jsonio.nan_for_null({"a": [None, 1.0], "b": None})
    assert math.isnan(back["a"][0]) and back["a"][1] == 1.0 and math.isnan(back["b"])


def test_dump_json_writes_strict_text_atomically(tmp_path):
    path = tmp_path / "sub" / "x.json"
    jsonio.dump_json(path, {"b": np.nan, "a": [np.inf]}, sort_keys=True)
    assert path.read_text() == '{\n  "a": [\n    null\n  ],\n  "b": null\n}\n'
    assert [p.name for p in path.parent.iterdir()] == ["x.json"]  # no temporary file left
    with pytest.raises(TypeError):
        jsonio.dumps({"x": object()})
