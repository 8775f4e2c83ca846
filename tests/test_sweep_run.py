"""Running sweeps in-process: chunking invariance, divergence containment, storage, report.

Every sweep here has the same layout (0.3 s at 1 ms, tile 8, noisy), so the two controllers'
chunk functions are compiled once for the whole module (`anfc_jax.sweep.run` caches them).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.sweep.report import write_report
from anfc_jax.sweep.run import run_sweep
from anfc_jax.sweep.store import read_table, unreadable, write_table

SPACE = {
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 20000.0},
    "mass_factor": {"dist": "uniform", "low": 0.5, "high": 3.0},
    "noise": {"dist": "uniform", "low": 0.0, "high": 0.2},
    "change_time": {"dist": "uniform", "low": 0.05, "high": 0.25},
}
BASE = {
    "n": 24,
    "seed": 7,
    "chunk_size": 8,
    "tile": 8,
    "duration": 0.3,
    "dt": 1e-3,
    "transient": 0.1,
    "controllers": ["anfc", "ctm"],
    "report": False,
    "space": SPACE,
}


def tables_equal(a: dict, b: dict, rows=slice(None)) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k])[rows], np.asarray(b[k])[rows]
        if x.dtype.kind == "f":
            assert np.array_equal(x, y, equal_nan=True), k  # bitwise, inf included
        else:
            assert (x == y).all(), k


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "base"
    df = run_sweep({**BASE, "report": True, "worst_k": 1}, out)
    return out, df


def test_table_has_every_row_once_with_params_and_metrics(baseline):
    out, df = baseline
    assert len(df) == 2 * 24
    assert list(df["controller"].unique()) == ["anfc", "ctm"]
    for c in ("anfc", "ctm"):
        assert sorted(df[df["controller"] == c]["index"]) == list(range(24))
    for col in (*SPACE, *METRIC_NAMES, "success"):
        assert col in df.columns
    # the stored file is readable without this package, and equals the returned table
    import pandas as pd

    disk = pd.read_parquet(out / "results.parquet")
    pd.testing.assert_frame_equal(disk, df)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["n"] == 24 and len(manifest["config_hash"]) == 64
    assert manifest["package_version"] and manifest["jax_version"]
    assert json.loads((out / "anfc-run.json").read_text())["kind"] == "sweep"
    # success is "not diverged and below both default thresholds"
    ok = (~df["diverged"]) & (df["rms_force_error"] < 1.0) & (df["rms_position_error"] < 0.01)
    assert (ok == df["success"]).all()


def test_chunk_size_does_not_change_any_row(baseline, tmp_path):
    out, _ = baseline
    ref = read_table(out / "results.parquet")
    # chunk 5: same compiled batch (8), other chunk boundaries and a padded last chunk
    run_sweep({**BASE, "chunk_size": 5}, tmp_path / "c5")
    tables_equal(ref, read_table(tmp_path / "c5" / "results.parquet"))
    # chunk 16: a compiled batch of 16 rows = 2 tiles (ANFC only, to compile one function)
    run_sweep({**BASE, "chunk_size": 16, "controllers": ["anfc"]}, tmp_path / "c16")
    tables_equal(ref, read_table(tmp_path / "c16" / "results.parquet"), rows=slice(0, 24))


def test_diverging_scenario_leaves_its_neighbours_bitwise_identical(tmp_path):
    # the same 8 scenarios twice; only row 3's mass factor differs: 0.01 from t = 0.05 s makes
    # both controllers diverge within a few steps, 1.0 does not
    masses = [1.3, 0.8, 2.1, 0.01, 1.7, 2.6, 0.6, 1.1]
    space = {**SPACE, "mass_factor": {"grid": masses}, "change_time": 0.05}
    cfg = {**BASE, "n": 8, "space": space}
    bad = run_sweep(cfg, tmp_path / "bad")
    masses[3] = 1.0
    good = run_sweep(
        {**cfg, "space": {**space, "mass_factor": {"grid": masses}}}, tmp_path / "good"
    )
    for c in ("anfc", "ctm"):
        b = bad[bad["controller"] == c].reset_index(drop=True)
        g = good[good["controller"] == c].reset_index(drop=True)
        assert b.loc[3, "diverged"] and not g.loc[3, "diverged"]
        assert np.isinf(b.loc[3, "rms_force_error"]) and np.isfinite(b.loc[3, "divergence_time"])
        assert not b.loc[3, "success"]
        neighbours = [0, 1, 2, 4, 5, 6, 7]
        assert not b.loc[neighbours, "diverged"].any()
        cols = [*METRIC_NAMES, "surface.stiffness", "noise"]
        for col in cols:
            x, y = b.loc[neighbours, col].to_numpy(), g.loc[neighbours, col].to_numpy()
            assert np.array_equal(x, y), (c, col)
        assert np.isfinite(b.loc[neighbours, "rms_force_error"]).all()


def test_existing_directory_needs_resume_and_the_same_config(baseline, tmp_path):
    out, df = baseline
    with pytest.raises(ValueError, match="pass --resume"):
        run_sweep({**BASE, "report": True, "worst_k": 1}, out)
    with pytest.raises(ValueError, match=r"refusing to resume.*differing keys: seed"):
        run_sweep({**BASE, "report": True, "worst_k": 1}, out, resume=True, overrides=["seed=8"])
    # resuming a finished sweep computes nothing and returns the same table
    again = run_sweep({**BASE, "report": True, "worst_k": 1}, out, resume=True)
    assert again.equals(df)
    (tmp_path / "junk").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        run_sweep(BASE, tmp_path)


def test_resume_runs_a_truncated_chunk_again_with_a_one_line_warning(tmp_path, capsys):
    out = tmp_path / "torn"
    run_sweep({**BASE, "n": 16}, out)  # two chunks, the module's compiled batch
    ref = read_table(out / "results.parquet")
    chunk = out / "chunks" / "chunk-000001.parquet"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])  # torn from outside the atomic write
    assert unreadable(chunk) is not None
    capsys.readouterr()
    run_sweep({**BASE, "n": 16}, out, resume=True)
    warned = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warned) == 1, warned
    assert warned[0].startswith(f"anfc sweep: warning: {chunk} cannot be read (")
    assert warned[0].endswith("): running chunk 1 again")
    assert unreadable(chunk) is None
    tables_equal(ref, read_table(out / "results.parquet"))


@pytest.mark.parametrize("fmt", ["parquet", "npz"])
def test_reading_a_truncated_table_names_the_file(tmp_path, fmt):
    path = tmp_path / f"t.{fmt}"
    write_table(path, {"a": np.arange(100.0)}, fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"^{path} is not a complete {fmt} table \(.*\): "
                       "delete it and run again with --resume"):  # fmt: skip
        read_table(path)


def test_report_renders_with_stats_plots_and_worst_series(baseline):
    out, df = baseline
    md = (out / "report" / "report.md").read_text()
    for png in ("ecdf.png", "factors.png", "failure_map.png"):
        assert (out / "report" / png).stat().st_size > 1000
        assert f"]({png})" in md
    stats = json.loads((out / "report" / "stats.json").read_text())["controllers"]
    for c in ("anfc", "ctm"):
        rows = df[df["controller"] == c]
        assert stats[c]["success_rate"] == pytest.approx(rows["success"].mean())
        assert stats[c]["divergence_rate"] == pytest.approx(rows["diverged"].mean())
        assert stats[c]["rms_force_error"]["q50"] == pytest.approx(
            float(np.quantile(rows["rms_force_error"], 0.5, method="inverted_cdf"))
        )
        assert f"| {c} | 24 | {100 * rows['success'].mean():.2f}% |" in md
    # the worst row per controller, re-simulated with its time series
    with np.load(out / "worst" / "anfc.npz") as z:
        rows = df[df["controller"] == "anfc"]
        assert z["index"][0] == rows.loc[rows["rms_force_error"].idxmax(), "index"]
        assert z["f_e"].shape == (1, 300) and z["t"].shape == (300,)
    # `anfc report DIR` on a directory without finished results fails with a clear message
    from anfc_jax.cli import main

    assert main(["--no-cache", "report", str(out / "worst")]) == 2
    with pytest.raises(ValueError, match="no manifest"):
        write_report(out / "worst")
