"""The API reference builds without a broken reference, and the checks can catch one."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

pytest.importorskip("pdoc")

ROOT = Path(__file__).resolve().parents[1]


def _load_builder() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("build_api", ROOT / "docs" / "build_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


build_api = _load_builder()


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, list[str]]:
    out = tmp_path_factory.mktemp("api")
    return out, build_api.build(out)


def test_api_reference_builds_without_broken_references(built):
    out, problems = built
    assert problems == [], "\n".join(problems)
    assert (out / "index.html").exists()
    for name in build_api.public_modules():
        page = out.joinpath(*name.split(".")).with_suffix(".html")
        assert page.exists(), f"no page for {name}"


def test_every_top_level_name_is_documented(built):
    import anfc_jax

    out, _ = built
    html = (out / "anfc_jax.html").read_text()
    missing = [n for n in anfc_jax.__all__ if f'id="{n}"' not in html]
    assert not missing, missing


def test_imported_aliases_are_hidden_but_own_objects_are_not(built):
    out, _ = built
    html = (out / "anfc_jax" / "surface.html").read_text()
    assert 'id="SurfaceParams"' in html and 'id="stribeck_friction"' in html
    assert 'id="Array"' not in html  # `Array = jax.Array` is not ours to document


def test_reference_resolution():
    r = build_api.resolve_reference
    assert r("anfc_jax.sim.rollout", "anfc_jax.metrics") == (True, True)
    assert r("sim.RUNAWAY", "anfc_jax.metrics") == (True, True)  # sibling module
    assert r("controllers.anfc.step", "anfc_jax.sim") == (True, True)
    assert r("Gains.working()", "anfc_jax.sim") == (True, True)  # a name of the module
    assert r("sim.no_such_thing", "anfc_jax.metrics") == (True, False)
    assert r("anfc_jax.sim.simulate_batches", "anfc_jax.plots") == (True, False)
    assert r("Gains.workin()", "anfc_jax.sim") == (True, False)
    assert r("lax.scan", "anfc_jax.sim") == (False, True)  # not ours: not checked


def test_architecture_check_catches_stale_names_and_paths(tmp_path):
    page = tmp_path / "ARCHITECTURE.md"
    page.write_text(
        "| `anfc_jax/sim.py` | `anfc_jax.sim.rollout` |\n"
        "| `anfc_jax/simulator.py` | `anfc_jax.sim.roll_out` | `lax.scan` | `sweeps/` |\n"
    )
    problems = build_api.check_architecture(page)
    assert len(problems) == 2, problems
    assert any("anfc_jax/simulator.py" in p for p in problems)
    assert any("anfc_jax.sim.roll_out" in p for p in problems)


def test_unresolvable_all_name_is_reported(monkeypatch):
    fake = types.ModuleType("anfc_fake_module")
    fake.__all__ = ["present", "absent"]
    fake.present = 1
    monkeypatch.setitem(sys.modules, "anfc_fake_module", fake)
    problems = build_api.materialise_all(["anfc_fake_module"])
    assert len(problems) == 1 and "'absent'" in problems[0], problems
