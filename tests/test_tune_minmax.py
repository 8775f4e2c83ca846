"""Min-max tuning (loss.objective = "worst_case"): the pool finds a planted bad region, the
worst-case objective improves there where the mean objective does not, bad [minmax] keys raise,
and a resumed run equals an uninterrupted one."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from anfc_jax.controllers import AnfcGains
from anfc_jax.falsify.evaluate import Evaluator
from anfc_jax.falsify.objective import Spec
from anfc_jax.gains_io import save_gains
from anfc_jax.tune import batch_value_and_grad, build_config, tune
from anfc_jax.tune.minmax import noise_key
from anfc_jax.tune.plants import plant_batch

# Planted: the working preset with K = (200, 200, 500) tracks the path as well as with K3 = 200
# on stiff surfaces (0.9 mm), but its force channel loses contact control on soft ones: 4-25 mm
# and 11-45 N below about 3.5 kN/m over 0.6 s (a third of the box on its log scale; float32
# and float64 agree within 10-40%, measured). The loss weighs the path only, and on the two
# training plants (seed 1, 9-12 kN/m) its gradient in log K3 is about 1e-3 of that in K1, so
# plain SGD on the mean leaves K3 where it is; the worst-case search must find the soft corner
# (the spec: 2 mm), whose gradient in K3 is 1e4 times larger, and lower K3 for it.
SPACE = {"surface.stiffness": {"dist": "loguniform", "low": 2000.0, "high": 20000.0}}
DURATION, TRANSIENT = 0.6, 0.2


def _config(start: str, objective: str, **minmax):
    d = {
        "controller": "anfc",
        "start": start,
        "dt": 1e-3,
        "params": {"K": {"transform": "log", "lo": 10.0, "hi": 1000.0}},
        "space": SPACE,
        # validation (seed 8: 2.1 and 4.0 kN/m) only picks the returned step among the iterates
        "batch": {"train": 2, "train_seed": 1, "validation": 2, "validation_seed": 8, "heldout": 2},
        "loss": {"position_weight": 4.0e5, "force_weight": 0.0, "objective": objective},
        "grad": {"mode": "forward", "remat": "none"},
        "optimizer": {"name": "sgd", "learning_rate": 0.03, "clip_norm": 1.0},
        "loop": {"checkpoint_every": 2, "validate_every": 100, "patience": 100},
        "stages": [{"duration": DURATION, "steps": 6, "transient": TRANSIENT}],
        "evaluate": {"durations": [DURATION], "transient": TRANSIENT},
    }
    if objective == "worst_case":
        d["minmax"] = {
            "every": 2, "budget": 16, "add": 2, "pool": 3, "method": "sobol", "seed": 3,
            "tile": 8, "position_bound": 0.002, "force_bound": 100.0, **minmax,
        }  # fmt: skip
    return d


@pytest.fixture(scope="module")
def start_file(tmp_path_factory):
    g = AnfcGains.working()
    path = tmp_path_factory.mktemp("minmax") / "start.json"
    save_gains(dataclasses.replace(g, K=np.array([200.0, 200.0, 500.0], np.float32)), path)
    return str(path)


@pytest.fixture(scope="module")
def runs(start_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("minmax_runs")
    cfgs = {k: build_config(_config(start_file, k)) for k in ("mean", "worst_case")}
    states = {k: tune(c, out / k, quiet=True) for k, c in cfgs.items()}
    return cfgs, states, out


def _rho_and_force(cfg, gains, u):
    """Exact-model spec margin and metrics at unit-cube points u (n, 1) of the box."""
    mm = cfg.minmax
    spec = Spec((("rms_force_error", mm.force_bound), ("rms_position_error", mm.position_bound)),
                horizon=DURATION)  # fmt: skip
    ev = Evaluator(
        mm.box, mm.base, spec, "anfc", gains, noise_key(mm), dt=1e-3, transient=TRANSIENT,
        n_steps=int(round(DURATION / 1e-3)), integrator="semi_implicit_euler", noisy=False,
        tile=mm.tile, remat="segment", grad_mode="forward",
    )  # fmt: skip
    return ev.forward(u)


def test_the_pool_finds_the_planted_soft_corner(runs):
    cfgs, states, _ = runs
    st, cfg = states["worst_case"], cfgs["worst_case"]
    train = plant_batch(cfg, "train", DURATION)
    assert np.all(np.asarray(train.scenarios.surface.stiffness) > 5000.0)  # the batch misses it
    first = st.searches[0]
    assert first["step"] == 0 and first["added"] == 2
    assert first["worst_rho"] < 0  # a violation at the start gains
    assert [s["step"] for s in st.searches] == [0, 2, 4]
    assert st.pool.shape == (3, 1)  # capped: 6 added, the oldest 3 dropped
    # the worst plant it added lies in the soft corner; the second is at least 0.05 of the
    # box away from it (min_distance), so it is another plant
    k = cfg.minmax.box.values(np.asarray(first_u(cfg, st)))["surface.stiffness"]
    assert k[0] < 2500.0, k
    assert abs(np.log(k[1] / k[0])) >= 0.05 * np.log(10.0) - 1e-9


def first_u(cfg, st):
    """The first search's plants, recomputed (the pool keeps only the newest)."""
    from anfc_jax.tune.minmax import search

    return search(cfg, cfg.start_gains, cfg.minmax.box, n_steps=600, transient=TRANSIENT,
                  round_index=0)[0]  # fmt: skip


def test_worst_case_improves_the_soft_corner_where_the_mean_does_not(runs):
    cfgs, states, _ = runs
    cfg = cfgs["worst_case"]
    start = cfg.start_gains
    tuned = {k: cfgs[k].space.to_gains(states[k].u, start) for k in states}
    u = first_u(cfg, states["worst_case"])[:1]  # the worst plant at the start gains
    rho0, _ = _rho_and_force(cfg, start, u)
    rho_mean, _ = _rho_and_force(cfg, tuned["mean"], u)
    rho_wc, _ = _rho_and_force(cfg, tuned["worst_case"], u)
    k2 = {k: float(g.K[2]) for k, g in tuned.items()}
    assert rho0[0] < 0
    # the mean objective leaves K[2] and the soft corner failing ...
    assert abs(k2["mean"] / float(start.K[2]) - 1) < 0.01
    assert rho_mean[0] < 0
    # ... the worst-case objective lowers K[2] and fixes it (rho > 0: meets the 2 mm spec)
    assert k2["worst_case"] < 0.95 * float(start.K[2])
    assert rho_wc[0] > 0


def test_mean_and_cvar_configs_keep_their_meaning(start_file):
    d = _config(start_file, "mean")
    assert build_config(d).loss.kind == "mean" and build_config(d).minmax is None
    d["loss"].pop("objective")
    d["loss"]["cvar_alpha"] = 0.5
    assert build_config(d).loss.kind == "cvar"  # no objective key: cvar_alpha decides, as before
    d["minmax"] = {"every": 2}  # a [minmax] table is checked, but only worst_case uses it
    assert build_config(d).minmax is None


@pytest.mark.parametrize(
    ("where", "value", "match"),
    [
        ("minmax.every", 0, "minmax.every"),
        ("minmax.budget", -1, "minmax.budget"),
        ("minmax.pool", 0, "minmax.pool"),
        ("minmax.add", 5, "minmax.add"),  # more than the pool holds
        ("minmax.method", "annealing", "minmax.method"),
        ("minmax.starts", 40, "minmax.starts"),
        ("minmax.min_distance", 2.0, "minmax.min_distance"),
        ("minmax.force_bound", 0.0, "minmax.force_bound"),
        ("minmax.colour", 1, "minmax.colour"),
        ("loss.objective", "max", "loss.objective"),
        ("loss.cvar_alpha", 0.5, "loss.objective = 'mean' needs loss.cvar_alpha"),
    ],
)
def test_bad_keys_raise_naming_them(start_file, where, value, match):
    d = _config(start_file, "worst_case")
    if where == "loss.cvar_alpha":
        d["loss"]["objective"] = "mean"
    table, key = where.split(".")
    d[table][key] = value
    with pytest.raises(ValueError, match=match):
        build_config(d)


def test_a_box_without_bounds_is_refused(start_file):
    d = _config(start_file, "worst_case")
    d["space"] = {"surface.stiffness": {"dist": "choice", "values": [2000.0, 9000.0]}}
    with pytest.raises(ValueError, match="space"):
        build_config(d)


def test_resume_equals_uninterrupted(runs, tmp_path):
    cfgs, states, _ = runs
    cfg = cfgs["worst_case"]
    calls = {"n": 0}

    def dies_at_step_4(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return batch_value_and_grad(*a, **k)

    with pytest.raises(KeyboardInterrupt):
        tune(cfg, tmp_path, quiet=True, value_and_grad=dies_at_step_4)
    resumed = tune(cfg, tmp_path, quiet=True, resume=True)
    ref = states["worst_case"]
    np.testing.assert_array_equal(resumed.u, ref.u)
    np.testing.assert_array_equal(resumed.pool, ref.pool)
    assert resumed.searches == ref.searches

    def strip(history):  # as text: NaN (no validation that step) equals NaN
        return json.dumps([{k: v for k, v in r.items() if k != "wall_s"} for r in history])

    assert strip(resumed.history) == strip(ref.history)


def test_the_union_loss_masks_empty_pool_slots(runs):
    """An empty slot (a copy of a training plant) changes neither the loss nor the gradient."""
    cfgs, _, _ = runs
    cfg = cfgs["worst_case"]
    from anfc_jax.tune.loss import SimSpec
    from anfc_jax.tune.minmax import pool_batch

    train = plant_batch(cfg, "train", DURATION)
    sim = SimSpec("anfc", 1e-3, 600, TRANSIENT, "semi_implicit_euler", False)
    u = jax.numpy.asarray(cfg.space.from_gains(cfg.start_gains))
    kw = dict(space=cfg.space, loss=cfg.loss, sim=sim, grad=cfg.grad)
    sc, keys, valid = pool_batch(cfg, np.zeros((0, 1)), cfg.minmax.box, train)
    loss, g, info = batch_value_and_grad(u, cfg.start_gains, sc, keys, valid=valid, **kw)
    assert int(np.sum(np.asarray(valid))) == 2 and not np.any(np.asarray(info["masked"]))
    loss2, g2, _ = batch_value_and_grad(
        u, cfg.start_gains, sc, keys, valid=valid.at[2].set(True), **kw
    )
    # the slot repeats training plant 0: with it counted the mean is (2 l0 + l1) / 3
    l0, l1 = np.asarray(info["losses"])[:2]
    np.testing.assert_allclose(float(loss), (l0 + l1) / 2, rtol=1e-5)
    np.testing.assert_allclose(float(loss2), (2 * l0 + l1) / 3, rtol=1e-5)


def test_the_robust_preset_passes_the_paper_claims_thresholds(paper_batch, paper_runs):
    """AnfcGains.robust() (shipped from benchmarks/tune_minmax.py) keeps the paper cases within
    tests/test_paper_claims.py's thresholds, and is a registered ANFC preset."""
    import anfc_jax as anfc
    from anfc_jax.controllers import registry

    assert "robust" in registry.get("anfc").presets
    key = jax.random.PRNGKey(0)
    r = anfc.simulate_batch(paper_batch, "anfc", gains=AnfcGains.robust(), key=key)
    m = {k: np.asarray(v) for k, v in r.metrics.items()}
    for i, case in enumerate(anfc.PAPER_CASES):
        assert not m["diverged"][i], case
        if case == "noise":
            assert m["rms_position_error"][i] < 1e-2 and m["rms_force_error"][i] < 1.0
        else:
            assert m["rms_position_error"][i] < 5e-3, case
            assert m["rms_force_error"][i] < 0.5, case
            assert m["contact_loss_fraction"][i] == 0.0, case
    # and it beats computed torque on position in the mass case, as the working preset does
    mass = anfc.PAPER_CASES.index("mass")
    ctm = float(np.asarray(paper_runs["ctm"].metrics["rms_position_error"])[mass])
    assert m["rms_position_error"][mass] < ctm
