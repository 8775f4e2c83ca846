"""The docs: the API reference builds without a broken reference or an undocumented public
name, README's example runs and its table matches the committed results, links resolve, and no
tracked file points outside the repository; and each check can catch what it looks for."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import json
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _load_builder() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("build_api", ROOT / "docs" / "build_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


build_api = _load_builder()


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, list[str]]:
    pytest.importorskip("pdoc")
    out = tmp_path_factory.mktemp("api")
    return out, build_api.build(out)


def test_api_reference_builds_without_broken_references(built):
    out, problems = built
    assert problems == [], "\n".join(problems)
    assert (out / "index.html").exists()
    for name in build_api.public_modules():
        page = out.joinpath(*name.split(".")).with_suffix(".html")
        assert page.exists(), f"no page for {name}"


def test_every_public_name_is_in_the_reference(built):
    """Every name of `anfc_jax.__all__` and of each subpackage's or module's `__all__` has an
    entry on its module's page."""
    out, _ = built
    missing, checked = [], 0
    for name in build_api.public_modules():
        mod = importlib.import_module(name)
        if getattr(mod, "__all__", None) is None:
            continue
        html = out.joinpath(*name.split(".")).with_suffix(".html").read_text()
        checked += len(mod.__all__)
        missing += [f"{name}.{n}" for n in mod.__all__ if f'id="{n}"' not in html]
    assert not missing, missing
    import anfc_jax
    import anfc_jax.controllers

    assert checked > len(anfc_jax.__all__) + len(anfc_jax.controllers.__all__)


def test_every_public_function_and_class_has_a_docstring():
    assert build_api.check_docstrings(build_api.public_modules()) == []


def test_a_missing_docstring_is_reported(monkeypatch):
    fake = types.ModuleType("anfc_fake_documented")
    fake.__doc__ = "A module."

    def documented() -> None:
        """Does nothing."""

    def bare() -> None:
        pass

    @__import__("dataclasses").dataclass
    class Generated:  # its __doc__ is the generated "Generated(x: int)"
        x: int

    fake.__all__ = ["documented", "bare", "Generated", "CONSTANT"]
    fake.documented, fake.bare, fake.Generated, fake.CONSTANT = documented, bare, Generated, 3
    bare_module = types.ModuleType("anfc_fake_bare")
    monkeypatch.setitem(sys.modules, "anfc_fake_documented", fake)
    monkeypatch.setitem(sys.modules, "anfc_fake_bare", bare_module)
    problems = build_api.check_docstrings(["anfc_fake_documented", "anfc_fake_bare"])
    assert problems == [
        "anfc_fake_documented.__all__: 'bare' has no docstring",
        "anfc_fake_documented.__all__: 'Generated' has no docstring",
        "anfc_fake_bare: the module has no docstring",
    ], problems


def test_imported_aliases_are_hidden_but_own_objects_are_not(built):
    out, _ = built
    html = (out / "anfc_jax" / "surface.html").read_text()
    assert 'id="SurfaceParams"' in html and 'id="stribeck_friction"' in html
    assert 'id="Array"' not in html  # `Array = jax.Array` is not ours to document


def test_reference_resolution():
    r = build_api.resolve_reference
    assert r("anfc_jax.loop.rollout", "anfc_jax.metrics") == (True, True)
    assert r("plant.RUNAWAY", "anfc_jax.metrics") == (True, True)  # sibling module
    assert r("controllers.anfc.step", "anfc_jax.sim") == (True, True)
    assert r("AnfcGains.working()", "anfc_jax.sim") == (True, True)  # a name of the module
    assert r("sim.no_such_thing", "anfc_jax.metrics") == (True, False)
    assert r("anfc_jax.sim.simulate_batches", "anfc_jax.plots") == (True, False)
    assert r("AnfcGains.workin()", "anfc_jax.sim") == (True, False)
    assert r("lax.scan", "anfc_jax.sim") == (False, True)  # not ours: not checked


def test_architecture_check_catches_stale_names_and_paths(tmp_path):
    page = tmp_path / "ARCHITECTURE.md"
    page.write_text(
        "| `anfc_jax/sim.py` | `anfc_jax.loop.rollout` |\n"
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


# ------------------------------------------------------------------ README and the docs pages


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, re.M | re.S)


def test_readme_is_a_front_door():
    """At most ~200 lines; the two set-up commands; every notebook listed."""
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = next(line for line in ci.splitlines() if "pytest" in line and "venv" in line)
    assert f"```bash\n{test_cmd}\n```" in text  # .ci/run runs README's test command
    assert (
        "```bash\npython3 -m venv .venv && .venv/bin/pip install -q -e . "
        "&& .venv/bin/anfc paper --out anfc-paper\n```"
    ) in text
    notebooks = sorted(p.stem for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
    listed = re.findall(r"^- `(\d\d_\w+)`:", text, re.M)
    assert listed == notebooks


def test_readme_example_runs(paper_runs):
    """README's Python example runs as printed; its batched loop is the suite's `paper_runs`
    program (same batch, key and controller: the same results)."""
    (block,) = _python_blocks(README.read_text())
    assert len(block.splitlines()) <= 25
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(block, "README.md", "exec"), ns)  # noqa: S102 (our own README)
    assert not bool(ns["r"].metrics["diverged"])
    for metric in ("rms_position_error", "rms_force_error", "peak_torque"):
        np.testing.assert_array_equal(ns["rb"].metrics[metric], paper_runs["ctm"].metrics[metric])
    lines = out.getvalue().splitlines()
    assert len(lines) == 4 and lines[2].startswith("anfc [") and lines[3].startswith("ctm [")


def test_controller_example_runs(monkeypatch):
    """docs/controllers.md's plug-in example runs as printed, on a short horizon.

    White-box: the example registers "my_pd" in the process-wide registry, so the test gives
    it a copy of the registry (`registry._KINDS`) and the name is free again afterwards; and
    `simulate` runs 50 steps instead of the example's 10 s, to keep the test cheap."""
    import anfc_jax as anfc
    from anfc_jax.controllers import registry

    monkeypatch.setattr(registry, "_KINDS", dict(registry._KINDS))
    simulate = anfc.simulate
    monkeypatch.setattr(anfc, "simulate", lambda *a, **k: simulate(*a, **{"duration": 0.05, **k}))
    block = _python_blocks((ROOT / "docs" / "controllers.md").read_text())[0]
    ns: dict = {}
    exec(compile(block, "docs/controllers.md", "exec"), ns)  # noqa: S102 (our own docs)
    assert registry.get("my_pd") is ns["MY_PD"]
    assert ns["traj"].tau.shape == (50, 3) and not bool(ns["traj"].metrics["diverged"])
    traj = ns["traj"]
    z = np.asarray(traj.extras["force_integral"], np.float64)  # the record, by name
    e_f = np.asarray(traj.f_des, np.float64) - np.asarray(traj.f_meas, np.float64)
    # the integral the step keeps, ki * sum(e_f dt) with ki = 30 / s and dt = 1 ms; float32 sums
    np.testing.assert_allclose(z, np.cumsum(30.0 * e_f * 1e-3), rtol=1e-4, atol=1e-6)


V0 = json.loads((ROOT / "tests" / "data" / "paper_metrics_v0.json").read_text())


def _cells(v0: dict, kind: str, i: int) -> dict[str, str]:
    m = {k: v[i] for k, v in v0[kind].items()}
    return {
        "rms_pos_mm": f"{m['rms_position_error'] * 1e3:.2f}",
        "rms_force": f"{m['rms_force_error']:.3f}",
        "max_force": f"{m['max_force_error']:.2f}",
        "contact_loss": f"{m['contact_loss_fraction']:.3f}",
        "peak_torque": f"{m['peak_torque']:.1f}",
        "diverged": "yes" if m["diverged"] else "no",
    }


def test_readme_table_is_the_committed_paper_metrics():
    """README's headline table: RMS position (mm) / RMS force (N) / peak torque (N m) of the
    ANFC and computed torque, as `tests/data/paper_metrics_v0.json` gives them."""
    rows = re.findall(r"^\| (\w+) \| ([\d.]+ / [\d.]+ / [\d.]+) \| ([\d.]+ / [\d.]+ / [\d.]+) \|$",
                      README.read_text(), re.M)  # fmt: skip
    assert [r[0] for r in rows] == V0["cases"]
    for i, (_, anfc_cell, ctm_cell) in enumerate(rows):
        for kind, cell in (("anfc", anfc_cell), ("ctm", ctm_cell)):
            c = _cells(V0, kind, i)
            assert cell == f"{c['rms_pos_mm']} / {c['rms_force']} / {c['peak_torque']}", (kind, i)


def test_results_table_is_the_committed_paper_metrics():
    """docs/results.md's full table: its ANFC and computed-torque rows against the same JSON
    (every column it holds; max position error is not in it)."""
    text = (ROOT / "docs" / "results.md").read_text()
    for kind in ("anfc", "ctm"):
        for i, case in enumerate(V0["cases"]):
            c = _cells(V0, kind, i)
            row = re.search(rf"^\| {case} \| {kind} \| (.*) \|$", text, re.M)
            assert row, (case, kind)
            pos, _max_pos, force, max_force, loss, torque, div = row.group(1).split(" | ")
            assert [pos, force, max_force, loss, torque, div] == [
                c["rms_pos_mm"], c["rms_force"], c["max_force"], c["contact_loss"],
                c["peak_torque"], c["diverged"],
            ], (case, kind)  # fmt: skip


@pytest.mark.parametrize(
    "page, table",
    [("docs/rivals.md", "docs/results/rivals/table.md"),
     ("docs/world.md", "docs/results/world/table.md")],
)  # fmt: skip
def test_docs_tables_are_the_committed_tables(page, table):
    """Each row of a committed study table (`anfc compare`, `benchmarks/world_table.py`) is a
    row of the page that shows it; the page names presets NAME_tuned where the tool writes
    NAME:tuned."""
    text = (ROOT / page).read_text()
    rows = [line for line in (ROOT / table).read_text().splitlines() if line.startswith("| ")]
    body = [r.replace(":robust", "_robust").replace(":tuned", "_tuned") for r in rows[1:]]
    assert len(body) > 10
    assert [r for r in body if r not in text.splitlines()] == []


DOC_PAGES = [README, *sorted((ROOT / "docs").glob("*.md")), ROOT / "notebooks" / "README.md"]


def _anchors(page: Path) -> set[str]:
    """The heading anchors of a Markdown page, as GitHub makes them."""
    headings = re.findall(r"^#+ (.+)$", page.read_text(), re.M)
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in headings}


def _broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """Relative Markdown links of `page` whose file, or heading anchor on a Markdown page, does
    not exist."""
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists() or (anchor and path.suffix == ".md" and anchor not in _anchors(path)):
            broken.append(f"{page.relative_to(root)}: {target}")
    return broken


def test_doc_links_resolve(tmp_path):
    assert [b for page in DOC_PAGES for b in _broken_links(page)] == []
    planted = tmp_path / "page.md"
    planted.write_text(
        "# A page\n[ok](page.md#a-page) [web](https://example.org) [gone](missing.md)"
        " [no anchor](#nowhere)\n"
    )
    assert _broken_links(planted, tmp_path) == ["page.md: missing.md", "page.md: #nowhere"]


def test_names_in_the_docs_resolve():
    """Every backticked `anfc_jax.…` name of README and the docs pages resolves (the check
    docs/ARCHITECTURE.md gets, names only: the pages also name output paths such as
    `anfc-paper/`)."""
    stale = [p for page in DOC_PAGES for p in build_api.check_architecture(page)
             if "does not resolve" in p]  # fmt: skip
    assert stale == []


def test_readme_links_every_docs_page():
    text = README.read_text()
    pages = sorted(p.name for p in (ROOT / "docs").glob("*.md"))
    assert [p for p in pages if f"(docs/{p})" not in text] == []


# ------------------------------------------------------------ nothing points outside the repo

# written so that this file does not match itself
_SHARED = re.compile(r"\.\./shared")
_ABSOLUTE = re.compile(r"(?<![\w.~$])/(?:wor[k]|hom[e]|User[s])/[\w.-]")
_UP = re.compile(r"(?:\.\./)+[\w.*-]*(?:/[\w.*-]+)*")


def outside_pointers(root: Path, rel: str, text: str) -> list[str]:
    """The paths in `text` (the file `rel` under `root`) that leave the repository: one into a
    `shared` folder beside the checkout, an absolute /work, /home or /Users path, a `../` path
    that resolves above `root`."""
    found = [f"{rel}: {m.group(0)}" for m in _SHARED.finditer(text)]
    found += [f"{rel}: {m.group(0)}" for m in _ABSOLUTE.finditer(text)]
    base = (root / rel).parent
    for m in _UP.finditer(text):
        target = (base / m.group(0)).resolve()
        if not target.is_relative_to(root.resolve()):
            found.append(f"{rel}: {m.group(0)}")
    return found


def _tracked_text_files() -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")  # fmt: skip
    return [n for n in names if n and (ROOT / n).is_file()]


def test_no_tracked_file_points_outside_the_repository():
    problems, read = [], 0
    for rel in _tracked_text_files():
        data = (ROOT / rel).read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary (figures, Parquet)
        read += 1
        problems += outside_pointers(ROOT, rel, data.decode("utf-8", errors="replace"))
    assert problems == []
    assert read > 100


def test_outside_pointers_are_caught(tmp_path):
    (tmp_path / "docs").mkdir()
    # (the literals are split so that this file does not point outside itself)
    text = ("see ../" "shared/paper/paper.md, /" "work/main/x.json and ../" "../elsewhere.md;\n"
            "fine: ../README.md, ~/.cache/anfc-jax, https://host/" "work/x, $HOME/x\n")  # fmt: skip
    # fmt: off
    assert outside_pointers(tmp_path, "docs/page.md", text) == [
        "docs/page.md: ../" "shared",
        "docs/page.md: /" "work/m",
        "docs/page.md: ../" "../elsewhere.md",
    ]
    # fmt: on
