"""Methods for rare failures: a planted needle found by the default method, subset simulation
against a known probability, every new method deterministic per seed and resumable.

The search tests run the methods on analytic objectives through a stand-in evaluator (no
simulation, nothing compiled); one search on the small real problem of tests/test_falsify.py
(0.2 s horizon, tile 8, the same compiled programs) checks resume through `find_worst`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from anfc_jax.falsify import find_worst, load_config
from anfc_jax.falsify.methods import DEFAULT_METHODS, RARE_METHODS, run_trials
from anfc_jax.falsify.methods.subset import subset_simulation
from anfc_jax.falsify.methods.vertex import vertex_sequence
from anfc_jax.sweep.store import read_table


class _Box:
    def __init__(self, d: int) -> None:
        self.dim = d
        self.gradient_mask = np.ones(d, bool)


class Needle:
    """An evaluator of an analytic margin on [0, 1]^d: a bowl whose smallest value (0.3, no
    violation) is at the corner u = 1, and a narrow dip around c, far from it, below 0 only
    within about 0.1 of c (a failure probability of about 2e-4 for d = 4)."""

    def __init__(self, d: int = 4) -> None:
        self.box = _Box(d)
        self.c = np.array([0.25, 0.7, 0.3, 0.6, 0.4, 0.5][:d])

    def f(self, u: np.ndarray) -> np.ndarray:
        bowl = 0.3 + 0.7 * np.mean((u - 1) ** 2, -1)
        return bowl - 0.6 * np.exp(-np.sum((u - self.c) ** 2, -1) / (2 * 0.15**2))

    def forward(self, u: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        u = np.asarray(u, float).reshape(-1, self.box.dim)
        return self.f(u), {"m": u.sum(1)}

    def value_and_grad(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        u = np.asarray(u, float).reshape(-1, self.box.dim)
        e = np.eye(self.box.dim) * 1e-6
        g = np.stack([(self.f(u + e[j]) - self.f(u - e[j])) / 2e-6 for j in range(len(e))], 1)
        return self.f(u), g, {"m": u.sum(1)}


def _settings(**falsify):
    space = {"mass_factor": {"dist": "uniform", "low": 0.5, "high": 1.0}}
    return load_config({"space": space, "falsify": {"grad_cost": 2.0, **falsify}}).search


def _first_hits(logs) -> np.ndarray:
    out = []
    for log in logs:
        rho, sims = np.concatenate(log.rho), np.cumsum(np.concatenate(log.cost))
        hit = np.nonzero(rho < 0)[0]
        out.append(sims[hit[0]] if len(hit) else np.inf)
    return np.array(out)


def test_default_is_the_portfolio():
    assert DEFAULT_METHODS == ("portfolio",)
    assert _settings().methods == ("portfolio",)


def test_planted_needle_found_by_the_default_not_by_sampling():
    ev, s = Needle(), _settings()
    u = np.random.default_rng(0).random((200_000, 4))
    p = float(np.mean(ev.f(u) < 0))
    assert 5e-5 < p < 5e-4  # rare: uniform sampling at 300 plants succeeds in < 15% of trials
    default = _first_hits(run_trials(ev, "portfolio", list(range(10)), s, 300))
    assert np.mean(default <= 300) >= 0.7, default
    sampled = _first_hits(run_trials(ev, "random", list(range(10)), s, 300))
    assert np.mean(sampled <= 300) <= 0.2, sampled
    # the local searches from the centre are drawn to the bowl's minimum, not the dip
    assert np.mean(_first_hits(run_trials(ev, "cmaes", list(range(10)), s, 300)) <= 300) < 0.5


def test_corner_pocket_found_by_vertex_screening():
    """A failure only within 0.15 of one corner (probability ~5e-4 in 4-D) is among the first
    16 points of the vertex screen."""
    corner = np.array([0.0, 1.0, 0.0, 1.0])

    class Corner(Needle):
        def f(self, u):
            return np.sqrt(np.sum((u - corner) ** 2, -1)) - 0.15 + 0.01 * u.sum(-1)

    hits = _first_hits(run_trials(Corner(), "vertex", list(range(5)), _settings(), 40))
    assert np.all(hits <= 16), hits
    seq = vertex_sequence(3, np.random.default_rng(0), 64)
    assert len(seq) == 8 + 6 and len(np.unique(seq[:8], axis=0)) == 8


@pytest.mark.parametrize("method", RARE_METHODS)
def test_deterministic_and_independent_of_its_group(method):
    """Each trial depends only on (seed, trial, method): the same twice, the same alone as in a
    group of trials run in lockstep (what makes a resumed search equal an uninterrupted one),
    and spends exactly its budget or less."""
    ev, s = Needle(), _settings(subset_n=50)
    a = run_trials(ev, method, [0, 1, 2], s, 120)
    b = run_trials(ev, method, [0, 1, 2], s, 120)
    alone = run_trials(ev, method, [1], s, 120)
    for x, y in ((a[1], b[1]), (a[1], alone[0])):
        np.testing.assert_array_equal(np.concatenate(x.u), np.concatenate(y.u))
        np.testing.assert_array_equal(np.concatenate(x.rho), np.concatenate(y.rho))
    assert all(lg.used <= 120 + 1e-9 for lg in a)
    assert a[0].used >= 120 - 2 * s.grad_cost * s.of("multistart").starts
    other = run_trials(ev, method, [1], _settings(seed=1, subset_n=50), 120)
    assert not np.array_equal(np.concatenate(other[0].u), np.concatenate(alone[0].u))
    # anytime: a smaller budget is a prefix of a larger one
    short = run_trials(ev, method, [1], s, 60)
    n = len(np.concatenate(short[0].u))
    m = min(n, len(np.concatenate(alone[0].u)))
    np.testing.assert_array_equal(np.concatenate(short[0].u)[:m], np.concatenate(alone[0].u)[:m])


def test_pycma_backend_deterministic_and_restarting():
    pytest.importorskip("cma")
    ev, s = Needle(), _settings(cma="pycma", popsize=8)
    a = run_trials(ev, "bipop", [0, 1], s, 200)
    alone = run_trials(ev, "bipop", [1], s, 200)
    np.testing.assert_array_equal(np.concatenate(a[1].u), np.concatenate(alone[0].u))
    assert a[0].used == 200


def test_subset_simulation_covers_a_known_probability():
    """P(sum of d standard normals > t sqrt(d)) = 1 - Phi(t), here 1e-4 in 10-D."""
    d, t = 10, float(norm.isf(1e-4))

    def g(u):
        return t - norm.ppf(u).sum(1) / math.sqrt(d)

    est = subset_simulation(g, d, n=1000, p0=0.1, runs=4, seed=0)
    assert est["low"] <= 1e-4 <= est["high"], est
    assert 0.5e-4 < est["p"] < 2e-4 and est["cov"] < 0.5
    # 4 or 5 levels of 1000 (the first) and 900 new samples: < 20,000 evaluations where plain
    # Monte Carlo needs 1e6 for a CoV of 10%
    assert all(r["levels"] in (4, 5) for r in est["per_run"])
    assert est["evaluations"] == sum(r["evaluations"] for r in est["per_run"]) < 20_000
    # a probability of about 0.5 is estimated at level 0 by plain sampling
    half = subset_simulation(lambda u: u[:, 0] - 0.5, 2, n=1000, runs=2, seed=1)
    assert half["per_run"][0]["levels"] == 1 and half["low"] < 0.5 < half["high"]


def test_bad_rare_settings_name_the_key():
    with pytest.raises(ValueError, match="falsify.subset_p0"):
        _settings(subset_p0=0.3)
    with pytest.raises(ValueError, match="falsify.elite"):
        _settings(elite=0.0)
    with pytest.raises(ValueError, match="falsify.methods"):
        _settings(methods=["anneal"])


def test_resumed_rare_search_equals_uninterrupted(tmp_path):
    """The new methods through `find_worst` on the small real problem of test_falsify.py,
    interrupted after three groups and resumed: the same rows."""
    from tests.test_falsify import CONFIG

    cfg = {**CONFIG, "falsify": {**CONFIG["falsify"], "methods": list(RARE_METHODS),
                                 "budget": 20, "subset_n": 10, "vertices": 4}}  # fmt: skip
    cfg = load_config(cfg)
    full = find_worst(cfg, tmp_path / "a", witnesses=False)
    assert set(full["methods"]) == set(RARE_METHODS)
    seen = []

    def crash(method, group):
        seen.append((method, group))
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        find_worst(cfg, tmp_path / "b", witnesses=False, on_group=crash)
    find_worst(cfg, tmp_path / "b", resume=True, witnesses=False)
    a = read_table(tmp_path / "a" / "evaluations.parquet")
    b = read_table(tmp_path / "b" / "evaluations.parquet")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_probability_command_writes_an_interval(tmp_path, capsys):
    """`anfc falsify --probability` on the small real problem: strict probability.json with the
    estimate inside its interval; a second run into the same DIR needs --resume; --margin and
    --probability together are refused in one line."""
    from anfc_jax.cli import main
    from anfc_jax.jsonio import loads
    from tests.test_falsify import CONFIG_TOML

    path = tmp_path / "planted.toml"
    path.write_text(CONFIG_TOML)
    out = tmp_path / "p"
    args = ["--no-cache", "falsify", str(path), "--out", str(out), "--probability", "--quiet",
            "--set", "falsify.subset_n=10", "--set", "falsify.trials=2"]  # fmt: skip
    assert main(args) == 0
    res = loads((out / "probability.json").read_text())
    assert res["runs"] == 2 and res["evaluations"] >= 20
    assert 0.0 < res["p"] <= 1.0  # the planted box fails often: a positive estimate
    assert res["low"] <= res["p"] <= res["high"]
    assert "P(failure) = " in capsys.readouterr().out
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "already holds a probability" in err and "\n" not in err
    assert main([*args, "--resume", "--margin"]) == 2
    assert "choose one" in capsys.readouterr().err


def test_subset_simulation_agrees_with_openturns():
    """Our subset simulation against OpenTURNS's `SubsetSampling` (the oracle) on a nonlinear
    limit state in standard normal space, P(4.2 - x0 - 0.2 x1^2 + 0.3 x1 < 0) ~ 6e-4: the two
    estimates agree within three of their combined coefficients of variation (both are seeded:
    the check is deterministic, the margin is the estimators' own spread)."""
    ot = pytest.importorskip("openturns")
    f = ot.SymbolicFunction(["x0", "x1"], ["4.2 - x0 - 0.2 * x1^2 + 0.3 * x1"])
    event = ot.ThresholdEvent(ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(2))),
                              ot.Less(), 0.0)  # fmt: skip
    ot.RandomGenerator.SetSeed(0)
    algo = ot.SubsetSampling(event)
    algo.setMaximumOuterSampling(4000)
    algo.setConditionalProbability(0.1)
    algo.run()
    oracle = algo.getResult()
    p_ot, cov_ot = oracle.getProbabilityEstimate(), oracle.getCoefficientOfVariation()

    def g(u):
        x = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
        return 4.2 - x[:, 0] - 0.2 * x[:, 1] ** 2 + 0.3 * x[:, 1]

    ours = subset_simulation(g, 2, n=1000, p0=0.1, runs=4, seed=0)
    assert 1e-4 < p_ot < 3e-3 and 1e-4 < ours["p"] < 3e-3  # the problem is rare, not empty
    spread = math.sqrt(ours["cov"] ** 2 + cov_ot**2)
    assert abs(math.log(ours["p"] / p_ot)) < 3 * spread, (ours["p"], p_ot, spread)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # each of these used to hang (1.0, 0.7), return a probability (-0.5), divide by zero
        # (p0 = 0, n = 0) or return None everywhere (runs = 0)
        ({"n": 1, "p0": 1.0}, "p0 = 1 is out of range: allowed a number in (0, 1)"),
        ({"n": 1, "p0": 0.7}, "n * p0 = 0.7 (n = 1, p0 = 0.7) must be at least 1: each level "
                              "needs a seed (a usable estimate needs n * p0 >= 10)"),
        ({"p0": -0.5}, "p0 = -0.5 is out of range: allowed a number in (0, 1)"),
        ({"p0": 0}, "p0 = 0 is out of range: allowed a number in (0, 1)"),
        ({"n": 0}, "n = 0 is out of range: allowed an integer >= 1"),
        ({"runs": 0}, "runs = 0 is out of range: allowed an integer >= 1"),
        ({"n": 100, "p0": 0.3}, "p0 = 0.3 must be 1 / k for an integer k >= 2 that divides "
                                "n = 100 (n / k chains of k states per level)"),
        ({"n": 10, "p0": 0.96}, "p0 = 0.96 must be 1 / k for an integer k >= 2 that divides "
                                "n = 10 (n / k chains of k states per level)"),
    ],
)  # fmt: skip
def test_subset_arguments_are_refused_before_anything_runs(kwargs, message):
    """`failure_probability` (before the config is read or anything compiled) and
    `subset_simulation` (before g is called) refuse what cannot give an estimate."""
    from anfc_jax.falsify.probability import failure_probability
    from tests.test_falsify import CONFIG

    with pytest.raises(ValueError) as e:
        failure_probability(CONFIG, **kwargs)
    assert str(e.value) == message

    def g(u):
        raise AssertionError("g called")

    with pytest.raises(ValueError) as e:
        subset_simulation(g, 2, **kwargs)
    assert str(e.value) == message


def test_no_failure_gives_the_one_sided_clopper_pearson_bound():
    """Where no run finds a failure the answer is "0 of N failed; failure rate < X% at 95%",
    X the exact binomial bound on the first level's plants (scipy's two-sided 90% exact
    interval has the one-sided 95% bound as its upper end), not "0% [0%, -]"."""
    from scipy.stats import binomtest

    from anfc_jax.falsify.probability import describe

    res = subset_simulation(lambda u: np.ones(len(u)), 2, n=100, p0=0.1, runs=2, seed=0)
    assert res["p"] == 0.0 and res["low"] == 0.0
    assert res["interval"] == "one-sided Clopper-Pearson"
    assert (res["first_level"], res["first_level_failed"]) == (200, 0)
    oracle = binomtest(0, 200).proportion_ci(confidence_level=0.9, method="exact").high
    assert res["high"] == pytest.approx(oracle, rel=1e-9)
    assert describe(res) == (
        f"0 of 200 failed; failure rate < {100 * oracle:.3g}% at 95% (one-sided "
        "Clopper-Pearson on the plants drawn from the whole box; subset simulation found no "
        f"failure in {res['evaluations']} simulations)"
    )
    # a failing problem keeps its log-normal interval
    half = subset_simulation(lambda u: u[:, 0] - 0.5, 2, n=100, runs=3, seed=1)
    assert half["interval"] == "log-normal" and half["low"] < half["p"] < half["high"]


def test_probability_command_reports_the_bound_when_nothing_fails(tmp_path, capsys, monkeypatch):
    """`anfc falsify --probability` prints and stores the one-sided bound when no plant fails
    (the estimator here on a margin that never fails, so nothing is compiled)."""
    from anfc_jax.cli import main
    from anfc_jax.falsify import probability
    from anfc_jax.jsonio import loads
    from tests.test_falsify import CONFIG_TOML

    def never_fails(cfg, *, n, p0, runs, seed):
        return subset_simulation(lambda u: np.ones(len(u)), cfg.box.dim, n=n, p0=p0,
                                 runs=runs, seed=seed)  # fmt: skip

    monkeypatch.setattr(probability, "failure_probability", never_fails)
    path = tmp_path / "planted.toml"
    path.write_text(CONFIG_TOML)
    out = tmp_path / "p"
    args = ["--no-cache", "falsify", str(path), "--out", str(out), "--probability", "--quiet",
            "--set", "falsify.subset_n=10", "--set", "falsify.trials=2"]  # fmt: skip
    assert main(args) == 0
    line = capsys.readouterr().out.splitlines()[0]
    res = loads((out / "probability.json").read_text())
    bound = 1 - 0.05 ** (1 / 20)
    assert line.startswith(f"0 of 20 failed; failure rate < {100 * bound:.3g}% at 95% ")
    assert res["summary"] == line and res["high"] == pytest.approx(bound)
    assert res["interval"] == "one-sided Clopper-Pearson" and res["p"] == 0.0
