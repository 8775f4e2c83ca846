"""Sweep statistics and designs: interval coverage, Sobol' indices (Ishigami, against SALib),
DGSM against finite differences, importance sampling, quasi-random sweeps bitwise invariant.

Only the last tests run the simulator: one sweep layout shared with tests/test_sweep_run.py
(0.3 s, tile 8, noisy: its compiled ANFC chunk function is reused when both modules run in one
process), one gradient program (0.2 s, 4 rows) and one 4-device sweep in a subprocess.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from test_sweep_run import BASE, SPACE

from anfc_jax.metrics import meets_spec
from anfc_jax.sweep import dgsm, importance, intervals, sobol
from anfc_jax.sweep.config import load_config
from anfc_jax.sweep.design import Design
from anfc_jax.sweep.report import write_report
from anfc_jax.sweep.space import ParameterSpace
from anfc_jax.sweep.store import read_table
from anfc_jax.sweep.summary import controller_stats, rate_table

ISHIGAMI_S1 = np.array([0.3139, 0.4424, 0.0])
ISHIGAMI_ST = np.array([0.5576, 0.4424, 0.2437])


def ishigami(u: np.ndarray) -> np.ndarray:
    x = -np.pi + 2 * np.pi * u
    return np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])


# ------------------------------------------------------------------------ intervals


@pytest.mark.parametrize(("p", "n"), [(0.03, 300), (0.3, 80), (0.9, 1000)])
def test_rate_intervals_cover_a_known_bernoulli_rate_at_their_level(p, n):
    rng = np.random.default_rng(12345)
    ks = rng.binomial(n, p, size=2000)
    wilson = [intervals.wilson_interval(k, n) for k in ks]
    cp = [intervals.clopper_pearson_interval(k, n) for k in ks]
    cover_w = np.mean([lo <= p <= hi for lo, hi in wilson])
    cover_cp = np.mean([lo <= p <= hi for lo, hi in cp])
    se = math.sqrt(0.95 * 0.05 / len(ks))
    assert abs(cover_w - 0.95) < 4 * se + 0.01, cover_w  # Wilson: close to nominal
    assert cover_cp >= 0.95 - 3 * se, cover_cp  # Clopper-Pearson: at least nominal
    # each interval is the textbook one: scipy's binomtest, an independent implementation
    from scipy.stats import binomtest

    for k in np.unique(ks)[:: max(1, len(np.unique(ks)) // 8)]:
        ci = binomtest(int(k), n).proportion_ci(0.95, method="wilson")
        cp_ci = binomtest(int(k), n).proportion_ci(0.95, method="exact")
        # both are closed-form or root-found doubles: 1e-9 of a rate is rounding
        np.testing.assert_allclose(intervals.wilson_interval(k, n), (ci.low, ci.high), atol=1e-9)
        np.testing.assert_allclose(
            intervals.clopper_pearson_interval(k, n), (cp_ci.low, cp_ci.high), atol=1e-9
        )


def test_rate_interval_edges_and_runs_to_halve():
    assert intervals.wilson_interval(0, 100)[0] == 0.0 and intervals.wilson_interval(0, 100)[1] > 0
    assert intervals.clopper_pearson_interval(100, 100) == (pytest.approx(0.9637, abs=1e-4), 1.0)
    # width ~ 1 / sqrt(n) inside (0, 1): about 4x the runs; ~ 1 / n at 0: about 2x
    assert 3.6 * 1000 < intervals.runs_to_halve(300, 1000) < 4.4 * 1000
    assert 1.6 * 1000 < intervals.runs_to_halve(0, 1000) < 2.6 * 1000
    r = intervals.rate_interval(30, 1000, method="clopper-pearson")
    assert r["method"] == "clopper-pearson" and r["lo"] == r["clopper_pearson"][0]
    with pytest.raises(ValueError, match="method = 'exact' is unknown"):
        intervals.rate_interval(3, 10, method="exact")
    with pytest.raises(ValueError, match="level"):
        intervals.wilson_interval(3, 10, level=1.5)


def test_quantile_intervals_are_distribution_free():
    rng = np.random.default_rng(7)
    for q, dist in ((0.5, rng.standard_exponential), (0.95, rng.standard_normal)):
        truth = -math.log(1 - q) if q == 0.5 else 1.6448536269514722
        hits = 0
        for _ in range(1000):
            r = intervals.quantile_interval(dist(200), q)
            hits += r["lo"] <= truth <= r["hi"]
        assert hits / 1000 >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / 1000), (q, hits)
    # diverged rows (+inf) sort last: a high quantile's interval may end at +inf
    v = np.r_[np.arange(98.0), np.inf, np.inf]
    assert intervals.quantile_interval(v, 0.99)["hi"] == np.inf
    assert intervals.quantile_interval(v, 0.5)["value"] == 49.0


def test_success_has_one_definition_that_every_statistic_counts():
    """`meets_spec`: not diverged and every bounded metric below its bound (equal fails, NaN
    fails, a diverged row fails whatever its metrics); the rate table, the per-controller
    rate and the Sobol' failure indicator count exactly those rows."""
    force = np.array([0.5, 0.5, 1.0, np.nan, 0.99, 0.2])
    pos = np.array([1e-3, 1e-3, 1e-3, 1e-3, 0.02, 5e-3])
    t = {
        "index": np.arange(6),
        "controller": np.array(["a", "a", "a", "b", "b", "b"]),
        "diverged": np.array([False, True, False, False, False, False]),
        "rms_force_error": force,
        "rms_position_error": pos,
        **{m: np.ones(6) for m in ("max_position_error", "max_force_error", "peak_torque")},
        "contact_loss_fraction": np.zeros(6),
    }
    spec = {"rms_force_error": 1.0, "rms_position_error": 0.01}
    ok = meets_spec(t, spec)
    np.testing.assert_array_equal(ok, [True, False, False, False, False, True])
    rates = rate_table(t, spec)
    per = controller_stats(t, ["a", "b"], spec)
    for c, rows in (("a", slice(0, 3)), ("b", slice(3, 6))):
        assert rates[c]["success"]["k"] == int(ok[rows].sum()) == 1
        assert per[c]["success_rate"] == pytest.approx(1 / 3)
    np.testing.assert_array_equal(sobol.sensitivity_outputs(t, spec)["failure"], ~ok)


# ------------------------------------------------------------------- Sobol' indices


def test_sobol_indices_of_ishigami_match_salib_and_the_known_values():
    pytest.importorskip("SALib")
    from SALib.analyze import sobol as salib_sobol
    from SALib.sample import sobol as salib_sample

    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3}
    x = salib_sample.sample(problem, 4096, calc_second_order=False, seed=3)
    y = ishigami((x + np.pi) / (2 * np.pi))
    ours = sobol.sobol_indices(y, 3, n_boot=200)
    ref = salib_sobol.analyze(problem, y, calc_second_order=False, seed=3)
    np.testing.assert_allclose(ours["S1"], ref["S1"], atol=1e-12)
    np.testing.assert_allclose(ours["ST"], ref["ST"], atol=1e-12)
    # bootstrap half-widths agree with SALib's to Monte Carlo error
    np.testing.assert_allclose(ours["S1_conf"], ref["S1_conf"], rtol=0.35)
    np.testing.assert_allclose(ours["ST_conf"], ref["ST_conf"], rtol=0.35)


def test_our_saltelli_design_recovers_the_ishigami_indices_within_their_intervals():
    n_base, d = 4096, 3
    design = Design("saltelli")
    u = design.unit_points(11, np.arange(n_base * (d + 2)), d, None)
    # the layout: A, AB_1..AB_d (column i from B), B in each block
    blocks = u.reshape(n_base, d + 2, d)
    a, b = blocks[:, 0], blocks[:, -1]
    for i in range(d):
        expect = a.copy()
        expect[:, i] = b[:, i]
        np.testing.assert_array_equal(blocks[:, 1 + i], expect)
    s = sobol.sobol_indices(ishigami(u), d, n_boot=300)
    for name, truth in (("S1", ISHIGAMI_S1), ("ST", ISHIGAMI_ST)):
        assert np.all(s[f"{name}_lo"] <= truth + 0.005) and np.all(truth - 0.005 <= s[f"{name}_hi"])
        np.testing.assert_allclose(s[name], truth, atol=0.04)


def test_first_order_from_given_data_on_a_sobol_sample():
    u = Design("sobol").unit_points(5, np.arange(8192), 3, None)
    y = ishigami(u)
    for k in range(3):
        r = sobol.first_order_given_data(u[:, k], y, n_boot=100)
        assert r["S1_lo"] - 0.02 <= ISHIGAMI_S1[k] <= r["S1_hi"] + 0.02, (k, r)


# --------------------------------------------------------------------------- designs


@pytest.mark.parametrize("kind", ["sobol", "halton", "lhs", "saltelli", "random"])
def test_design_rows_are_pure_functions_of_seed_and_index(kind):
    n = 48 if kind != "saltelli" else 6 * 8
    space = ParameterSpace.from_dict({**SPACE, "design": kind}, n=n)
    sc, values, keys = space.sample_with_keys(3, np.arange(n))
    rng = np.random.default_rng(0)
    for _ in range(3):  # any subset, any order, any batch: the same rows
        idx = rng.permutation(n)[: rng.integers(1, n)]
        _, v2, k2 = space.sample_with_keys(3, idx)
        for name in SPACE:
            np.testing.assert_array_equal(v2[name], values[name][idx])
        np.testing.assert_array_equal(k2, keys[idx])
    u = space.unit_points(3, np.arange(n))
    assert u.shape == (n, 4) and u.min() >= 0 and u.max() < 1
    # the design's columns are the sorted names, whatever the table's order (manifests sort it)
    rev = ParameterSpace.from_dict({"design": kind, **dict(reversed(SPACE.items()))}, n=n)
    assert rev.random_names == tuple(sorted(SPACE))
    _, v3 = rev.sample(3, np.arange(n))
    for name in SPACE:
        np.testing.assert_array_equal(v3[name], values[name])
    if kind == "lhs":  # one point per stratum in every column
        for k in range(4):
            assert sorted(np.floor(u[:, k] * n).astype(int)) == list(range(n))
    if kind == "sobol":
        from scipy.stats import qmc

        ref = qmc.Sobol(4, scramble=True, rng=np.random.default_rng(3)).random_base2(6)[:n]
        np.testing.assert_array_equal(u, ref)
    if kind == "saltelli":  # the rows built from A_j share A_j's noise key
        kb = keys.reshape(-1, 6, 2)
        assert (kb[:, :5] == kb[:, :1]).all() and (kb[:, 5] != kb[:, 0]).any()


@pytest.mark.parametrize(
    ("design", "n", "match"),
    [
        ("sobl", 16, r"config.space.design.kind = 'sobl' is unknown: allowed random, sobol"),
        ({"kind": "sobol", "bits": 30}, 16, r"space.design.bits is unknown.*allowed kind, scr"),
        ({"kind": "halton", "scramble": 1}, 16, "scramble = 1 must be true or false"),
        (
            {"kind": "lhs", "strength": 3},
            16,
            r"strength = 3 is out of range: allowed an integer in \[1, 2\]",
        ),
        ("saltelli", 25, r"config.n = 25 must be a multiple of d \+ 2 = 6.*n = 24 or 30"),
        (
            {"kind": "importance", "proposal": {"radius": {"a": 1, "b": 2}}},
            16,
            "'radius' is not a distributed name",
        ),
        (
            {"kind": "importance", "proposal": {"noise": {"a": 0, "b": 2}}},
            16,
            r"proposal.noise.a = 0 is out of range: allowed a number in \(0, 10000\]",
        ),
        (
            {"kind": "importance", "defensive": 0.0, "proposal": {}},
            16,
            r"defensive = 0 is out of range: allowed a number in \(0, 1\]",
        ),
    ],
)
def test_bad_designs_are_refused_naming_the_key(design, n, match):
    with pytest.raises(ValueError, match=match):
        load_config({"n": n, "space": {**SPACE, "design": design}})


def test_designs_refuse_grids_and_keep_the_random_config_hash():
    grid = {**SPACE, "mass_factor": {"grid": [1.0, 2.0]}}
    with pytest.raises(ValueError, match="cannot be combined with grid names"):
        load_config({"n": 8, "space": {**grid, "design": "sobol"}})
    plain = load_config({"n": 8, "space": SPACE})
    explicit = load_config({"n": 8, "space": {**SPACE, "design": "random"}})
    assert plain.hash == explicit.hash and "design" not in plain.canonical["space"]
    sob = load_config({"n": 8, "space": {**SPACE, "design": {"kind": "sobol"}}})
    assert sob.canonical["space"]["design"] == {"kind": "sobol"} and sob.hash != plain.hash


# --------------------------------------------------------------- importance sampling


def test_importance_sampling_beats_plain_monte_carlo_on_a_rare_event():
    n = 4000
    space = ParameterSpace.from_dict(SPACE, n=n)
    names = space.random_names
    u = space.unit_points(1, np.arange(n))
    # a rare "failure": soft surface and light arm (true rate 0.05 * 0.1 = 0.5%)
    k, m = names.index("surface.stiffness"), names.index("mass_factor")
    fails = lambda u: (u[:, k] < 0.05) & (u[:, m] < 0.1)  # noqa: E731
    first = fails(u)
    proposal = importance.fit_proposal(u, first, names)
    assert set(proposal["proposal"]) >= {"surface.stiffness", "mass_factor"}
    is_space = ParameterSpace.from_dict({**SPACE, "design": proposal}, n=n)
    ui = is_space.unit_points(2, np.arange(n))
    w = importance.importance_weights(is_space, 2, np.arange(n))
    assert np.all(w <= 1 / proposal["defensive"] + 1e-9)
    assert abs(w.mean() - 1) < 0.1  # E_q[p / q] = 1
    est = importance.importance_estimate(fails(ui), w)
    assert est["lo"] <= 0.005 <= est["hi"], est
    assert est["variance_ratio"] > 3, est
    mc = importance.importance_estimate(first, np.ones(n))
    assert mc["variance_ratio"] == pytest.approx((n - 1) / n, rel=1e-9)  # plain MC: ~1
    with pytest.raises(ValueError, match="need at least 5"):
        importance.fit_proposal(u, np.zeros(n, bool), names)


# --------------------------------------------------------- the report, on fake results


@pytest.fixture(scope="module")
def fake_saltelli_sweep(tmp_path_factory):
    """A finished sweep directory whose metrics come from a formula (no simulation)."""
    from anfc_jax.sweep.store import SweepStore, manifest_for, write_json, write_table

    root = tmp_path_factory.mktemp("fake") / "sweep"
    cfg = load_config(
        {
            "n": 6 * 512,
            "seed": 4,
            "controllers": ["anfc"],
            "duration": 1.0,
            "transient": 0.2,
            "space": {**SPACE, "design": "saltelli"},
        }
    )
    idx = np.arange(cfg.n)
    _, v, _ = cfg.space.sample_with_keys(cfg.seed, idx)
    soft = (20000.0 - v["surface.stiffness"]) / 18000.0
    pos = 1e-3 * (1 + 3 * soft**4 + 0.2 * v["mass_factor"])
    force = 0.1 + 5 * v["noise"] ** 2 * v["mass_factor"]
    diverged = soft > 0.97
    metrics = {m: np.full(cfg.n, 1.0) for m in ("max_position_error", "max_force_error")}
    table = {
        "index": idx,
        "controller": np.full(cfg.n, "anfc"),
        **{k: np.asarray(x, float) for k, x in v.items()},
        "rms_position_error": np.where(diverged, np.inf, pos),
        "rms_force_error": np.where(diverged, np.inf, force),
        **metrics,
        "contact_loss_fraction": np.zeros(cfg.n),
        "peak_torque": np.full(cfg.n, 10.0),
        "diverged": diverged,
        "divergence_time": np.where(diverged, 0.5, np.nan),
    }
    table["success"] = (
        ~diverged & (table["rms_force_error"] < 1) & (table["rms_position_error"] < 0.01)
    )
    store = SweepStore(root)
    store.create(manifest_for(cfg, "test", "test"), resume=False)
    write_table(store.results_path, table, "parquet")
    write_json(root / "summary.json", {})
    return root, table


def test_report_has_intervals_sobol_indices_and_a_tornado_chart(fake_saltelli_sweep):
    root, table = fake_saltelli_sweep
    md = write_report(root, n_boot=50).read_text()
    for section in (
        "## Rates with 95% intervals",
        "## Error quantiles with 95% intervals",
        "## Global sensitivity: Sobol' indices",
        "### anfc: failure",
        "](sensitivity.png)",
    ):
        assert section in md, section
    assert (root / "report" / "sensitivity.png").stat().st_size > 1000
    st = json.loads((root / "report" / "stats.json").read_text())
    k, n = int(table["success"].sum()), len(table["success"])
    assert st["rates"]["anfc"]["success"]["k"] == k and st["rates"]["anfc"]["success"]["n"] == n
    lo, hi = intervals.wilson_interval(k, n)
    assert f"{100 * k / n:.2f}% [{100 * lo:.2f}, {100 * hi:.2f}]" in md
    assert st["controllers"]["anfc"]["success_rate"] == pytest.approx(k / n)  # the old keys stay
    # failure is driven by stiffness alone; the force error by noise and mass, not stiffness
    fail = st["sobol"]["anfc"]["failure"]
    assert fail["surface.stiffness"]["ST"] > 0.9 and fail["noise"]["ST"] < 0.02
    force = st["sobol"]["anfc"]["log10 rms_force_error"]
    assert force["noise"]["ST"] > force["mass_factor"]["ST"] > force["change_time"]["ST"]


# ----------------------------------------------------------- with the simulator (tiny)

# the layout of test_sweep_run's sweeps (ANFC only), so that its compiled chunk function serves
SIM_BASE = {**BASE, "controllers": ["anfc"], "space": {**SPACE, "design": "sobol"}}
FOUR_DEVICES = """
import sys
from anfc_jax.sweep.run import run_sweep
import jax
assert len(jax.devices()) == 4
run_sweep({cfg!r}, sys.argv[1])
"""


@pytest.fixture(scope="module")
def sobol_sweep(tmp_path_factory):
    from anfc_jax.sweep.run import run_sweep

    root = tmp_path_factory.mktemp("sobol")
    run_sweep(SIM_BASE, root / "c8")
    return root, read_table(root / "c8" / "results.parquet")


def test_quasi_random_sweep_is_bitwise_the_same_across_chunk_sizes(sobol_sweep):
    from anfc_jax.sweep.run import run_sweep

    root, ref = sobol_sweep
    run_sweep({**SIM_BASE, "chunk_size": 5}, root / "c5")  # same compiled batch, other chunks
    got = read_table(root / "c5" / "results.parquet")
    for k in ref:
        assert (
            np.array_equal(ref[k], got[k], equal_nan=True)
            if ref[k].dtype.kind == "f"
            else (ref[k] == got[k]).all()
        ), k
    cfg = load_config(SIM_BASE)
    _, v = cfg.space.sample(cfg.seed, np.arange(24))
    np.testing.assert_array_equal(ref["mass_factor"], v["mass_factor"])


def test_quasi_random_sweep_is_bitwise_the_same_on_four_host_devices(sobol_sweep):
    root, ref = sobol_sweep
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = root / "four"
    script = FOUR_DEVICES.format(cfg={**SIM_BASE, "chunk_size": 16})
    r = subprocess.run(
        [sys.executable, "-c", script, str(out)], env=env, capture_output=True, text=True,
        timeout=400,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads((out / "summary.json").read_text())["devices_per_process"] == 4
    got = read_table(out / "results.parquet")
    for k in ref:
        if ref[k].dtype.kind == "f":
            assert np.array_equal(ref[k], got[k], equal_nan=True), k
        else:
            assert (ref[k] == got[k]).all(), k


def test_dgsm_gradients_equal_finite_differences():
    space = {**SPACE, "arm.joint_viscous": {"dist": "uniform", "low": 0.5, "high": 2.0}}
    cfg = load_config({**SIM_BASE, "duration": 0.2, "transient": 0.05, "space": space})
    idx = np.arange(4)
    g = dgsm.metric_gradients(cfg, idx)
    assert "change_time" not in g["names"]  # a switching time: no gradient
    assert g["grad"].shape == (4, 2, len(g["names"])) and not g["diverged"].any()
    for k, name in enumerate(g["names"]):
        d = cfg.space.dists[name].params
        span = d["high"] - d["low"]
        # central differences at two steps, 1% and 0.25% of the range: in float32 the smaller
        # one drowns small derivatives in rounding, the larger one can straddle a kink of the
        # closed loop (the stiffness estimate's guard, the contact switch); every entry must
        # agree with one of them, compared as the change of log10 error over the whole range
        ok = np.zeros(g["grad"].shape[:2], bool)
        for h in (1e-2 * span, 2.5e-3 * span):
            x_hi, x_lo = g["x"].copy(), g["x"].copy()
            x_hi[:, k] += h
            x_lo[:, k] -= h
            y_hi = dgsm.metric_gradients(cfg, idx, x=x_hi)["y"]
            y_lo = dgsm.metric_gradients(cfg, idx, x=x_lo)["y"]
            fd = (y_hi - y_lo) / (2 * h) * span
            ok |= np.isclose(g["grad"][:, :, k] * span, fd, rtol=0.02, atol=6e-3)  # decades
        assert ok.all(), (name, g["grad"][:, :, k] * span)
    res = dgsm.dgsm(g, cfg.space)
    assert set(res) == {"log10 rms_position_error", "log10 rms_force_error"}
    r = res["log10 rms_position_error"]["mass_factor"]
    assert r["nu"] == pytest.approx(np.mean(g["grad"][:, 0, g["names"].index("mass_factor")] ** 2))
    assert r["nu_lo"] <= r["nu"] <= r["nu_hi"] and r["normalised_lo"] <= r["normalised"]
    # rows left out (here: all but the first) do not count
    one = dgsm.dgsm(g, cfg.space, rows=np.arange(4) == 0)["log10 rms_position_error"]
    assert one["_rows"] == 1 and one["_left_out"] == 3
    assert one["mass_factor"]["nu"] == pytest.approx(
        g["grad"][0, 0, g["names"].index("mass_factor")] ** 2
    )


def test_manifest_gives_back_the_config_and_an_importance_report_is_weighted(tmp_path):
    from anfc_jax.sweep.config import config_from_manifest
    from anfc_jax.sweep.store import SweepStore, manifest_for, write_table

    design = {"kind": "importance", "defensive": 0.5, "proposal": {"noise": {"a": 4, "b": 1}}}
    cfg = load_config({"n": 2000, "seed": 9, "space": {**SPACE, "design": design}})
    manifest = json.loads(json.dumps(manifest_for(cfg, "test", "test"), sort_keys=True))
    back = config_from_manifest(manifest)
    assert back.hash == cfg.hash and back.space.random_names == cfg.space.random_names
    idx = np.arange(cfg.n)
    _, v = cfg.space.sample(cfg.seed, idx)
    assert np.mean(v["noise"] > 0.1) > 0.6  # the proposal pushes noise up
    bad = v["noise"] > 0.18  # the true rate of this "failure" is 10%
    table = {
        "index": idx,
        "controller": np.full(cfg.n, "anfc"),
        **{k: np.asarray(x, float) for k, x in v.items()},
        **{m: np.where(bad, 2.0, 1e-3) for m in ("rms_position_error", "rms_force_error")},
        **{m: np.ones(cfg.n) for m in ("max_position_error", "max_force_error", "peak_torque")},
        "contact_loss_fraction": np.zeros(cfg.n),
        "diverged": np.zeros(cfg.n, bool),
        "divergence_time": np.full(cfg.n, np.nan),
        "success": ~bad,
    }
    store = SweepStore(tmp_path / "is")
    store.create(manifest_for(cfg, "test", "test"), resume=False)
    write_table(store.results_path, table, "parquet")
    md = write_report(store.root).read_text()
    assert "## Rare failures: importance sampling" in md and "## Rates with" not in md
    est = json.loads((store.root / "report" / "stats.json").read_text())["importance"]["anfc"]
    assert est["failure"]["lo"] <= 0.10 <= est["failure"]["hi"]
    assert est["failure"]["variance_ratio"] > 1
