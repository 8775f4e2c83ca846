"""`anfc compare` end to end on a tiny size: two controllers, two paper cases, four Monte Carlo
plants, a worst-case search of 8 simulations; resume, strict JSON and one-line user errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from matplotlib.image import imread

from anfc_jax import cli
from anfc_jax.compare import parse_entries, parse_entry
from anfc_jax.compare import parts as compare_parts
from anfc_jax.compare import report as compare_report
from anfc_jax.compare.run import file_label
from anfc_jax.controllers import registry
from anfc_jax.plots import file_subplots
from anfc_jax.sweep.intervals import wilson_interval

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


def test_writes_table_results_and_figures(tiny, tmp_path, monkeypatch):
    out, _ = tiny
    doc = _strict((out / "results.json").read_text())
    assert list(doc["controllers"]) == ["anfc", "ctm:default"]
    assert set(doc["paper_cases"]["anfc"]) == {"nominal", "mass"}
    nominal = doc["paper_cases"]["anfc"]["nominal"]
    assert 0 < nominal["rms_position_error"] < 0.01 and not nominal["diverged"]
    for label in ("anfc", "ctm:default"):
        s = doc["monte_carlo"]["controllers"][label]["success"]
        # the rate and its Wilson interval, recomputed from the count
        assert s["n"] == 4 and s["rate"] == s["k"] / 4
        assert (s["lo"], s["hi"]) == pytest.approx(wilson_interval(s["k"], 4), abs=1e-12)
        assert isinstance(doc["worst_case"][label]["worst_value"], float)
    table = (out / "table.md").read_text().splitlines()
    assert table[0].startswith("| controller | knows | nominal | mass | MC success %")
    assert len(table) == 4 and table[3].startswith("| ctm:default | nominal model |")
    # each figure draws results.json: drawn again from it here (its axes kept), the same pixels
    axes = []

    def keep(*args, **kwargs):
        fig, ax = file_subplots(*args, **kwargs)
        axes.append(ax)
        return fig, ax

    monkeypatch.setattr(compare_report, "file_subplots", keep)
    compare_report.write_outputs(doc, tmp_path)
    for fig in ("paper_errors", "mc_success", "worst_margin"):
        written, again = (imread(d / "figures" / f"{fig}.png") for d in (out, tmp_path))
        np.testing.assert_array_equal(written, again, err_msg=fig)
    paper_ax, mc_ax, worst_ax = axes
    for label, points in zip(doc["paper_cases"], paper_ax.collections, strict=True):
        pc = doc["paper_cases"][label]
        shown = [(1e3 * pc[c]["rms_position_error"], max(pc[c]["rms_force_error"], 1e-3))
                 for c in ("nominal", "mass") if not pc[c]["diverged"]]  # fmt: skip
        np.testing.assert_allclose(points.get_offsets(), shown, err_msg=label)
    mc = doc["monte_carlo"]["controllers"]
    bars = [b.get_width() for b in mc_ax.patches]
    np.testing.assert_allclose(bars, [100 * mc[k]["success"]["rate"] for k in mc])
    rho = [b.get_width() for b in worst_ax.patches]
    np.testing.assert_allclose(rho, [w["worst_value"] for w in doc["worst_case"].values()])
    # one stored result per (part, entry), each the one results.json reports
    section = {"paper": doc["paper_cases"], "mc": doc["monte_carlo"]["controllers"],
               "worst": doc["worst_case"]}  # fmt: skip
    stored = {(p.parent.name, p.stem): _strict(p.read_text()) for p in out.glob("parts/*/*.json")}
    assert set(stored) == {(part, file_label(k)) for part in section for k in doc["controllers"]}
    for part, label in ((part, k) for part in section for k in doc["controllers"]):
        saved = stored[(part, file_label(label))]
        assert saved["label"] == label and saved["result"] == section[part][label], (part, label)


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
