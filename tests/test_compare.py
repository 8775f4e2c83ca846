"""`anfc compare` end to end on a tiny size: two controllers, two paper cases, four Monte Carlo
plants, a worst-case search of 8 simulations; resume, strict JSON and one-line user errors."""

from __future__ import annotations

import dataclasses
import json

import pytest

from anfc_jax import cli
from anfc_jax.compare import parse_entries, parse_entry
from anfc_jax.compare import parts as compare_parts
from anfc_jax.controllers import registry

TINY = [
    "--controllers", "anfc,ctm:default", "--cases", "nominal,mass", "--duration", "0.5",
    "--mc-config", "sweeps/smoke.toml", "--mc-plants", "4",
    "--worst-config", "sweeps/falsify_smoke.toml", "--budget", "8", "--trials", "1",
    "--set", "worst.falsify.screen=4", "--set", "worst.falsify.popsize=4", "--quiet",
]  # fmt: skip


def _strict(text: str) -> dict:
    def refuse(c: str) -> None:
        raise ValueError(f"not strict JSON: {c}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, request):
    """One tiny comparison, run once for the module (the cwd is the repository root)."""
    out = tmp_path_factory.mktemp("cmp") / "out"
    mp = pytest.MonkeyPatch()
    mp.chdir(request.config.rootpath)
    assert cli.main(["--no-cache", "compare", "--out", str(out), *TINY]) == 0
    yield out, mp
    mp.undo()


def test_writes_table_results_and_figures(tiny):
    out, _ = tiny
    doc = _strict((out / "results.json").read_text())
    assert list(doc["controllers"]) == ["anfc", "ctm:default"]
    assert set(doc["paper_cases"]["anfc"]) == {"nominal", "mass"}
    nominal = doc["paper_cases"]["anfc"]["nominal"]
    assert 0 < nominal["rms_position_error"] < 0.01 and not nominal["diverged"]
    for label in ("anfc", "ctm:default"):
        s = doc["monte_carlo"]["controllers"][label]["success"]
        assert s["n"] == 4 and 0 <= s["lo"] <= s["rate"] <= s["hi"] <= 1
        assert isinstance(doc["worst_case"][label]["worst_value"], float)
    table = (out / "table.md").read_text().splitlines()
    assert table[0].startswith("| controller | knows | nominal | mass | MC success %")
    assert len(table) == 4 and table[3].startswith("| ctm:default | nominal model |")
    for fig in ("paper_errors", "mc_success", "worst_margin"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 0
    assert len(list((out / "parts").glob("*/*.json"))) == 6


def test_resume_reads_back_without_computing(tiny, monkeypatch):
    out, _ = tiny
    stored = {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*/*.json")}
    table = (out / "table.md").read_text()

    def refuse(*a, **k):
        raise AssertionError("a finished result was computed again")

    for part in ("PaperPart", "MonteCarloPart", "WorstPart"):
        monkeypatch.setattr(getattr(compare_parts, part), "run", refuse)
    assert cli.main(["--no-cache", "compare", "--out", str(out), *TINY, "--resume"]) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*/*.json")} == stored
    assert (out / "table.md").read_text() == table


def test_resume_refuses_changed_settings_and_new_dir_refuses_old(tiny, tmp_path, capsys):
    out, _ = tiny
    changed = [*TINY, "--budget", "9"]
    assert cli.main(["--no-cache", "compare", "--out", str(out), *changed, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "other settings" in err and "worst" in err
    assert cli.main(["--no-cache", "compare", "--out", str(out), *TINY]) == 2
    assert "pass --resume" in capsys.readouterr().err
    missing = tmp_path / "nothing"
    assert cli.main(["--no-cache", "compare", "--out", str(missing), *TINY, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(missing) in err and "does not exist" in err


def test_bad_controller_is_one_line_listing_the_known(tmp_path, capsys):
    rc = cli.main(["compare", "--out", str(tmp_path / "o"), "--controllers", "anfc,nosuch"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "'nosuch' is unknown" in err and "anfc, ctm" in err and "slotine_li" in err
    assert not (tmp_path / "o").exists()


def test_entry_specs():
    robust, own = parse_entries(["anfc:robust", "ctm"])
    assert (robust.label, robust.kind.name, robust.gains_ref) == ("anfc:robust", "anfc", "robust")
    assert own.gains_ref == own.kind.default_preset
    with pytest.raises(ValueError, match="neither a preset of 'anfc'"):
        parse_entry("anfc:bogus")
    with pytest.raises(ValueError, match="twice"):
        parse_entries("anfc,anfc")
    ctm = registry.get("ctm")
    (obj,) = parse_entries([ctm])  # a controller object is an entry like its name
    assert obj.kind is ctm and obj.label == "ctm"
    clash = dataclasses.replace(ctm)  # another object under a taken name
    with pytest.raises(ValueError, match="is taken, by"):
        parse_entry(clash)


def test_set_needs_a_part_prefix(tmp_path, capsys):
    rc = cli.main(["compare", "--out", str(tmp_path / "o"), "--set", "n=3"])
    assert rc == 2 and "mc. (the sweep config) or worst." in capsys.readouterr().err


def test_plugin_import_string_with_and_without_preset(tmp_path, monkeypatch):
    (tmp_path / "cmp_plugin_mod.py").write_text(
        "import dataclasses\n"
        "from anfc_jax.controllers import PidForceGains, pytree_dataclass, registry\n"
        "_pd = registry.get('pid_force')\n"
        "@pytree_dataclass\n"
        "class CmpGains(PidForceGains):\n"
        "    pass\n"
        "KIND = dataclasses.replace(_pd, name='cmp_plugin_pd', gains_cls=CmpGains,\n"
        "    presets={k: (lambda k=k: CmpGains(**{f.name: getattr(_pd.preset(k), f.name)\n"
        "                                         for f in dataclasses.fields(CmpGains)}))\n"
        "             for k in _pd.presets})\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    plain, tuned = parse_entries("cmp_plugin_mod:KIND,cmp_plugin_mod:KIND:tuned")
    assert (plain.controller, plain.kind.name, plain.gains_ref) == (
        "cmp_plugin_mod:KIND", "cmp_plugin_pd", "default")  # fmt: skip
    assert (tuned.label, tuned.controller, tuned.gains_ref) == (
        "cmp_plugin_mod:KIND:tuned", "cmp_plugin_mod:KIND", "tuned")  # fmt: skip
