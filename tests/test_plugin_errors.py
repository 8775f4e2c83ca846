"""A broken plug-in ends in one line naming the controller, its route and the cause.

The plug-ins are small packages written into a temporary folder on sys.path, their entry points
declared by hand-written ``*.dist-info/entry_points.txt`` files beside them (as
`tests/test_plugin_example.py` does), never installed. Every case but the step that raises
fails before anything is compiled; that one fails while its step is traced (a 50 ms horizon).
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

import anfc_jax as anfc
from anfc_jax import cli
from anfc_jax.compare.entries import parse_entry
from anfc_jax.controllers import ControllerError, registry

DIST = "anfc-pe-plugins 0.1.0"
OTHER_DIST = "anfc-pe-other 0.2.0"
ENTRY_POINTS = {
    "pe_ok": "anfc_pe_ok:KIND",
    "pe_lacks_attr": "anfc_pe_ok:NOPE",
    "pe_malformed": "anfc_pe_ok:KIND extra words!!",
    "pe_raises": "anfc_pe_raises:KIND",
    "pe_missing_module": "anfc_pe_gone:KIND",
    "pe_needs_dep": "anfc_pe_needs_dep:KIND",
    "pe_not_a_kind": "anfc_pe_ok:NOT_A_KIND",
    "pe_taken": "anfc_pe_ok:TAKEN",
    "pe_twice": "anfc_pe_ok:KIND",
    "pe_bad_step": "anfc_pe_badstep:KIND",
    "pe_invalid": "anfc_pe_invalid:KIND",
}
MODULES = {
    "anfc_pe_ok": """
        from anfc_jax.controllers import CTM, ControllerKind, CtmGains, pytree_dataclass

        @pytree_dataclass
        class OkGains(CtmGains):
            pass

        @pytree_dataclass
        class OtherGains(CtmGains):
            pass

        KIND = ControllerKind(name="pe_ok", gains_cls=OkGains, presets={"default": OkGains},
                              controller=CTM.controller)
        # another kind of a taken name: pe_ok's, the built-in ctm's
        OTHER = ControllerKind(name="pe_ok", gains_cls=OtherGains,
                               presets={"default": OtherGains}, controller=CTM.controller)
        TAKEN = ControllerKind(name="ctm", gains_cls=OtherGains,
                               presets={"default": OtherGains}, controller=CTM.controller)
        NOT_A_KIND = 42
    """,
    "pe_ok": """
        '''A module named like the entry point pe_ok: "pe_ok:PRESET" must not import it.'''
    """,
    "anfc_pe_raises": """
        raise RuntimeError("no licence for this controller")
    """,
    "anfc_pe_needs_dep": """
        import anfc_pe_no_such_dependency
    """,
    "anfc_pe_invalid": """
        from anfc_jax.controllers import CTM, ControllerKind, CtmGains

        KIND = ControllerKind(name="pe_invalid", gains_cls=CtmGains, presets={},
                              controller=CTM.controller)
    """,
    "anfc_pe_badstep": """
        from anfc_jax.controllers import CTM, Controller, ControllerKind, CtmGains
        from anfc_jax.controllers import pytree_dataclass

        @pytree_dataclass
        class BadGains(CtmGains):
            pass

        def step(state, meas, ref, gains, ctx):
            return force_in_newtons(meas), state

        def force_in_newtons(meas):
            return meas.f_e + " N"

        KIND = ControllerKind(name="pe_bad_step", gains_cls=BadGains,
                              presets={"default": BadGains},
                              controller=Controller(init=CTM.controller.init, step=step))
    """,
}
# the line of anfc_pe_badstep/__init__.py that raises
BAD_STEP_LINE = (
    textwrap.dedent(MODULES["anfc_pe_badstep"])
    .lstrip()
    .splitlines()
    .index('    return meas.f_e + " N"')
    + 1
)
SWEEP = """
n = 2
seed = 3
chunk_size = 2
tile = 2
duration = 0.05
dt = 1e-3
transient = 0.01
controllers = ["pe_bad_step"]
report = false

[space]
mass_factor = { dist = "uniform", low = 0.5, high = 3.0 }
"""


def _dist_info(site: Path, name: str, version: str, entries: dict[str, str]) -> None:
    dist = site / f"{name.replace('-', '_')}-{version}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = [f"{k} = {v}" for k, v in entries.items()]
    (dist / "entry_points.txt").write_text(
        f"[{registry.ENTRY_POINT_GROUP}]\n" + "\n".join(lines) + "\n"
    )


@pytest.fixture(scope="module")
def plugins(tmp_path_factory):
    """The plug-in packages importable and their entry points declared; yields the folder."""
    root = tmp_path_factory.mktemp("plugins")
    for module, text in MODULES.items():
        (root / module).mkdir()
        (root / module / "__init__.py").write_text(textwrap.dedent(text).lstrip())
    _dist_info(root / "site", "anfc-pe-plugins", "0.1.0", ENTRY_POINTS)
    _dist_info(root / "site", "anfc-pe-other", "0.2.0", {"pe_twice": "anfc_pe_ok:OTHER"})
    (root / "sweep.toml").write_text(SWEEP)
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(root / "site"))
    mp.syspath_prepend(str(root))
    mp.delenv(registry.BUILTIN_ONLY_ENV, raising=False)
    mp.delenv("ANFC_DEBUG", raising=False)
    yield root
    mp.undo()


def _route(name: str) -> str:
    return f"entry point {ENTRY_POINTS[name]!r} of {DIST}"


def _paper(root: Path, spec: str, capsys, *extra: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `anfc paper --controllers SPEC` on one short case."""
    args = ["--no-cache", *extra, "paper", "--controllers", spec, "--cases", "nominal",
            "--duration", "0.05", "--no-figures", "--out", str(root / "paper")]  # fmt: skip
    rc = cli.main(args)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _one_line(rc: int, err: str) -> str:
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


@pytest.mark.parametrize(
    ("name", "cause"),
    [
        ("pe_lacks_attr", "module 'anfc_pe_ok' has no attribute 'NOPE'"),
        ("pe_malformed",
         "'anfc_pe_ok:KIND extra words!!' is malformed: allowed 'package.module:ATTRIBUTE'"),
        ("pe_missing_module", "no module named 'anfc_pe_gone'"),
        ("pe_not_a_kind", "int is not a ControllerKind"),
    ],
)  # fmt: skip
def test_a_broken_entry_point_is_one_line(plugins, capsys, name, cause):
    rc, out, err = _paper(plugins, name, capsys)
    want = f"anfc paper: error: controller {name!r} ({_route(name)}): {cause}"
    assert _one_line(rc, err) == want
    assert not out.strip()  # refused before the study starts
    with pytest.raises(ControllerError) as info:
        registry.resolve(name)
    assert (info.value.controller, info.value.route, info.value.cause) == (
        name, _route(name), cause,
    )  # fmt: skip


def test_a_plugin_module_that_raises_on_import(plugins, capsys):
    rc, _, err = _paper(plugins, "pe_raises", capsys)
    where = f"{plugins / 'anfc_pe_raises' / '__init__.py'}:1 in <module>"
    assert _one_line(rc, err) == (
        f"anfc paper: error: controller 'pe_raises' ({_route('pe_raises')}): importing module "
        f"'anfc_pe_raises' raised RuntimeError: no licence for this controller ({where})"
    )
    with pytest.raises(ControllerError) as info:
        registry.resolve("pe_raises")
    assert isinstance(info.value.__cause__, RuntimeError)  # the original, for --traceback


def test_a_kind_that_fails_its_checks_names_the_plugin_line(plugins, capsys):
    rc, _, err = _paper(plugins, "pe_invalid", capsys)
    where = f"{plugins / 'anfc_pe_invalid' / '__init__.py'}:3 in <module>"
    assert _one_line(rc, err) == (
        f"anfc paper: error: controller 'pe_invalid' ({_route('pe_invalid')}): importing module "
        "'anfc_pe_invalid' raised ValueError: controller kind 'pe_invalid' needs at least one "
        f"preset ({where})"
    )


def test_a_missing_dependency_of_the_plugin_names_that_module(plugins, capsys):
    rc, _, err = _paper(plugins, "pe_needs_dep", capsys)
    where = f"{plugins / 'anfc_pe_needs_dep' / '__init__.py'}:1 in <module>"
    assert _one_line(rc, err) == (
        f"anfc paper: error: controller 'pe_needs_dep' ({_route('pe_needs_dep')}): importing "
        "module 'anfc_pe_needs_dep' raised ModuleNotFoundError: No module named "
        f"'anfc_pe_no_such_dependency' ({where})"
    )


@pytest.mark.parametrize(
    ("spec", "cause"),
    [
        ("anfc_pe_ok:NOPE", "module 'anfc_pe_ok' has no attribute 'NOPE'"),
        ("anfc_pe_gone:KIND", "no module named 'anfc_pe_gone'; nor is it a name: allowed anfc, "),
    ],
)
def test_an_import_string_to_a_missing_module_or_attribute(plugins, capsys, spec, cause):
    for tool in ("paper", "compare"):
        if tool == "paper":
            rc, _, err = _paper(plugins, spec, capsys)
        else:
            rc = cli.main(["--no-cache", "compare", "--controllers", spec, "--parts", "paper",
                           "--out", str(plugins / "compare")])  # fmt: skip
            err = capsys.readouterr().err
        line = _one_line(rc, err)
        assert line.startswith(f"anfc {tool}: error: controller {spec!r} (import string): {cause}")
    assert not (plugins / "compare").exists()


def test_a_step_that_raises_while_traced_names_the_controller(plugins, capsys):
    where = f"{plugins / 'anfc_pe_badstep' / '__init__.py'}:{BAD_STEP_LINE} in force_in_newtons"
    cause = (
        "step raised TypeError: unsupported operand type(s) for +: 'DynamicJaxprTracer' and "
        f"'str' ({where})"
    )
    with pytest.raises(ControllerError) as info:  # the Python API
        anfc.simulate(anfc.paper_scenario("nominal"), "pe_bad_step", duration=0.05)
    assert (info.value.controller, info.value.route) == ("pe_bad_step", _route("pe_bad_step"))
    assert info.value.cause == cause and isinstance(info.value.__cause__, TypeError)
    rc, _, err = _paper(plugins, "anfc_pe_badstep:KIND", capsys)  # simulate_batch's boundary
    assert _one_line(rc, err) == (
        f"anfc paper: error: controller 'pe_bad_step' ({_route('pe_bad_step')}): {cause}"
    )
    # a runner of its own (the sweep's): the command finds the plug-in's frame itself
    rc = cli.main(["--no-cache", "sweep", str(plugins / "sweep.toml"), "--out",
                   str(plugins / "sweep"), "--quiet"])  # fmt: skip
    assert _one_line(rc, capsys.readouterr().err) == (
        f"anfc sweep: error: controller 'pe_bad_step' ({_route('pe_bad_step')}): {cause}"
    )


def test_traceback_flag_and_anfc_debug_show_the_traceback(plugins, capsys, monkeypatch):
    with pytest.raises(ControllerError, match="no licence") as info:
        _paper(plugins, "pe_raises", capsys, "--traceback")
    assert isinstance(info.value.__cause__, RuntimeError)
    compare = ["compare", "--controllers", "pe_raises", "--parts", "paper", "--out",
               str(plugins / "compare")]  # fmt: skip
    with pytest.raises(ControllerError, match="no licence"):  # compare prints its own errors
        cli.main(["--no-cache", "--traceback", *compare])
    monkeypatch.setenv("ANFC_DEBUG", "1")
    with pytest.raises(ControllerError, match="no licence"):
        _paper(plugins, "pe_raises", capsys)
    with pytest.raises(ControllerError, match="no licence"):
        cli.main(["--no-cache", *compare])
    assert not capsys.readouterr().err


def test_a_bug_of_the_package_stays_a_traceback():
    assert cli.user_error(RuntimeError("a bug")) is None  # no plug-in frame: not the user's
    assert cli.user_error(ValueError("dt = 0: allowed (0, 0.1]")) == "dt = 0: allowed (0, 0.1]"


def test_a_second_kind_of_a_taken_name_says_who_holds_it(plugins, capsys):
    ctm = "ControllerKind('ctm') of module anfc_jax.controllers.ctm from anfc-jax (built in)"
    for spec, route in (("pe_taken", _route("pe_taken")),
                        ("anfc_pe_ok:TAKEN", "import string 'anfc_pe_ok:TAKEN'")):  # fmt: skip
        rc, _, err = _paper(plugins, spec, capsys)  # was "unknown controller"
        assert _one_line(rc, err) == (
            f"anfc paper: error: controller {spec!r} ({route}): name 'ctm' is taken, by {ctm}"
        )
    kind = registry.resolve("pe_ok")
    other = sys.modules["anfc_pe_ok"].OTHER
    with pytest.raises(ControllerError) as info:
        registry.register(other)
    assert str(info.value) == (
        "controller 'pe_ok' (register() of module anfc_pe_ok): name 'pe_ok' is taken, by "
        f"ControllerKind('pe_ok') of module anfc_pe_ok from {_route('pe_ok')}"
    )
    assert registry.resolve("pe_ok") is kind  # the first stays


def test_name_preset_never_imports_a_module_of_that_name(plugins):
    """The spec "pe_ok:default" is the entry point's preset, not an import string to pe_ok."""
    entry = parse_entry("pe_ok:default")
    assert (entry.kind, entry.gains_ref) == (registry.resolve("pe_ok"), "default")
    assert "pe_ok" not in sys.modules


def test_two_entry_points_of_one_name(plugins, capsys):
    rc, _, err = _paper(plugins, "pe_twice", capsys)
    line = _one_line(rc, err)
    assert line.startswith("anfc paper: error: controller 'pe_twice' (entry point): name "
                           "'pe_twice' is taken, by entry point ")  # fmt: skip
    assert line.endswith("too: uninstall one of them")
    for dist, value in ((DIST, "anfc_pe_ok:KIND"), (OTHER_DIST, "anfc_pe_ok:OTHER")):
        assert dist in line and repr(value) in line
    assert registry.available().count("pe_twice") == 1
