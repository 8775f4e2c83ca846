"""The paper's claims with the working preset, on the true (not the measured) signals."""

from __future__ import annotations

import numpy as np
import pytest

import anfc_jax as anfc

pytestmark = pytest.mark.regression  # the paper's numbers, stated as thresholds

CHANGE_CASES = ("stiffness", "mass", "joint_friction", "surface_friction")


def _metric(runs, label, case, name):
    return float(np.asarray(runs[label].metrics[name])[anfc.PAPER_CASES.index(case)])


def test_anfc_tracks_position_and_force_in_the_parameter_change_cases(paper_runs):
    for case in ("nominal",) + CHANGE_CASES:
        assert not bool(_metric(paper_runs, "anfc", case, "diverged")), case
        assert _metric(paper_runs, "anfc", case, "rms_position_error") < 5e-3, case
        assert _metric(paper_runs, "anfc", case, "rms_force_error") < 0.5, case
        assert _metric(paper_runs, "anfc", case, "contact_loss_fraction") == 0.0, case


def test_anfc_under_ten_percent_sensor_noise(paper_runs):
    r = paper_runs["anfc"]
    i = anfc.PAPER_CASES.index("noise")
    # the force sensor noise really is >= 1 N standard deviation (10% of f_d)
    assert np.std(np.asarray(r.f_meas[i] - r.f_e[i])) >= 0.95
    assert not bool(_metric(paper_runs, "anfc", "noise", "diverged"))
    assert _metric(paper_runs, "anfc", "noise", "rms_position_error") < 1e-2
    assert _metric(paper_runs, "anfc", "noise", "rms_force_error") < 1.0


def test_anfc_beats_computed_torque_on_position_in_the_mass_case(paper_runs):
    assert _metric(paper_runs, "anfc", "mass", "rms_position_error") < _metric(
        paper_runs, "ctm", "mass", "rms_position_error"
    )


def test_adaptive_weights_react_to_the_mass_change(paper_runs):
    """Fig. 26: the weights move much faster in the 0.3 s after the change at t = 5 s than in the
    0.3 s before, and than in the nominal case over the same window."""
    w = np.asarray(paper_runs["anfc"].extras["w"])
    mass, nominal = anfc.PAPER_CASES.index("mass"), anfc.PAPER_CASES.index("nominal")
    before = np.abs(w[mass, 5000] - w[mass, 4700]).max()
    after = np.abs(w[mass, 5300] - w[mass, 5000]).max()
    after_nominal = np.abs(w[nominal, 5300] - w[nominal, 5000]).max()
    assert after > 4 * before
    assert after > 4 * after_nominal
