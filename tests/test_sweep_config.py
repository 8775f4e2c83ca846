"""Sweep configs and parameter spaces: validation errors name the key; sampling is deterministic.

No rollout is compiled here.
"""

from __future__ import annotations

import numpy as np
import pytest

from anfc_jax.sweep.config import apply_overrides, load_config
from anfc_jax.sweep.space import ParameterSpace, allowed_names

SPACE = {
    "surface.stiffness": {"dist": "uniform", "low": 2000.0, "high": 20000.0},
    "mass_factor": {"dist": "loguniform", "low": 0.5, "high": 3.0},
    "noise": {"dist": "normal", "mean": 0.05, "std": 0.1, "low": 0.0, "high": 0.2},
    "change_time": {"dist": "choice", "values": [1.0, 5.0, 9.0], "weights": [1, 2, 1]},
    "arm.joint_viscous": {"grid": [1.0, 2.0, 3.0]},
    "radius": 0.9,
}


def base_cfg(**kw):
    return {"n": 10, "duration": 0.5, "transient": 0.1, "space": dict(SPACE), **kw}


# ------------------------------------------------------------------------------ space


@pytest.mark.parametrize(
    ("space", "match"),
    [
        ({"arm.m9": 1.0}, "unknown name 'arm.m9'"),
        ({"mass_factor": {"dist": "unif", "low": 1, "high": 2}}, r"space\['mass_factor'\]\.dist"),
        ({"mass_factor": {"dist": "uniform", "lo": 1, "high": 2}}, "key 'lo' is unknown"),
        ({"mass_factor": {"dist": "uniform", "low": 1.0}}, "needs key 'high'"),
        ({"mass_factor": {"dist": "uniform", "low": 2.0, "high": 1.0}}, "must be below high"),
        ({"mass_factor": {"dist": "uniform", "low": -1.0, "high": 2.0}}, "mass_factor'] low"),
        ({"arm.m2": {"dist": "normal", "mean": 1, "std": 1, "low": 0.0, "high": 2}}, "arm.m2"),
        ({"arm.m2": {"dist": "normal", "mean": 1, "std": 1}}, "needs key 'high'"),
        ({"arm.m2": {"dist": "normal", "mean": 1, "std": 0, "low": 0.5, "high": 2}}, "std > 0"),
        ({"surface.stiffness": {"dist": "loguniform", "low": 0.0, "high": 1.0}}, "low > 0"),
        ({"noise": {"dist": "choice", "values": [0.1, -0.2]}}, r"space\['noise'\] = -0.2"),
        ({"noise": {"dist": "choice", "values": [0.1], "weights": [1, 2]}}, "weights"),
        ({"radius": {"dist": "uniform", "low": 0.6, "high": 1.2}}, "out of reach"),
        # each end is reachable alone, the corner (radius 1.0, l2 0.6) is not
        (
            {
                "radius": {"dist": "uniform", "low": 0.6, "high": 1.0},
                "arm.l2": {"dist": "uniform", "low": 0.6, "high": 0.8},
            },
            r"radius.*arm.l2 = 0.6.*out of reach",
        ),
        ({"case": {"grid": ["nominal", "bogus"]}}, "'bogus' is unknown"),
        ({"case": "mass", "noise": 0.1}, "cannot be combined"),
        ({"arm.m1": 0.0}, r"ArmParams.m1 = 0 is out of range"),
        ({"mass_factor": {"grid": []}}, "non-empty"),
        ({"mass_factor": {"dist": "grid", "low": 1.0, "high": 2.0}}, "missing num"),
    ],
)
def test_space_rejects_bad_specs_naming_the_key(space, match):
    with pytest.raises(ValueError, match=match):
        ParameterSpace.from_dict(space)


def test_allowed_names_cover_the_documented_fields():
    names = allowed_names()
    for n in (
        "surface.stiffness",
        "mass_factor",
        "arm.m2",
        "noise",
        "change_time",
        "joint_friction_factor",
        "surface_friction_factor",
        "case",
    ):
        assert n in names


def test_nested_tables_equal_dotted_names():
    a = ParameterSpace.from_dict(
        {"surface.stiffness": {"dist": "uniform", "low": 1e3, "high": 2e3}}
    )
    b = ParameterSpace.from_dict(
        {"surface": {"stiffness": {"dist": "uniform", "low": 1e3, "high": 2e3}}}
    )
    assert a.to_dict() == b.to_dict()
    va = a.sample(3, np.arange(5))[1]["surface.stiffness"]
    vb = b.sample(3, np.arange(5))[1]["surface.stiffness"]
    np.testing.assert_array_equal(va, vb)


def test_sampling_depends_only_on_seed_and_index():
    sp = ParameterSpace.from_dict(SPACE)
    sc, full = sp.sample(11, np.arange(40))
    # any subset, in any order, gives the same values for the same indices
    idx = np.array([39, 3, 17, 17, 0])
    _, part = sp.sample(11, idx)
    for n in sp.names:
        np.testing.assert_array_equal(part[n], full[n][idx])
    np.testing.assert_array_equal(sp.keys(11, idx), sp.keys(11, np.arange(40))[idx])
    # a different seed changes the random names, not the grid or fixed ones
    _, other = sp.sample(12, np.arange(40))
    assert not np.array_equal(other["surface.stiffness"], full["surface.stiffness"])
    np.testing.assert_array_equal(other["arm.joint_viscous"], full["arm.joint_viscous"])
    # the batched Scenario carries the values (vector field broadcast to three joints)
    np.testing.assert_allclose(
        np.asarray(sc.surface.stiffness), full["surface.stiffness"], rtol=1e-6
    )
    np.testing.assert_array_equal(np.asarray(sc.arm.joint_viscous)[:, 1], full["arm.joint_viscous"])
    assert np.asarray(sc.radius).shape == (40,)


def test_adding_a_name_does_not_change_the_others():
    sp1 = ParameterSpace.from_dict({"mass_factor": SPACE["mass_factor"]})
    sp2 = ParameterSpace.from_dict({"mass_factor": SPACE["mass_factor"], "noise": SPACE["noise"]})
    np.testing.assert_array_equal(
        sp1.sample(0, np.arange(9))[1]["mass_factor"], sp2.sample(0, np.arange(9))[1]["mass_factor"]
    )


def test_distributions_respect_their_support():
    sp = ParameterSpace.from_dict(SPACE)
    _, v = sp.sample(0, np.arange(2000))
    s = v["surface.stiffness"]
    assert s.min() >= 2000 and s.max() <= 20000 and abs(np.median(s) - 11000) < 1000
    m = v["mass_factor"]
    assert m.min() >= 0.5 and m.max() <= 3.0
    assert abs(np.median(np.log(m)) - 0.5 * (np.log(0.5) + np.log(3.0))) < 0.1
    assert v["noise"].min() >= 0.0 and v["noise"].max() <= 0.2
    frac5 = np.mean(v["change_time"] == 5.0)
    assert 0.45 < frac5 < 0.55 and set(np.unique(v["change_time"])) == {1.0, 5.0, 9.0}
    # a grid cycles with the index: i % 3
    np.testing.assert_array_equal(v["arm.joint_viscous"][:6], [1.0, 2.0, 3.0, 1.0, 2.0, 3.0])


def test_full_factorial_grid():
    sp = ParameterSpace.from_dict(
        {
            "mass_factor": {"grid": [1.0, 2.0]},
            "noise": {"dist": "grid", "low": 0.0, "high": 0.2, "num": 3},
        }
    )
    assert sp.grid_size == 6
    _, v = sp.sample(0, np.arange(6))
    cells = set(zip(v["mass_factor"], np.round(v["noise"], 6), strict=True))
    assert len(cells) == 6


def test_paper_cases_as_a_grid():
    sp = ParameterSpace.from_dict(
        {
            "case": {
                "grid": [
                    "nominal",
                    "stiffness",
                    "mass",
                    "joint_friction",
                    "surface_friction",
                    "noise",
                ]
            }
        }
    )
    sc, v = sp.sample(0, np.arange(6))
    assert list(v["case"]) == [
        "nominal",
        "stiffness",
        "mass",
        "joint_friction",
        "surface_friction",
        "noise",
    ]
    np.testing.assert_array_equal(np.asarray(sc.mass_factor), [1, 1, 2, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(sc.noise) > 0, [0, 0, 0, 0, 0, 1])
    assert sp.may_be_noisy


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        ({"bogus": 1}, "config.bogus is unknown"),
        ({"n": 0}, "config.n = 0"),
        ({"n": None}, "config.n"),
        ({"dt": 0.5}, r"config.dt = 0.5 is out of range"),
        ({"transient": 0.5}, "config.transient"),
        ({"duration": 0.0}, "config.duration"),
        ({"integrator": "euler"}, "config.integrator = 'euler'"),
        ({"dtype": "float16"}, "config.dtype"),
        ({"controllers": ["pid"]}, "controllers.pid.controller = 'pid'"),
        ({"controllers": {"a": {"controller": "anfc", "gain": "x"}}}, "controllers.a.gain"),
        ({"controllers": {"a": {"controller": "anfc", "gains": "/no/such.json"}}}, "no such file"),
        ({"success": {"rms_torque": 1.0}}, "success.rms_torque"),
        ({"chunk_size": 2.5}, "config.chunk_size"),
        ({"worst_by": "diverged"}, "config.worst_by"),
        ({"format": "csv"}, "config.format"),
        (
            {"space": {"mass_factor": {"dist": "uniform", "low": 0.0, "high": 2.0}}},
            r"config.space\['mass_factor'\] low = 0.0 makes the plant non-physical",
        ),
    ],
)
def test_config_rejects_bad_values_naming_the_key(cfg, match):
    with pytest.raises(ValueError, match=match):
        load_config(base_cfg(**cfg))


def test_gains_file_must_match_the_controller(tmp_path):
    from anfc_jax.controllers import CtmGains
    from anfc_jax.gains_io import save_gains

    save_gains(CtmGains(), tmp_path / "ctm.json")
    with pytest.raises(ValueError, match="holds ctm gains"):
        load_config(
            base_cfg(controllers={"a": {"controller": "anfc", "gains": str(tmp_path / "ctm.json")}})
        )
    cfg = load_config(
        base_cfg(controllers={"b": {"controller": "ctm", "gains": str(tmp_path / "ctm.json")}})
    )
    assert cfg.controllers[0].gains is not None
    assert cfg.canonical["controllers"]["b"]["gains"]["controller"] == "ctm"


def test_overrides_reach_dotted_and_quoted_keys_and_change_the_hash(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        "n = 10\nduration = 0.5\ntransient = 0.1\n[space]\n"
        '"surface.stiffness" = { dist = "uniform", low = 2000.0, high = 20000.0 }\n'
        'mass_factor = { dist = "uniform", low = 0.5, high = 3.0 }\n'
    )
    plain = load_config(path)
    cfg = load_config(
        path,
        [
            "n=1000",
            "space.surface.stiffness.high=30000",
            "space.mass_factor.low=0.7",
            "name=renamed",
            'controllers=["anfc"]',
        ],
    )
    assert cfg.n == 1000 and cfg.name == "renamed"
    assert cfg.canonical["space"]["surface.stiffness"]["high"] == 30000.0
    assert cfg.canonical["space"]["mass_factor"]["low"] == 0.7
    assert [c.label for c in cfg.controllers] == ["anfc"]
    assert cfg.overrides[0] == "n=1000"
    assert cfg.hash != plain.hash and load_config(path).hash == plain.hash
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        load_config(path, ["n"])
    with pytest.raises(ValueError, match="config.n = 'many'"):
        load_config(path, ["n=many"])
    with pytest.raises(ValueError, match="is a value, not a table"):
        apply_overrides({"n": 3}, ["n.x=1"])


def test_space_base_names_the_scenario_every_unvaried_field_comes_from():
    from anfc_jax.sweep.space import ParameterSpace

    space = ParameterSpace.from_dict(
        {"base": "figure_eight", "mass_factor": {"dist": "uniform", "low": 0.5, "high": 2.0}}
    )
    sc, values, _ = space.sample_with_keys(0, np.arange(4))
    assert sc.path.kind == "figure_eight"  # a static kind, from the named scenario
    np.testing.assert_allclose(np.asarray(sc.mass_factor), values["mass_factor"], rtol=1e-6)
    with pytest.raises(ValueError, match="space.base: scenario name 'nope' is unknown"):
        ParameterSpace.from_dict({"base": "nope"})
    with pytest.raises(ValueError, match="space.base must be the name"):
        ParameterSpace.from_dict({"base": 3})
