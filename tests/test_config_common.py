"""The config plumbing sweep, tune and falsify share (`anfc_jax.experiment`), and the one-line
errors of their command lines. Nothing here compiles a simulation."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import cli
from anfc_jax.controllers import AnfcGains, CtmGains
from anfc_jax.experiment import apply_overrides, parse_override, resolve_gains, set_fields
from anfc_jax.falsify.config import load_config as load_falsify
from anfc_jax.gains_io import gains_to_dict, save_gains
from anfc_jax.scenario import Scenario
from anfc_jax.sweep.config import load_config as load_sweep
from anfc_jax.tune.config import load_config as load_tune
from anfc_jax.validate import (
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_range,
    check_table,
)

ROOT = Path(__file__).resolve().parent.parent
TUNE_RIVALS = ROOT / "sweeps" / "tune_rivals_anfc.toml"
STIFFNESS = "space.surface.stiffness"

# ------------------------------------------------------------------------------ validators


def test_validators_return_good_values_and_name_the_key_otherwise():
    assert check_int("a.n", 3, 1, 5) == 3
    assert check_float("a.x", 2, 0.0, lo_open=True) == 2.0
    assert check_choice("a.c", "rk4", ("rk4", "euler")) == "rk4"
    assert check_bool("a.b", False) is False
    assert check_table("a", {"x": 2}, {"x": 1, "y": 0}) == {"x": 2, "y": 0}
    bad = [
        (
            lambda: check_int("a.n", 0, 1, 5),
            r"a.n = 0 is out of range: allowed an integer in \[1, 5\]",
        ),
        (lambda: check_int("a.n", 2.0, 1), "a.n = 2.0 is not an integer: allowed an integer >= 1"),
        (lambda: check_int("a.n", True, 0), "a.n = True is not an integer"),
        (lambda: check_float("a.x", 0.0, 0.0, 1.0, lo_open=True), r"allowed a number in \(0, 1\]"),
        (lambda: check_float("a.x", 1.0, 0.0, 1.0, hi_open=True), r"in \[0, 1\)"),
        (lambda: check_float("a.x", float("nan")), "a.x = nan is out of range: allowed a finite"),
        (lambda: check_float("a.x", "1"), "a.x = '1' is not a number"),
        (
            lambda: check_choice("a.c", "rk5", ("rk4", "euler")),
            "a.c = 'rk5' is unknown: allowed rk4, euler",
        ),
        (lambda: check_choice("a.c", ["rk4"], ("rk4",)), "a.c = \\['rk4'\\] is unknown"),
        (lambda: check_bool("a.b", 1), "a.b = 1 must be true or false"),
        (lambda: check_table("a", {"z": 1}, {"x": 1}), "a.z is unknown: allowed x"),
        (lambda: check_table("a", 3, {"x": 1}), "a = 3 must be a table: allowed keys x"),
    ]
    for call, match in bad:
        with pytest.raises(ValueError, match=match):
            call()


def test_config_and_field_validators_word_one_range_alike():
    """A config value (`check_float`) and a dataclass field (`check_range`, elementwise) out of
    the same range get the same message; a field shows the bad element in its own precision."""
    cases = [
        ((0.0, 1.0), {"lo_open": True}, 0.0, "= 0 is out of range: allowed a number in (0, 1]"),
        ((0.5, None), {}, 0.25, "= 0.25 is out of range: allowed a number >= 0.5"),
        ((None, 2.0), {"hi_open": True}, 2.0, "= 2 is out of range: allowed a number < 2"),
        ((None, None), {}, float("inf"), "= inf is out of range: allowed a finite number"),
    ]
    for (lo, hi), kw, v, tail in cases:
        with pytest.raises(ValueError) as cfg_err:
            check_float("Model.x", v, lo, hi, **kw)
        with pytest.raises(ValueError) as field_err:
            check_range("Model", "x", np.array([1.0, v]) if lo is None else v, lo, hi, **kw)
        assert str(cfg_err.value) == str(field_err.value) == f"Model.x {tail}"
    float32 = r"^Model\.x = 0\.1 is out of range: allowed a number >= 1$"  # not 0.100000001
    with pytest.raises(ValueError, match=float32):
        check_range("Model", "x", jnp.array([1.0, 0.1], jnp.float32), 1.0)


# ----------------------------------------------------------------------------------- --set


@pytest.mark.parametrize(
    ("item", "value"),
    [
        ("n=3", 3),
        ("x=0.5", 0.5),
        ("x=1e3", 1000.0),
        ("b=true", True),
        ("s=working", "working"),  # not TOML: a bare string
        ('s="a b"', "a b"),
        ("v=[1, 2]", [1, 2]),
        ('t={ dist = "uniform", low = 1, high = 2 }', {"dist": "uniform", "low": 1, "high": 2}),
        ("s=a=b", "a=b"),  # only the first = splits
    ],
)
def test_override_values_are_toml_or_bare_strings(item, value):
    parts, got = parse_override(item)
    assert parts == [item.split("=")[0]] and got == value


def test_overrides_reach_nested_quoted_and_indexed_keys():
    raw = {
        "n": 1,
        "space": {"surface.stiffness": {"dist": "uniform", "low": 1.0, "high": 2.0}},
        "stages": [{"steps": 1}, {"steps": 2}],
    }
    out = apply_overrides(
        raw,
        [
            "space.surface.stiffness.high=5.0",  # a run of segments names the quoted key
            "space.mass_factor.low=0.5",  # missing tables are created
            "stages.1.steps=7",
            "loss.cvar_alpha=0.5",
        ],
    )
    assert out["space"]["surface.stiffness"] == {"dist": "uniform", "low": 1.0, "high": 5.0}
    assert "surface" not in out["space"]
    assert out["space"]["mass_factor"] == {"low": 0.5}
    assert out["stages"] == [{"steps": 1}, {"steps": 7}]
    assert out["loss"] == {"cvar_alpha": 0.5}
    assert raw["stages"][1]["steps"] == 2, "the input was changed"
    for item, match in [
        ("n", "expected KEY=VALUE"),
        ("a..b=1", "dotted names"),
        ("n.x=1", "n is a value, not a table"),
        ("stages.2.steps=1", "stages has no entry '2': allowed indices 0 to 1"),
        ("stages.x=1", "stages has no entry 'x': allowed indices 0 to 1"),
        ("stages.0.steps.x=1", "stages.0.steps is a value, not a table"),
    ]:
        with pytest.raises(ValueError, match=match):
            apply_overrides(raw, [item])


def test_unknown_override_keys_are_refused_by_each_config():
    with pytest.raises(ValueError, match="config.bogus is unknown"):
        load_sweep({"n": 1}, ["bogus=1"])
    with pytest.raises(ValueError, match="config.bogus is unknown"):
        load_tune(TUNE_RIVALS, ["bogus=1"])
    with pytest.raises(ValueError, match="config.falsify.bogus is unknown"):
        load_falsify(ROOT / "sweeps" / "falsify_smoke.toml", ["falsify.bogus=1"])


@pytest.mark.parametrize(
    "overrides",
    [
        [f"{STIFFNESS}.high=5000"],
        [f'{STIFFNESS}.dist="loguniform"', f"{STIFFNESS}.low=3000", f"{STIFFNESS}.high=6000"],
    ],
)
def test_tune_and_sweep_read_the_same_space_override_alike(overrides):
    space = tomllib.loads(TUNE_RIVALS.read_text())["space"]
    tuned = load_tune(TUNE_RIVALS, overrides)
    swept = load_sweep({"n": 8, "duration": 1.0, "transient": 0.1, "space": space}, overrides)
    assert tuned.plants.to_dict() == swept.space.to_dict()
    assert swept.canonical["space"]["surface.stiffness"]["high"] in (5000.0, 6000.0)


def test_tune_manifest_holds_only_the_new_range(tmp_path, monkeypatch):
    import anfc_jax.tune.run as tune_run

    class StopError(Exception):
        pass

    def stop(*args, **kwargs):
        raise StopError

    monkeypatch.setattr(tune_run, "tune", stop)  # the manifest is written before the loop
    overrides = [
        f'{STIFFNESS}.dist="loguniform"',
        f"{STIFFNESS}.low=3000",
        f"{STIFFNESS}.high=6000",
    ]
    with pytest.raises(StopError):
        tune_run.run_tuning(TUNE_RIVALS, tmp_path, overrides=overrides)
    space = json.loads((tmp_path / "manifest.json").read_text())["config"]["space"]
    assert space["surface.stiffness"] == {"dist": "loguniform", "low": 3000, "high": 6000}
    assert "surface" not in space
    assert "2000" not in json.dumps(space) and "20000" not in json.dumps(space)


# ----------------------------------------------------------------------------------- gains


def test_gains_are_a_preset_or_a_file_beside_the_config_then_in_the_cwd(tmp_path, monkeypatch):
    gains, path = resolve_gains("k", "anfc", "paper", tmp_path)
    assert path is None and gains_to_dict(gains) == gains_to_dict(AnfcGains.paper())
    cfg_dir, cwd = tmp_path / "cfg", tmp_path / "cwd"
    cfg_dir.mkdir(), cwd.mkdir()
    save_gains(AnfcGains.paper(), cfg_dir / "g.json")
    save_gains(AnfcGains.working(), cwd / "g.json")
    save_gains(AnfcGains.working(), cwd / "only_here.json")
    monkeypatch.chdir(cwd)
    assert resolve_gains("k", "anfc", "g.json", cfg_dir)[1] == str((cfg_dir / "g.json").resolve())
    assert resolve_gains("k", "anfc", "only_here.json", cfg_dir)[1] == str(cwd / "only_here.json")
    absolute = str(cfg_dir / "g.json")
    assert resolve_gains("k", "anfc", absolute, cwd)[1] == absolute
    with pytest.raises(ValueError, match=r"k = 'nope' is neither a preset of 'anfc' \(allowed "
                       r"working, paper.*no such file"):  # fmt: skip
        resolve_gains("k", "anfc", "nope", cfg_dir)
    save_gains(CtmGains(), cwd / "ctm.json")
    with pytest.raises(ValueError, match="holds ctm gains, but the controller is 'anfc'"):
        resolve_gains("k", "anfc", "ctm.json", cfg_dir)
    with pytest.raises(ValueError, match="k = 3 must be a preset name"):
        resolve_gains("k", "anfc", 3, cfg_dir)


# -------------------------------------------------------------------------- scenario fields


def test_set_fields_sets_scalars_columns_and_vector_fields():
    sc = Scenario()
    one = set_fields(
        sc, {"mass_factor": 2.0, "surface.stiffness": 5000.0, "arm.joint_viscous": 0.3}
    )
    assert float(one.mass_factor) == 2.0 and float(one.surface.stiffness) == 5000.0
    np.testing.assert_allclose(np.asarray(one.arm.joint_viscous), [0.3, 0.3, 0.3])
    # traced values, as in the falsification search's objective
    vals = {"mass_factor": jnp.float32(1.5), "arm.joint_viscous": jnp.float32(0.2)}
    got = jax.jit(lambda v: set_fields(sc, v))(vals)
    assert float(got.mass_factor) == 1.5 and float(got.surface.stiffness) == sc.surface.stiffness
    np.testing.assert_allclose(np.asarray(got.arm.joint_viscous), [0.2, 0.2, 0.2])
    # a batched scenario: a (B,) column per field, broadcast over the joints
    batch = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * 3), sc)
    col = np.array([0.1, 0.2, 0.3])
    b = set_fields(batch, {"arm.joint_viscous": col, "mass_factor": col})
    np.testing.assert_array_equal(b.arm.joint_viscous, np.repeat(col[:, None], 3, axis=1))
    assert isinstance(b.mass_factor, np.ndarray)
    with pytest.raises(ValueError, match="Scenario field 'arm.m9' is unknown: allowed"):
        set_fields(sc, {"arm.m9": 1.0})


# ------------------------------------------------------------------------- one-line errors

_FALSIFY = (
    'controller = "anfc"\nduration = 0.2\ntransient = 0.05\n{extra}\n'
    '[space]\nmass_factor = {{ dist = "uniform", low = {low}, high = 2.0 }}\n'
)


def _falsify(tmp_path: Path, extra: str = "", low: str = "0.5") -> str:
    path = tmp_path / "f.toml"
    path.write_text(_FALSIFY.format(extra=extra, low=low))
    return str(path)


def _sweep(tmp_path: Path, extra: str) -> str:
    path = tmp_path / "s.toml"
    path.write_text(f"n = 4\nduration = 0.1\ntransient = 0.0\n{extra}\n")
    return str(path)


TUNE = str(TUNE_RIVALS)
MINMAX = str(ROOT / "sweeps" / "tune_minmax.toml")
BAD = [
    # (tool, config maker, extra argv, what the line must name)
    (
        "tune",
        lambda t: TUNE,
        ["--set", "stages.5.steps=3"],
        "stages has no entry '5': allowed indices 0 to",
    ),
    (
        "tune",
        lambda t: TUNE,
        ["--set", "start=nope"],
        "start = 'nope' is neither a preset of 'anfc' (allowed working",
    ),
    ("tune", lambda t: TUNE, ["--set", "batch.train=-1"], "batch.train = -1"),
    ("tune", lambda t: TUNE, ["--set", "bogus=1"], "config.bogus is unknown"),
    ("tune", lambda t: TUNE, ["--set", "loss=3"], "loss = 3 must be a table"),
    (
        "tune",
        lambda t: TUNE,
        ["--set", "space.base=nowhere"],
        "space.base: scenario name 'nowhere'",
    ),
    ("tune", lambda t: MINMAX, ["--set", "minmax.method=annealing"], "minmax.method = 'annealing'"),
    ("tune", lambda t: MINMAX, ["--set", "minmax.budget=0"], "minmax.budget = 0"),
    ("tune", lambda t: MINMAX, ["--set", "space.mass_factor.low=9"], "mass_factor"),
    ("tune", lambda t: str(ROOT / "sweeps" / "tune_smoke.toml"), ["--resume"], "--resume"),
    (
        "sweep",
        lambda t: _sweep(t, '[controllers.a]\ncontroller = "anfc"\ngains = "nope"'),
        [],
        "(allowed working, paper",
    ),
    ("sweep", lambda t: _sweep(t, ""), ["--set", "seed=99999999999999999999"], "config.seed"),
    ("sweep", lambda t: _sweep(t, ""), ["--set", "n.x=1"], "n is a value, not a table"),
    ("sweep", lambda t: _sweep(t, ""), ["--resume"], "holds no sweep to resume"),
    ("falsify", lambda t: _falsify(t, "[falsify]\nbudget = 0"), [], "config.falsify.budget = 0"),
    (
        "falsify",
        lambda t: _falsify(t, '[falsify]\nbudget = "many"'),
        [],
        "config.falsify.budget = 'many' is not an integer",
    ),
    (
        "falsify",
        lambda t: _falsify(t, '[falsify]\nmethods = ["annealing"]'),
        [],
        "allowed random, sobol, cmaes",
    ),
    ("falsify", lambda t: _falsify(t, low="3.0"), [], "low = 3 must be below high = 2"),
    ("falsify", lambda t: _falsify(t, low="nan"), [], "low = nan must be a finite number"),
    (
        "falsify",
        lambda t: _falsify(t, 'gains = "nope"'),
        [],
        "config.gains = 'nope' is neither a preset",
    ),
    ("falsify", lambda t: _falsify(t, "bogus = 1"), [], "config.bogus is unknown"),
    (
        "falsify",
        lambda t: _falsify(t, "[success]\nrms_force_error = -1.0"),
        [],
        "config.success.rms_force_error",
    ),
    ("falsify", lambda t: _falsify(t, "[margin]\nalpha_max = -1"), [], "config.margin.alpha_max"),
    (
        "falsify",
        lambda t: _falsify(t),
        ["--set", "falsify.nominal.mass_factor=x"],
        "falsify.nominal.mass_factor = 'x'",
    ),
    (
        "falsify",
        lambda t: _falsify(t),
        ["--set", "space.base=nowhere"],
        "space.base: scenario name 'nowhere'",
    ),
    ("falsify", lambda t: _falsify(t), ["--resume"], "holds no search to resume"),
]


@pytest.mark.parametrize(
    ("tool", "make", "extra", "names"), BAD, ids=[f"{b[0]}-{b[3][:30]}" for b in BAD]
)
def test_a_bad_config_ends_in_one_line_naming_the_key(tmp_path, capsys, tool, make, extra, names):
    out = tmp_path / "out"
    rc = cli.main(["--no-cache", tool, make(tmp_path), "--out", str(out), *extra])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"anfc {tool}: error: ") and names in err, err
    assert not captured.out.strip(), "output before the error"
    if "--resume" in extra:
        assert not out.exists(), "--resume of nothing made the directory"


def test_paper_checks_its_controllers_before_printing(tmp_path, capsys):
    rc = cli.main(["--no-cache", "paper", "--controllers", "nope", "--out", str(tmp_path / "o")])
    captured = capsys.readouterr()
    assert rc == 2 and not captured.out.strip()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "controller 'nope' is unknown: allowed anfc" in err


# ------------------------------------------ messages that say what is missing or allowed

SMOKE_TUNE = str(ROOT / "sweeps" / "tune_smoke.toml")
SMOKE_SWEEP = str(ROOT / "sweeps" / "smoke.toml")
ONE_LINE = [
    (
        [SMOKE_TUNE, "--set", f"{STIFFNESS}.high=30000"],
        "anfc tune: error: space['surface.stiffness'] = {high = 30000} names no dist: the "
        "space has no entry 'surface.stiffness' to change (its entries: stiffness_factor, "
        "mass_factor, noise, change_time); a new entry needs a whole spec, e.g. "
        '{dist = "uniform", low = ..., high = ...}',
    ),
    (
        [SMOKE_SWEEP, "--set", "space.surface.damping.high=3"],
        "anfc sweep: error: config.space['surface.damping'] = {high = 3} names no dist: the "
        "space has no entry 'surface.damping' to change (its entries: surface.stiffness, "
        "mass_factor, noise, change_time); a new entry needs a whole spec, e.g. "
        '{dist = "uniform", low = ..., high = ...}',
    ),
    (
        [SMOKE_TUNE, "--set", "stages.0.transient=0.2"],
        "anfc tune: error: stages[0].transient = 0.2 is out of range: allowed 0 <= transient "
        "< stages[0].duration = 0.2 s (the metrics start there)",
    ),
    (
        [SMOKE_TUNE, "--set", "evaluate.transient=0.25"],
        "anfc tune: error: evaluate.transient = 0.25 is out of range: allowed 0 <= transient "
        "< min(evaluate.durations) = 0.2 s (the metrics start there)",
    ),
    (
        [SMOKE_SWEEP, "--set", "transient=1.0"],
        "anfc sweep: error: config.transient = 1 is out of range: allowed 0 <= transient "
        "< config.duration = 1 s (the metrics start there)",
    ),
    (
        [SMOKE_SWEEP, "--set", "transient=-0.1"],
        "anfc sweep: error: config.transient = -0.1 is out of range: allowed 0 <= transient "
        "< config.duration = 1 s (the metrics start there)",
    ),
]


@pytest.mark.parametrize(("args", "line"), ONE_LINE, ids=[a[-1] for a, _ in ONE_LINE])
def test_a_config_error_says_what_is_missing_or_allowed(tmp_path, capsys, args, line):
    tool = "tune" if args[0] == SMOKE_TUNE else "sweep"
    rc = cli.main(["--no-cache", tool, *args, "--out", str(tmp_path / "out")])
    assert rc == 2
    assert capsys.readouterr().err == line + "\n"
    assert not (tmp_path / "out").exists()


def test_transient_equal_to_the_duration_is_refused_by_simulate(tmp_path, capsys):
    rc = cli.main(["--no-cache", "paper", "--duration", "0.2", "--transient", "0.2",
                   "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2
    assert capsys.readouterr().err == (
        "anfc paper: error: transient = 0.2 is out of range: allowed 0 <= transient < "
        "duration = 0.2 s (the metrics start there)\n"
    )


@pytest.mark.parametrize("rows", ["-3", "0"])
def test_a_row_count_below_one_is_refused(tmp_path, capsys, rows):
    rc = cli.main(["--no-cache", "report", str(tmp_path), "--gradient-rows", rows])
    assert rc == 2
    assert capsys.readouterr().err == (
        f"anfc report: error: --gradient-rows = {rows} is out of range: allowed an integer >= 1\n"
    )
    from anfc_jax.sweep.dgsm import write_dgsm
    from anfc_jax.sweep.report import write_report

    with pytest.raises(ValueError, match=f"^gradient_rows = {rows} is out of range"):
        write_report(tmp_path, gradient_rows=int(rows))
    with pytest.raises(ValueError, match="^rows = 2.5 is not an integer: allowed an integer >= 1"):
        write_dgsm(tmp_path, 2.5)
