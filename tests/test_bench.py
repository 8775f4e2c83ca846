"""`anfc bench` at tiny sizes: a well-formed table and JSON (nothing is asserted about speed)."""

from __future__ import annotations

import argparse
import json
import os
import re

import jax
import pytest

from anfc_jax import bench
from anfc_jax.cli import build_parser, main

REQUIRED = ("controller", "dtype", "integrator", "batch", "devices", "steps", "steps_per_s",
            "compile_s")  # fmt: skip


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["bench", *argv])


def test_default_plan_covers_the_whole_matrix(monkeypatch):
    monkeypatch.setattr(bench.bench_worker, "all_devices", lambda: 2)
    specs = bench.plan(_args())
    kinds = [s["kind"] for s in specs]
    assert set(kinds) == set(bench.SECTIONS)
    rows = [r for s in specs if s["kind"] == "throughput" for r in s["rows"]]
    keys = ("controller", "dtype", "integrator", "batch", "devices")
    combos = {tuple(r[k] for k in keys) for r in rows}
    for c in ("anfc", "ctm"):
        for d in ("float32", "float64"):
            for i in ("semi_implicit_euler", "rk4"):
                for b in (1, 256, 4096, 16384):
                    assert (c, d, i, b, 1) in combos
                    # batch 1 cannot be split over two devices: that row is left out
                    assert ((c, d, i, b, 2) in combos) == (b > 1)
    # the headline row runs the full 10 s horizon; bigger batches run shorter ones
    head = [r for r in rows if (r["controller"], r["dtype"], r["integrator"], r["batch"])
            == ("anfc", "float32", "semi_implicit_euler", 4096)]  # fmt: skip
    assert head and all(r["steps"] == 10_000 for r in head)
    big = [r for r in rows if r["batch"] == 16384]
    assert all(100 <= r["steps"] < 10_000 for r in big)
    memory = [s for s in specs if s["kind"] == "memory"]
    assert {(s["mode"], s["steps"]) for s in memory} == {
        (m, n) for m in ("forward", "grad", "grad_remat", "grad_segment") for n in (2000, 10_000)
    }


def test_bad_section_is_refused(capsys):
    assert main(["bench", "--sections", "throughput,warp"]) == 2
    assert "--sections 'warp' is unknown" in capsys.readouterr().err


def test_table_format_and_speedup():
    rows = [
        {"kind": "numpy", "controller": "anfc", "dtype": "float32", "batch": 8, "devices": 1,
         "integrator": "semi_implicit_euler", "steps": 10, "steps_per_s": 2.0e5},
        {"kind": "throughput", "controller": "anfc", "dtype": "float32", "batch": 8, "devices": 1,
         "integrator": "semi_implicit_euler", "steps": 10, "steps_per_s": 3.0e6, "compile_s": 1.5},
    ]  # fmt: skip
    bench.add_speedups(rows)
    assert rows[1]["vs_numpy"] == pytest.approx(15.0)
    lines = bench.format_table(rows).splitlines()
    assert lines[0].split() == list(bench.COLUMNS)
    assert "3.000 M" in lines[3] and "15.0x" in lines[3]


def test_tiny_run_writes_a_well_formed_table_and_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main([
        "--no-cache", "bench", "--sections", "throughput,numpy", "--controllers", "ctm",
        "--dtypes", "float32", "--integrators", "semi_implicit_euler", "--batches", "4",
        "--devices", "1", "--steps", "20", "--repeats", "1", "--json", str(out),
    ])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    header = [line for line in printed.splitlines() if line.startswith("tree")]
    assert header and header[0].split() == list(bench.COLUMNS)
    doc = json.loads(out.read_text())
    # the machine it ran on: this one (the worker is a child process on the same host)
    assert doc["machine"]["cores"] == os.cpu_count()
    assert doc["machine"]["platform"] == jax.default_backend()
    by_kind = {r["kind"]: r for r in doc["rows"]}
    assert set(by_kind) == {"throughput", "numpy"}
    row = by_kind["throughput"]
    for k in REQUIRED:
        assert k in row, k
    got = (row["controller"], row["dtype"], row["batch"], row["steps"])
    assert got == ("ctm", "float32", 4, 20)
    for r in by_kind.values():
        # a rate is the scenario-steps of the run over its measured time; with one repeat the
        # median time is the fastest, so the detail's "min" rate is the same number
        assert r["steps_per_s"] == pytest.approx(r["batch"] * r["steps"] / r["wall_s"], rel=1e-12)
        fastest = float(re.search(r"min ([0-9.]+) M/s", r["detail"]).group(1))
        assert fastest == pytest.approx(r["steps_per_s"] / 1e6, abs=0.006), r["detail"]
    assert row["vs_numpy"] == pytest.approx(row["steps_per_s"] / by_kind["numpy"]["steps_per_s"])
