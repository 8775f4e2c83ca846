"""The controller registry: lookups, presets, packaged gains files and the errors they raise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from anfc_jax.controllers import AnfcGains, CtmGains, registry
from anfc_jax.gains_io import gains_from_dict, save_gains
from anfc_jax.study import controller_labels

BUILT_IN = ("anfc", "ctm", "pid_force", "ctm_i", "impedance", "slotine_li")


def test_every_registered_kind_is_consistent():
    assert set(BUILT_IN) <= set(registry.names())
    for name in registry.names():  # other tests may have registered their own kinds
        kind = registry.get(name)
        g = kind.default_gains()
        assert type(g) is kind.gains_cls
        assert registry.kind_of(g) == name
        if name in BUILT_IN:  # the built-ins' steps are elementwise; a user's may not be
            assert kind.elementwise, name
        assert registry.resolve(name) is kind and hash(kind) == hash(registry.resolve(name))
        assert kind.knows in registry.KNOWLEDGE


def test_unknown_names_raise_naming_the_allowed_ones():
    with pytest.raises(ValueError, match="controller 'nope' is unknown: allowed anfc, ctm"):
        registry.get("nope")
    with pytest.raises(ValueError, match="preset 'fast' of controller 'ctm' is unknown"):
        registry.get("ctm").preset("fast")
    with pytest.raises(ValueError, match="not the gains class"):
        registry.kind_of(object())
    with pytest.raises(ValueError, match="must be CtmGains, got AnfcGains"):
        registry.check_gains("ctm", AnfcGains.working())
    with pytest.raises(ValueError, match="gains.controller = 'nope' is unknown"):
        gains_from_dict({"controller": "nope"})


def test_packaged_gains_files_become_presets(tmp_path):
    g = dataclasses.replace(CtmGains(), Kp=np.array([100.0, 200.0, 300.0]))
    save_gains(g, tmp_path / "ctm.testonly.json")
    (tmp_path / "nokind.tuned.json").write_text("{}")  # a file of an unknown kind is skipped
    kind = registry.get("ctm")
    try:
        assert registry.load_packaged_presets(tmp_path) == ("ctm:testonly",)
        np.testing.assert_array_equal(np.asarray(kind.preset("testonly").Kp), [100, 200, 300])
        assert "ctm:testonly" in controller_labels()  # `anfc paper --controllers ctm:testonly`
        assert registry.load_packaged_presets(tmp_path) == ()  # never replaces a preset
    finally:
        kind.presets.pop("testonly", None)
