"""Shared, session-scoped rollouts: each compiled function is built once for the whole suite."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import pytest  # noqa: E402

import anfc_jax as anfc  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "regression: compares against stored or independently computed numbers; .ci/run reruns "
        "these under other code generation (ANFC_XLA_FUSION=0, ANFC_TEST_TILE, host devices)",
    )
    # ANFC_TEST_TILE=N runs every stacked batch N members at a time (CPU default 256): another
    # compiled program for the same closed loop, so the regression tests see other codegen
    tile = os.environ.get("ANFC_TEST_TILE")
    if tile:
        import anfc_jax.sim

        anfc_jax.sim.default_tile = lambda: int(tile)


@pytest.fixture(scope="session")
def paper_batch() -> anfc.Scenario:
    return anfc.stack_scenarios([anfc.paper_scenario(c) for c in anfc.PAPER_CASES])


@pytest.fixture(scope="session")
def paper_runs(paper_batch) -> dict[str, anfc.Trajectory]:
    """The six paper cases, 10 s, working ANFC preset and computed torque, recorded."""
    key = jax.random.PRNGKey(0)
    return {
        "anfc": anfc.simulate_batch(paper_batch, "anfc", key=key),
        "ctm": anfc.simulate_batch(paper_batch, "ctm", key=key),
    }


@pytest.fixture(autouse=True)
def _export_cache_off_after_each_test():
    """`anfc ...` commands run in-process turn on the export cache: keep it to that test."""
    from anfc_jax import export_cache

    yield
    export_cache.enable(None)
