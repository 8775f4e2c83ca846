"""Search methods as plug-ins: a method written here, registered and run through `anfc falsify`;
the registry's refusals; the seed ids reproducing a stored benchmark; a method's own settings
table; the existing configs still loading; the surrogate's pool bounded by its memory.

The one search here runs on the small real problem of tests/test_falsify.py (0.2 s horizon,
tile 8, five methods' witnesses), so it reuses that module's compiled programs.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from anfc_jax.falsify import load_config
from anfc_jax.falsify.methods import ALL_METHODS, run_trials
from anfc_jax.falsify.registry import (
    Method,
    get,
    memory_limit,
    names,
    register,
    setting,
    unregister,
)
from anfc_jax.falsify.search import Trials, trial_rng
from anfc_jax.sweep.store import read_table
from tests.test_falsify import CONFIG, CONFIG_TOML
from tests.test_falsify_rare import Needle

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class DiagonalSettings:
    points: int = setting(4, lo=1, hi=1000, doc="points on the cube's diagonal first")


def run_diagonal(t: Trials, s: DiagonalSettings) -> None:
    """Points on the cube's diagonal, then uniform points."""
    line = np.linspace(0.0, 1.0, s.points)[:, None].repeat(t.dim, 1)
    t.forward([line[: t.room(log)] for log in t.logs], "diagonal")
    t.forward([r.random((t.room(log), t.dim)) for r, log in zip(t.rngs, t.logs, strict=True)],
              "uniform")  # fmt: skip


@pytest.fixture
def diagonal():
    method = register(Method("diagonal", seed_id=1000, run=run_diagonal,
                             settings=DiagonalSettings))  # fmt: skip
    yield method
    unregister("diagonal")


def test_a_method_written_here_runs_through_anfc_falsify(diagonal, tmp_path, capsys):
    """Registered from outside the package, the method is a name of ``falsify.methods`` with its
    own table ``[falsify.diagonal]``; its trials draw from its seed id; the report lists it."""
    from anfc_jax.cli import main

    path = tmp_path / "planted.toml"
    path.write_text(CONFIG_TOML)
    out = tmp_path / "o"
    methods = '["diagonal", "random", "sobol", "cmaes", "hybrid"]'
    args = ["--no-cache", "falsify", str(path), "--out", str(out), "--quiet",
            "--set", f"falsify.methods={methods}", "--set", "falsify.diagonal.points=3",
            "--set", "falsify.trials=2", "--set", "falsify.budget=6"]  # fmt: skip
    assert main(args) == 0
    assert str(out / "report.md") in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["diagonal"]["trials"] == 2
    assert summary["methods"]["diagonal"]["n_simulations"] == 12
    t = read_table(out / "evaluations.parquet")
    names_u = [f"u.{n}" for n in ("mass_factor", "surface.stiffness", "change_time")]
    for trial in (0, 1):
        rows = np.nonzero((t["method"] == "diagonal") & (t["trial"] == trial))[0]
        rows = rows[np.argsort(t["index"][rows])]
        u = np.stack([t[n][rows] for n in names_u], -1)
        assert list(t["phase"][rows]) == ["diagonal"] * 3 + ["uniform"] * 3
        np.testing.assert_array_equal(u[:3], np.linspace(0, 1, 3)[:, None].repeat(3, 1))
        # the uniform points come from SeedSequence([seed, trial, 1000])
        rng = np.random.default_rng(np.random.SeedSequence([0, trial, 1000]))
        np.testing.assert_array_equal(u[3:], rng.random((3, 3)))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["falsify"]["diagonal"] == {"points": 3}
    assert "| diagonal |" in (out / "report.md").read_text()


def test_the_registry_refuses_taken_names_and_seed_ids(diagonal):
    with pytest.raises(ValueError) as e:
        register(Method("cmaes", seed_id=1001, run=run_diagonal))
    assert str(e.value) == (
        "search method name 'cmaes' is taken, by seed id 2 from anfc_jax.falsify.methods.cmaes: "
        "choose another name"
    )
    with pytest.raises(ValueError) as e:
        register(Method("other", seed_id=1000, run=run_diagonal))
    assert str(e.value) == (
        "search method 'other': seed_id = 1000 is taken, by 'diagonal' from "
        f"{__name__}: choose another (100 or more for a method of your own)"
    )
    with pytest.raises(ValueError, match="'budget' is a \\[falsify\\] key"):
        register(Method("budget", seed_id=1001, run=run_diagonal))

    @dataclasses.dataclass(frozen=True)
    class Plain:
        points: int = 3

    with pytest.raises(ValueError, match="Plain.points is not a setting"):
        register(Method("plain", seed_id=1001, run=run_diagonal, settings=Plain))

    @dataclasses.dataclass(frozen=True)
    class Broken:
        points: int = setting(5, lo=1, hi=3)

    with pytest.raises(ValueError) as e:
        register(Method("plain", seed_id=1001, run=run_diagonal, settings=Broken))
    assert str(e.value) == (
        "config.falsify.plain.points (its default) = 5 is out of range: allowed an integer in "
        "[1, 3]"
    )
    assert "other" not in names() and "plain" not in names()
    with pytest.raises(ValueError, match="search method 'nope' is unknown: allowed random, "):
        get("nope")


def test_seed_ids_reproduce_the_stored_needle_benchmark():
    """Each package method's seed id is its position in the list the stored results were made
    with: benchmarks/falsify_bench_rare.json's needle (50 trials at budget 100) reproduces
    exactly for the methods that only sample (no linear algebra whose rounding may differ
    between machines)."""
    assert [get(m).seed_id for m in ALL_METHODS] == list(range(len(ALL_METHODS)))
    stored = json.loads((ROOT / "benchmarks" / "falsify_bench_rare.json").read_text())
    stored = stored["problems"]["needle4d"]["budgets"]["100"]
    space = {"mass_factor": {"dist": "uniform", "low": 0.5, "high": 1.0}}
    s = load_config({"space": space, "falsify": {"grad_cost": 1.0}}).search
    for m in ("random", "sobol", "vertex", "cem"):
        logs = run_trials(Needle(), m, list(range(50)), s, 100)
        best = np.array([np.concatenate(lg.rho).min() for lg in logs])
        want = stored[m]
        assert float(best.min()) == want["worst_value_min"], m
        assert float(np.median(best)) == want["worst_value_median"], m
        assert float(np.quantile(best, 0.9)) == want["worst_value_q90"], m
        assert float(np.mean(best < 0)) == want["falsification_rate"], m
    # and a trial's generator is the one SeedSequence([seed, trial, seed id]) gives
    a = trial_rng(7, 3, "portfolio").random(4)
    np.testing.assert_array_equal(a, np.random.default_rng([7, 3, 12]).random(4))


def test_a_method_table_overrides_the_shared_key_for_that_method_alone():
    raw = copy.deepcopy(CONFIG)
    raw["falsify"]["cmaes"] = {"sigma": 0.2}
    s = load_config(raw).search
    assert s.of("cmaes").sigma == 0.2 and s.of("ipop").sigma == 0.3
    assert s.of("hybrid").sigma == 0.1  # hybrid's step is the shared key hybrid_sigma
    canon = load_config(raw).canonical["falsify"]
    assert canon["cmaes"] == {"sigma": 0.2, "popsize": 8} and "hybrid" not in canon
    raw["falsify"]["cmaes"] = {"sigmaa": 0.2}
    with pytest.raises(ValueError) as e:
        load_config(raw)
    assert str(e.value) == "config.falsify.cmaes.sigmaa is unknown: allowed sigma, popsize"
    raw["falsify"]["cmaes"] = {"sigma": 2.0}
    with pytest.raises(ValueError, match=r"config.falsify.cmaes.sigma = 2 is out of range"):
        load_config(raw)
    del raw["falsify"]["cmaes"]
    raw["falsify"]["cmaess"] = {"sigma": 0.2}
    with pytest.raises(ValueError, match=r"config.falsify.cmaess is unknown: allowed methods, "):
        load_config(raw)


# (the *_mc.toml beside them are the Monte Carlo sweeps over the same boxes)
FALSIFY_CONFIGS = [p for p in sorted((ROOT / "sweeps").glob("falsify_*.toml"))
                   if not p.stem.endswith("_mc")]  # fmt: skip


@pytest.mark.parametrize("path", FALSIFY_CONFIGS, ids=lambda p: p.stem)
def test_every_stored_falsify_config_still_loads(path):
    """The [falsify] keys of the stored configs parse as before: the canonical table (what the
    config hash covers) holds exactly the search's keys and the shared method keys."""
    from anfc_jax.falsify.config import SEARCH_DEFAULTS
    from anfc_jax.falsify.registry import SHARED

    cfg = load_config(path)
    assert set(cfg.canonical["falsify"]) == set(SEARCH_DEFAULTS) | set(SHARED)


def test_a_pool_too_large_for_memory_is_refused_with_the_figure():
    """``falsify.pool = 10000000`` used to allocate 6.5 GB and die with a MemoryError; now the
    config is refused before anything runs, with the estimate and the limit."""
    raw = copy.deepcopy(CONFIG)
    raw["falsify"].update(methods=["portfolio"], pool=10_000_000, budget=100_000)
    need = 8.0 * 10_000_000 * (4 * 100_000 + 3 * 3)  # 32 TB: beyond any machine
    with pytest.raises(ValueError) as e:
        load_config(raw)
    assert str(e.value) == (
        f"config.falsify: method portfolio would need about {need / 1e9:.3g} GB for pool = "
        "10000000 candidates against up to 100000 evaluated plants (4 x 8 bytes x pool x budget) "
        f"in 3 dimensions, over the limit of {memory_limit() / 1e9:.3g} GB (half this "
        "machine's memory): lower falsify.pool or the budget"
    )
    raw["falsify"]["pool"] = 1024
    assert load_config(raw).search.of("portfolio").pool == 1024


def test_a_method_that_overspends_its_budget_is_stopped(diagonal):
    """`Trials.forward` refuses more points than a trial's budget has room for, naming the
    method and the trial (on the analytic needle: nothing is simulated)."""

    def greedy(t: Trials, s: DiagonalSettings) -> None:
        t.forward([np.full((t.budget + 1, t.dim), 0.5) for _ in t.logs], "greedy")

    register(Method("greedy", seed_id=1001, run=greedy, settings=DiagonalSettings))
    try:
        s = load_config({"space": {"mass_factor": {"dist": "uniform", "low": 0.5,
                                                   "high": 1.0}}}).search  # fmt: skip
        with pytest.raises(ValueError) as e:
            run_trials(Needle(), "greedy", [3], s, 10)
        assert str(e.value) == (
            "search method greedy: trial 3 asked for 11 evaluations with 10 left of its "
            "budget of 10"
        )
        logs = run_trials(Needle(), "diagonal", [0, 1], s, 10)
        assert [lg.used for lg in logs] == [10.0, 10.0]
    finally:
        unregister("greedy")
