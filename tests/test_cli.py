"""The `anfc` command: help texts and a tiny `anfc paper` run that writes table and figures."""

from __future__ import annotations

import csv
import json

import pytest

from anfc_jax import cli


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert "paper" in out and "--cache-dir" in out
    with pytest.raises(SystemExit):
        cli.main(["paper", "--help"])
    out = capsys.readouterr().out
    for opt in (
        "--out",
        "--gains",
        "--cases",
        "--controllers",
        "--dt",
        "--duration",
        "--transient",
        "--integrator",
        "--dtype",
        "--seed",
        "--no-figures",
    ):
        assert opt in out


def test_paper_command_writes_table_and_figures(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(
        [
            "--cache-dir",
            str(tmp_path / "cache"),
            "paper",
            "--out",
            str(out),
            "--cases",
            "nominal",
            "mass",
            "--controllers",
            "anfc",
            "ctm",
            "--duration",
            "0.3",
            "--transient",
            "0.1",
        ]
    )
    assert rc == 0
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["case"], r["controller"]) for r in rows] == [
        ("nominal", "anfc"),
        ("mass", "anfc"),
        ("nominal", "ctm"),
        ("mass", "ctm"),
    ]
    data = json.loads((out / "metrics.json").read_text())
    assert set(data[0]) >= {"rms_position_error", "rms_force_error", "diverged", "peak_torque"}
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert "mass_anfc.png" in figs and "nominal_comparison.png" in figs
    assert (out / "figures" / "mass_ctm.png").stat().st_size > 10_000
    assert "| mass | ctm |" in capsys.readouterr().out
    assert json.loads((out / "anfc-run.json").read_text())["kind"] == "paper"
    # a second study into the same --out is refused before it simulates; --overwrite replaces it
    again = ["--no-cache", "paper", "--out", str(out), "--cases", "nominal", "mass",
             "--controllers", "ctm", "--duration", "0.3", "--transient", "0.1",
             "--no-figures"]  # fmt: skip
    assert cli.main(again) == 2
    captured = capsys.readouterr()
    assert not captured.out and captured.err.strip() == (
        f"anfc paper: error: {out} already holds a paper study (anfc-run.json, written by anfc "
        "paper): pass --overwrite to replace it, or choose another --out"
    )
    assert cli.main([*again, "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["anfc-run.json", "metrics.csv", "metrics.json"]
    assert [r["controller"] for r in json.loads((out / "metrics.json").read_text())] == ["ctm"] * 2


def test_paper_command_rejects_bad_gains_file(tmp_path, capsys):
    bad = tmp_path / "g.json"
    bad.write_text(json.dumps({"controller": "anfc", "Kay": [1, 2, 3]}))
    rc = cli.main(["--no-cache", "paper", "--out", str(tmp_path / "o"), "--gains", str(bad)])
    assert rc == 2 and "gains.Kay" in capsys.readouterr().err


def test_host_devices_flag_is_set_once_and_respects_the_user(monkeypatch):
    """White-box: `xla_flags._backends_initialised` is stubbed False, the state of a process
    whose JAX backend has not started (this test process's has), the only one in which the
    flag may change."""
    from anfc_jax import xla_flags

    monkeypatch.setattr(xla_flags, "_backends_initialised", lambda: False)
    monkeypatch.setattr(xla_flags, "_HOST_ADDED", None)  # restored after the test
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert cli.configure_host_devices(4)
    import os

    flags = os.environ["XLA_FLAGS"]
    assert flags.startswith("--xla_dump_to=/tmp/x ")
    assert "--xla_force_host_platform_device_count=4" in flags
    assert "--xla_cpu_multi_thread_eigen=false" in flags
    assert not cli.configure_host_devices(2)  # the device count already set wins
    assert os.environ["XLA_FLAGS"] == flags
    monkeypatch.delenv("XLA_FLAGS")
    assert not cli.configure_host_devices(1) and "XLA_FLAGS" not in os.environ
    with pytest.raises(SystemExit, match="--host-devices"):
        cli.main(["--host-devices", "0", "paper"])


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["paper", "--gains", "{bad}", "--duration", "0.1"], "gains file"),
        (["paper", "--out", "/proc/anfc-no-such/out", "--duration", "0.1"], "--out"),
        (["sweep", "{missing}", "--out", "{tmp}/s"], "missing.toml"),
        (["tune", "{missing}", "--out", "{tmp}/t"], "missing.toml"),
        (["falsify", "{missing}", "--out", "{tmp}/f"], "missing.toml"),
        (["report", "{tmp}/no-sweep-here"], "no-sweep-here"),
        (["bench", "--sections", "bogus"], "--sections"),
    ],
)
def test_every_subcommand_ends_a_user_error_in_one_line(tmp_path, capsys, argv, names):
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": [1, 2')  # malformed JSON
    subs = {"{bad}": str(bad), "{missing}": str(tmp_path / "missing.toml"), "{tmp}": str(tmp_path)}
    argv = [subs.get(a, a) for a in argv]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc = cli.main(["--no-cache", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"anfc {argv[0]}: error: ") and names in err
