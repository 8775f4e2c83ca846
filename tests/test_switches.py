"""The environment switches (`anfc_jax.switches`): the documented spellings and nothing else,
in the library, at `import anfc_jax` and in the `anfc` command. No program is compiled."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from anfc_jax import switches, xla_flags
from anfc_jax.cli import main
from anfc_jax.controllers import registry, resolve

ROOT = Path(__file__).resolve().parents[1]
SPELLINGS = (
    "allowed on: 1, true, yes, on, enable, enabled; off: 0, false, no, off, disable, "
    "disabled; empty or unset: the default (any case)"
)


def test_every_switch_of_the_package_is_in_the_tables():
    assert set(switches.FLAGS) == {
        registry.BUILTIN_ONLY_ENV, xla_flags.ENV_SWITCH, "ANFC_DEBUG"
    }  # fmt: skip
    assert set(switches.INTEGERS) == {xla_flags.HOST_DEVICES_ENV}
    assert switches.SPELLINGS == SPELLINGS


@pytest.mark.parametrize("value", ["1", "true", "YES", "On", " enable ", "Enabled"])
def test_on_spellings(value):
    assert switches.parse_flag("ANFC_X", value, False) is True


@pytest.mark.parametrize("value", ["0", "False", "no", "OFF", "disable", "DISABLED "])
def test_off_spellings(value):
    assert switches.parse_flag("ANFC_X", value, True) is False


@pytest.mark.parametrize("value", [None, "", "  "])
def test_empty_or_unset_is_the_default(value):
    assert switches.parse_flag("ANFC_X", value, True) is True
    assert switches.parse_flag("ANFC_X", value, False) is False


@pytest.mark.parametrize("value", ["maybe", "2", "ture", "y", "-1"])
def test_anything_else_is_refused(value):
    with pytest.raises(switches.SwitchError) as e:
        switches.parse_flag("ANFC_X", value, False)
    assert str(e.value) == f"ANFC_X = {value!r} is not an on/off switch: {SPELLINGS}"
    assert isinstance(e.value, ValueError)


@pytest.mark.parametrize(
    ("value", "why"),
    [("abc", "is not a whole number"), ("1.5", "is not a whole number"),
     ("-1", "is out of range"), ("4097", "is out of range")],
)  # fmt: skip
def test_a_bad_device_count_is_refused(monkeypatch, value, why):
    monkeypatch.setenv(xla_flags.HOST_DEVICES_ENV, value)
    with pytest.raises(switches.SwitchError) as e:
        xla_flags.default_host_devices()
    assert str(e.value) == (
        f"ANFC_HOST_DEVICES = {value!r} {why}: allowed a whole number from 0 to 4096, or "
        "empty or unset for the default"
    )


def test_a_device_count_in_range(monkeypatch):
    monkeypatch.setenv(xla_flags.HOST_DEVICES_ENV, " 3 ")
    assert xla_flags.default_host_devices() == 3
    monkeypatch.setenv(xla_flags.HOST_DEVICES_ENV, "")
    assert xla_flags.default_host_devices() == xla_flags.cores()


def test_a_bad_fusion_switch_is_refused_by_configure(monkeypatch):
    before = os.environ.get("XLA_FLAGS")
    monkeypatch.setenv(xla_flags.ENV_SWITCH, "maybe")
    with pytest.raises(switches.SwitchError, match="ANFC_XLA_FUSION = 'maybe' is not an on/off"):
        xla_flags.configure()
    assert os.environ.get("XLA_FLAGS") == before


@pytest.mark.parametrize("value", ["on", "True", "enabled"])
def test_builtin_only_on_refuses_plugins(monkeypatch, value):
    monkeypatch.setenv(registry.BUILTIN_ONLY_ENV, value)
    assert not registry.plugins_allowed()
    with pytest.raises(ValueError, match="import strings are refused"):
        resolve("my_absent_plugin:KIND")


def test_builtin_only_off_allows_plugins(monkeypatch):
    monkeypatch.setenv(registry.BUILTIN_ONLY_ENV, "off")
    assert registry.plugins_allowed()


def test_builtin_only_maybe_is_an_error_not_allowed(monkeypatch):
    monkeypatch.setenv(registry.BUILTIN_ONLY_ENV, "maybe")
    with pytest.raises(ValueError) as e:
        resolve("my_absent_plugin:KIND")
    assert str(e.value) == (
        f"ANFC_BUILTIN_CONTROLLERS_ONLY = 'maybe' is not an on/off switch: {SPELLINGS}"
    )


@pytest.mark.parametrize(
    ("name", "value"),
    [("ANFC_BUILTIN_CONTROLLERS_ONLY", "maybe"), ("ANFC_DEBUG", "verbose"),
     ("ANFC_HOST_DEVICES", "two")],
)  # fmt: skip
def test_the_command_refuses_a_bad_switch_in_one_line(monkeypatch, capsys, name, value):
    monkeypatch.setenv(name, value)
    assert main(["report", "/nonexistent-anfc-dir"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"anfc: error: {name} = {value!r} ")
    assert err.count("\n") == 1


def _run(args: list[str], **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith("ANFC_")}
    base.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **env)
    return subprocess.run([sys.executable, *args], env=base, capture_output=True, text=True,
                          timeout=120, check=False, cwd=ROOT)  # fmt: skip


def test_import_refuses_a_bad_switch_with_a_one_line_message():
    r = _run(["-c", "import anfc_jax"], ANFC_HOST_DEVICES="-2")
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last == (
        "anfc_jax.switches.SwitchError: ANFC_HOST_DEVICES = '-2' is out of range: allowed a "
        "whole number from 0 to 4096, or empty or unset for the default"
    )
    assert "During handling" not in r.stderr


def test_the_command_process_ends_a_bad_import_time_switch_in_one_line():
    r = _run(["-m", "anfc_jax.cli", "report", "/nonexistent-anfc-dir"], ANFC_XLA_FUSION="maybe")
    assert r.returncode == 2
    assert r.stderr == (
        f"anfc: error: ANFC_XLA_FUSION = 'maybe' is not an on/off switch: {SPELLINGS}\n"
    )
