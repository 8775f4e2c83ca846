"""Every notebook in notebooks/ runs top to bottom with small sizes, and uses the public API only.

The notebooks are jupytext percent-format `.py` files; each is read into a notebook in memory
and executed with nbclient in a fresh `python3` kernel of this interpreter, with
``ANFC_NB_SMALL=1`` (their parameters cell then picks small sizes and short durations) and
``ANFC_NB_OUT`` pointing at a temporary directory for anything they write.

To keep the wall time down, the notebooks run in two lanes at once (two kernels, one per core),
and the kernels share a JAX persistent compilation cache in a temporary directory, so a
function that two notebooks compile identically (01 and 02 run the same six-case batch) is
compiled once.
"""

from __future__ import annotations

import asyncio
import os
import re
import time
from pathlib import Path
from typing import Any

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("[0-9][0-9]_*.py"))
# Two lanes run concurrently; within a lane, notebooks run in order (02 reuses 01's compiled
# six-case batch through the cache); 04 (a gradient through the closed loop) is the longest,
# 05 (a worst-case search) shares its lane.
# Notebooks not named here join the shorter lane.
LANES = (("01", "02", "03"), ("04", "05"))
CELL_TIMEOUT_S = 600

PRIVATE_USE = re.compile(
    r"\b(anfc_jax|anfc|plots|fuzzy|sweep|tune)(\.\w+)*\._(?!_)\w"  # anfc._pytree, not __version__
    r"|from\s+anfc_jax[\w.]*\s+import\s+\(?[^)\n]*\b_(?!_)\w"  # from anfc_jax.sim import _run
)


def _lanes() -> list[list[Path]]:
    by_prefix = {p.name[:2]: p for p in NOTEBOOKS}
    lanes = [[by_prefix.pop(n) for n in lane if n in by_prefix] for lane in LANES]
    for p in by_prefix.values():
        min(lanes, key=len).append(p)
    return [lane for lane in lanes if lane]


def _kernel_env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        ANFC_NB_SMALL="1",
        ANFC_NB_OUT=str(tmp / "out"),
        JAX_COMPILATION_CACHE_DIR=str(tmp / "jax-cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        # inline figures (the suite's conftest sets Agg for its own process)
        MPLBACKEND="module://matplotlib_inline.backend_inline",
    )
    return env


async def _run_lane(lane: list[Path], env: dict[str, str], results: dict[str, Any]) -> None:
    for path in lane:
        nb = jupytext.read(path)
        client = nbclient.NotebookClient(
            nb,
            kernel_name="python3",
            timeout=CELL_TIMEOUT_S,
            resources={"metadata": {"path": str(path.parent)}},
        )
        t0 = time.perf_counter()
        try:
            await client.async_execute(env=env)
            err = None
        except Exception as e:  # CellExecutionError, a dead kernel, a timeout
            err = e
        results[path.stem] = (nb, err, time.perf_counter() - t0)


@pytest.fixture(scope="module")
def executed(tmp_path_factory) -> dict[str, Any]:
    """{notebook stem: (executed notebook, exception or None, wall time in s)}."""
    tmp = tmp_path_factory.mktemp("notebooks")
    env = _kernel_env(tmp)
    results: dict[str, Any] = {}

    async def main() -> None:
        await asyncio.gather(*(_run_lane(lane, env, results) for lane in _lanes()))

    asyncio.run(main())
    for stem, (_, err, wall) in sorted(results.items()):
        print(f"{stem}: {wall:.1f} s{'' if err is None else ' (failed)'}")
    return results


def test_notebooks_readme_lists_exactly_the_notebooks_there_are():
    """notebooks/README.md's table names every notebook in notebooks/, and no missing one."""
    listed = re.findall(r"^\| `(\d\d_\w+\.py)` \|", (NB_DIR / "README.md").read_text(), re.M)
    assert listed == [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_starts_with_a_parameters_cell_that_reads_the_small_switch(path):
    nb = jupytext.read(path)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cell"
    assert "parameters" in code[0].metadata.get("tags", []), "first code cell is not tagged"
    assert "ANFC_NB_SMALL" in code[0].source
    assert all(not c.get("outputs") for c in code), "outputs must not be stored"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_uses_the_public_api_only(path):
    hits = [
        line.strip()
        for line in path.read_text().splitlines()
        if not line.lstrip().startswith("#") and PRIVATE_USE.search(line)
    ]
    assert not hits, f"private names used in {path.name}: {hits}"


def test_private_use_pattern_catches_private_names():
    for bad in (
        "from anfc_jax._pytree import cast_floats",
        "import anfc_jax._pytree",
        "x = anfc._pytree.cast_floats(sc)",
        "from anfc_jax.sim import simulate, _run",
        "anfc_jax.sim._finish(r)",
    ):
        assert PRIVATE_USE.search(bad), bad
    for good in (
        "import anfc_jax as anfc",
        "from anfc_jax import plots",
        "anfc.simulate(sc)",
        "anfc.__version__",
    ):
        assert not PRIVATE_USE.search(good), good


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_top_to_bottom_with_small_sizes(path, executed):
    nb, err, wall = executed[path.stem]
    if err is not None:
        pytest.fail(f"{path.name} failed after {wall:.0f} s:\n{err}", pytrace=False)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    errors = [o for o in outputs if o.get("output_type") == "error"]
    assert not errors, errors
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert images, f"{path.name} drew no figure"
    # every cell that shows a figure shows it inline (a library call switching matplotlib to a
    # file-only backend would silently blank the figures after it); optional ipywidgets cells
    # only draw when ipywidgets is installed
    blank = [
        i
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code"
        and "plt.show()" in c.source
        and "ipywidgets" not in c.source
        and not any("image/png" in o.get("data", {}) for o in c.get("outputs", []))
    ]
    assert not blank, f"{path.name}: cells {blank} call plt.show() but display no figure"
