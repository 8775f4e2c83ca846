"""Sweeps across processes and devices, in subprocesses: forced host devices, kill -9 then
--resume, and a 2-process jax.distributed run must all give the single-process rows, bitwise.

The subprocesses share one persistent compilation cache (a temporary directory); only the ANFC
is swept here to halve compilation (two controllers per chunk are covered in test_sweep_run).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from tolerances import METRIC_UNITS, assert_metrics_close

from anfc_jax.sweep.run import run_sweep
from anfc_jax.sweep.store import read_table

CONFIG = """
n = 24
seed = 7
chunk_size = 8
tile = 8
duration = 0.3
dt = 1e-3
transient = 0.1
controllers = ["anfc"]
report = false

[space]
"surface.stiffness" = { dist = "uniform", low = 2000.0, high = 20000.0 }
mass_factor = { dist = "uniform", low = 0.5, high = 3.0 }
noise = { dist = "uniform", low = 0.0, high = 0.2 }
change_time = { dist = "uniform", low = 0.05, high = 0.25 }
"""
TIMEOUT = 400  # s, per subprocess (compilation dominates; generous for a loaded machine)

# Runs the CLI with a chunk write that then sleeps, so that a kill lands between chunks.
SLOW_CLI = """
import sys, time
import anfc_jax.sweep.store as st
orig = st.SweepStore.write_chunk
def slow(self, *a, **k):
    orig(self, *a, **k)
    time.sleep(120)
st.SweepStore.write_chunk = slow
from anfc_jax.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("procs")
    cfg = root / "sweep.toml"
    cfg.write_text(CONFIG)
    run_sweep(cfg, root / "reference")
    return root, cfg, read_table(root / "reference" / "results.parquet")


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(JAX_PLATFORMS="cpu", **extra)
    return env


def _cli(root, *args: str) -> list[str]:
    return [sys.executable, "-m", "anfc_jax.cli", "--cache-dir", str(root / "cache"), *args]


def _check(proc: subprocess.CompletedProcess | subprocess.Popen, out: str = "") -> None:
    assert proc.returncode == 0, out


def assert_same_rows(ref: dict, got: dict) -> None:
    assert sorted(ref) == sorted(got)
    for k in ref:
        if ref[k].dtype.kind == "f":
            assert np.array_equal(ref[k], got[k], equal_nan=True), k
        else:
            assert (ref[k] == got[k]).all(), k


def test_kill_9_then_resume_gives_exactly_the_uninterrupted_rows(setup):
    root, cfg, ref = setup
    out = root / "killed"
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            SLOW_CLI,
            "--cache-dir",
            str(root / "cache"),
            "sweep",
            str(cfg),
            "--out",
            str(out),
            "--quiet",
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    first = out / "chunks" / "chunk-000000.parquet"
    t0 = time.monotonic()
    while not first.exists():
        assert p.poll() is None, p.stdout.read()
        assert time.monotonic() - t0 < TIMEOUT, "no chunk written"
        time.sleep(0.1)
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    p.stdout.close()
    assert p.returncode == -signal.SIGKILL
    done = sorted(x.name for x in (out / "chunks").glob("chunk-*"))
    assert done == ["chunk-000000.parquet"] and not (out / "results.parquet").exists()
    # a torn temporary file, as a kill during a write would leave
    torn = out / "chunks" / ".tmp-p0-torn"
    torn.write_bytes(b"PAR1 partial")

    r = subprocess.run(
        _cli(root, "sweep", str(cfg), "--out", str(out), "--quiet"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert r.returncode == 2 and "pass --resume" in r.stderr
    r = subprocess.run(
        _cli(root, "sweep", str(cfg), "--out", str(out), "--resume", "--quiet"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    _check(r, r.stdout + r.stderr)
    assert not torn.exists()
    assert json.loads((out / "summary.json").read_text())["resumed"] is True
    assert_same_rows(ref, read_table(out / "results.parquet"))


def test_four_forced_host_devices_give_the_same_rows(setup):
    root, cfg, ref = setup
    out = root / "four"
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    r = subprocess.run(
        _cli(root, "sweep", str(cfg), "--out", str(out), "--quiet"),
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    _check(r, r.stdout + r.stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["devices_per_process"] == 4 and summary["compiled_batch"] == 32
    assert_same_rows(ref, read_table(out / "results.parquet"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_distributed_run_gives_the_same_rows(setup):
    root, cfg, ref = setup
    out = root / "dist"
    addr = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            _cli(
                root,
                "sweep",
                str(cfg),
                "--out",
                str(out),
                "--quiet",
                "--coordinator",
                addr,
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ),
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in (1, 0)
    ]
    logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    for p, log in zip(procs, logs, strict=True):
        _check(p, log)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"] == 2
    # process 0 computed chunks 0 and 2 (16 rows), process 1 chunk 1
    assert summary["rows_computed_this_run_by_process_0"] == 16
    assert_same_rows(ref, read_table(out / "results.parquet"))


def test_sweep_with_fusion_off_gives_the_same_rows_to_rounding(setup):
    # XLA:CPU multi-output fusion off (ANFC_XLA_FUSION=0): another compiled program, the same
    # closed loop; float32 rounding differs, and 300 noisy closed-loop steps amplify it to a
    # few 1e-4 relative in the peak errors (measured), nothing more
    root, cfg, ref = setup
    out = root / "nofusion"
    r = subprocess.run(
        _cli(root, "--host-devices", "1", "sweep", str(cfg), "--out", str(out), "--quiet"),
        env=_env(ANFC_XLA_FUSION="0"),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    _check(r, r.stdout + r.stderr)
    got = read_table(out / "results.parquet")
    assert sorted(ref) == sorted(got)
    for k in ref:
        if k in METRIC_UNITS:  # each metric's floor in its unit, plus the rounding above
            assert_metrics_close(got[k], ref[k], k, rtol=5e-3)
        elif ref[k].dtype.kind == "f":  # the other float columns are O(1) derived values
            np.testing.assert_allclose(got[k], ref[k], rtol=5e-3, atol=1e-5, err_msg=k)
        else:
            assert (ref[k] == got[k]).all(), k
