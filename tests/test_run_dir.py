"""Output directories know what they hold: each command refuses another command's directory,
its own kind's run without --resume / --overwrite, and `anfc report` names the command that
reads a directory it cannot. Every directory here is written by hand and every refusal comes
before anything compiles, so no simulation runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from anfc_jax import cli, run_dir

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"

# the files of each kind as the commands wrote them before the marker existed
LEGACY = {
    "sweep": {"manifest.json": {"format_version": 1, "config": {"format": "parquet"},
                                "config_hash": "ab", "n_chunks": 3}, "chunks/": None},
    "tune": {"manifest.json": {"config": {}, "config_hash": "cd", "overrides": [],
                               "version": "0.1"}, "checkpoint.npz": b"x"},
    "falsify": {"manifest.json": {"format_version": 1, "kind": "falsify", "config": {}}},
    "margin": {"margin.json": {"alpha_margin": 0.5}},
    "probability": {"probability.json": {"p": 0.01}},
    "compare": {"manifest.json": {"entries": ["anfc"], "parts": ["paper"], "settings": {}},
                "parts/": None},
    "paper": {"metrics.csv": b"case,controller\n", "metrics.json": []},
}  # fmt: skip

# each command's argv (without --out DIR); its kind
COMMANDS = {
    "sweep": ["sweep", str(SWEEPS / "smoke.toml")],
    "tune": ["tune", str(SWEEPS / "tune_smoke.toml")],
    "falsify": ["falsify", str(SWEEPS / "falsify_smoke.toml")],
    "margin": ["falsify", str(SWEEPS / "falsify_smoke.toml"), "--margin"],
    "probability": ["falsify", str(SWEEPS / "falsify_smoke.toml"), "--probability"],
    "compare": ["compare", "--parts", "paper"],
    "paper": ["paper", "--cases", "nominal"],
}


def write_legacy(root: Path, kind: str) -> dict[str, bytes]:
    """A directory of `kind` as written before the marker; returns {name: bytes} of its files."""
    for name, body in LEGACY[kind].items():
        if name.endswith("/"):
            (root / name).mkdir(parents=True)
            continue
        root.mkdir(parents=True, exist_ok=True)
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        (root / name).write_bytes(data)
    return snapshot(root)


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def run(capsys, argv: list[str]) -> tuple[int, str]:
    rc = cli.main(["--no-cache", *argv])
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) <= 1, err
    return rc, err


@pytest.mark.parametrize("kind", list(LEGACY))
def test_a_directory_from_before_the_marker_is_recognised_by_its_files(tmp_path, kind):
    write_legacy(tmp_path / "d", kind)
    found = run_dir.describe(tmp_path / "d")
    assert found is not None and found.kind == kind
    assert found.command == run_dir.KINDS[kind].command


def test_tune_over_an_existing_tuning_run_without_resume_is_refused(tmp_path, capsys):
    d = tmp_path / "t"
    before = write_legacy(d, "tune")
    rc, err = run(capsys, [*COMMANDS["tune"], "--out", str(d)])
    assert rc == 2
    assert err == (
        f"anfc tune: error: {d} already holds a tuning run (checkpoint.npz, written by anfc "
        "tune): pass --resume to continue it or --overwrite to replace it, or choose another --out"
    )
    assert snapshot(d) == before


@pytest.mark.parametrize(
    ("argv", "command"),
    [(COMMANDS["tune"], "anfc tune"), ([*COMMANDS["tune"], "--resume"], "anfc tune"),
     (["compare", "--resume"], "anfc compare"),
     ([*COMMANDS["tune"], "--overwrite"], "anfc tune")],
    ids=["tune", "tune-resume", "compare-resume", "tune-overwrite"],
)  # fmt: skip
def test_a_sweeps_directory_is_refused_and_left_as_it_was(tmp_path, capsys, argv, command):
    d = tmp_path / "s"
    before = write_legacy(d, "sweep")
    rc, err = run(capsys, [*argv, "--out", str(d)])
    assert rc == 2
    assert err.endswith(
        f"error: {d} holds a sweep (manifest.json, written by anfc sweep); {command} writes its "
        "own directory: choose another --out"
    ), err
    assert snapshot(d) == before


@pytest.mark.parametrize(
    ("kind", "says"),
    [("falsify", "a falsify search (manifest.json, written by anfc falsify): anfc falsify "
                 "writes its report there (report.md)"),
     ("compare", "a comparison (manifest.json, written by anfc compare): anfc compare writes "
                 "its report there (table.md)"),
     ("tune", "a tuning run (checkpoint.npz, written by anfc tune): anfc tune writes its "
              "report there (evaluation.md)")],
)  # fmt: skip
def test_report_names_the_command_that_reads_the_directory(tmp_path, capsys, kind, says):
    d = tmp_path / kind
    before = write_legacy(d, kind)
    rc, err = run(capsys, ["report", str(d)])
    assert rc == 2
    assert err == f"anfc report: error: {d} holds {says}; anfc report reads a sweep's directory"
    assert snapshot(d) == before


@pytest.mark.parametrize("kind", list(COMMANDS))
def test_every_command_refuses_another_commands_marked_directory(tmp_path, capsys, kind):
    other = "paper" if kind == "sweep" else "sweep"
    d = tmp_path / "d"
    run_dir.claim(d, other)
    (d / "results.json").write_text("{}")  # a run, not just a marker
    before = snapshot(d)
    rc, err = run(capsys, [*COMMANDS[kind], "--out", str(d)])
    k, o = run_dir.KINDS[kind], run_dir.KINDS[other]
    assert rc == 2
    assert err.endswith(
        f"error: {d} holds {o.what} (anfc-run.json, written by {o.command}); {k.command} writes "
        "its own directory: choose another --out"
    ), err
    assert snapshot(d) == before


@pytest.mark.parametrize("kind", list(COMMANDS))
def test_every_command_refuses_its_own_run_without_resume_or_overwrite(tmp_path, capsys, kind):
    d = tmp_path / "d"
    before = write_legacy(d, kind)
    rc, err = run(capsys, [*COMMANDS[kind], "--out", str(d)])
    k = run_dir.KINDS[kind]
    hint = "--resume to continue it or " if k.resumable else ""
    assert rc == 2
    assert f"error: {d} already holds {k.what} (" in err, err
    assert err.endswith(f"pass {hint}--overwrite to replace it, or choose another --out"), err
    assert snapshot(d) == before


@pytest.mark.parametrize("flag", ["--overwrite", "--resume", None])
def test_a_directory_of_other_files_is_never_touched(tmp_path, capsys, flag):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep me")
    argv = [*COMMANDS["tune"], "--out", str(d)] + ([flag] if flag else [])
    rc, err = run(capsys, argv)
    assert rc == 2
    assert err == (
        f"anfc tune: error: {d} is not empty and holds no anfc run (no anfc-run.json, nor the "
        "files of one); anfc tune writes its own directory: choose another --out"
    )
    assert snapshot(d) == {"notes.txt": b"keep me"}


def test_resume_and_overwrite_together_are_refused(tmp_path, capsys):
    rc, err = run(capsys, [*COMMANDS["compare"], "--out", str(tmp_path / "c"), "--resume",
                           "--overwrite"])  # fmt: skip
    assert rc == 2 and err == "anfc compare: error: --resume and --overwrite: choose one"


def test_overwrite_empties_its_own_kind_and_writes_a_new_marker(tmp_path):
    d = tmp_path / "t"
    write_legacy(d, "tune")
    (d / "figures").mkdir()
    (d / "figures" / "a.png").write_bytes(b"png")
    run_dir.set_command_line(["anfc", "tune", "x.toml", "--out", str(d), "--overwrite"])
    try:
        assert run_dir.claim(d, "tune", overwrite=True) is False
    finally:
        run_dir.set_command_line(None)
    assert sorted(p.name for p in d.iterdir()) == ["anfc-run.json"]
    marker = json.loads((d / "anfc-run.json").read_text())
    import anfc_jax

    assert marker["kind"] == "tune" and marker["command"] == "anfc tune"
    assert marker["package_version"] == anfc_jax.__version__
    assert marker["argv"][-1] == "--overwrite" and marker["created"].endswith("+00:00")


def test_resume_of_an_old_run_adds_the_marker_and_keeps_the_files(tmp_path):
    d = tmp_path / "s"
    before = write_legacy(d, "sweep")
    assert run_dir.claim(d, "sweep", resume=True) is True
    after = snapshot(d)
    assert json.loads(after.pop("anfc-run.json"))["kind"] == "sweep"
    assert after == before


@pytest.mark.parametrize("state", ["missing", "empty", "marker only"])
def test_a_new_empty_or_marker_only_directory_is_accepted(tmp_path, state):
    d = tmp_path / "d"
    if state != "missing":
        d.mkdir()
    if state == "marker only":  # a run that stopped before writing anything, of another kind
        run_dir.claim(d, "paper")
    assert run_dir.claim(d, "sweep") is False
    assert json.loads((d / "anfc-run.json").read_text())["kind"] == "sweep"


def test_a_marker_of_a_kind_this_version_does_not_know_is_named_from_the_marker(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "anfc-run.json").write_text(json.dumps({"kind": "identify", "command": "anfc identify"}))
    (d / "model.json").write_text("{}")
    with pytest.raises(ValueError) as e:
        run_dir.claim(d, "compare")
    assert str(e.value) == (
        f"{d} holds an identify run (anfc-run.json, written by anfc identify); anfc compare "
        "writes its own directory: choose another --out"
    )


@pytest.mark.parametrize("kind", ["sweep", "tune", "falsify", "compare"])
def test_resume_into_another_commands_directory_names_it(tmp_path, capsys, kind):
    d = tmp_path / "p"
    before = write_legacy(d, "paper")
    rc, err = run(capsys, [*COMMANDS[kind], "--resume", "--out", str(d)])
    assert rc == 2
    assert err.endswith(
        f"error: {d} holds a paper study (metrics.json, written by anfc paper); "
        f"{run_dir.KINDS[kind].command} writes its own directory: choose another --out"
    ), err
    assert snapshot(d) == before


def test_discard_deletes_a_run_and_refuses_other_files(tmp_path):
    run = tmp_path / "work" / "mc"
    write_legacy(run, "sweep")
    run_dir.discard(run)
    assert not run.exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match=rf"^{mine} is not empty and holds no anfc run"):
        run_dir.discard(mine)
    assert (mine / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize(
    ("manifest", "says"),
    [('{"n_chunks": 1}', "no config, controllers, varied, config_hash, package_version, "
                         "jax_version"),
     ('{"n_chunks": 1, "config": {}, "controllers": [], "varied": [], "config_hash": "x", '
      '"package_version": "0", "jax_version": "0"}', "no config.format"),
     ("{not json", "is not JSON")],
    ids=["keys", "format", "json"],
)  # fmt: skip
def test_report_on_a_manifest_that_is_no_sweeps_is_one_line(tmp_path, capsys, manifest, says):
    """A directory that looks like a sweep (its manifest.json) but whose manifest a report cannot
    read: one line naming the file and what is missing, never a KeyError."""
    d = tmp_path / "odd"
    d.mkdir()
    (d / "manifest.json").write_text(manifest)
    rc, err = run(capsys, ["report", str(d)])
    assert rc == 2  # `run` checks: one line, no traceback
    assert err.startswith(f"anfc report: error: {d / 'manifest.json'} ") and says in err, err
