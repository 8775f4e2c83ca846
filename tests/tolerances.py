"""How close two runs' metrics must be to count as the same result, and why.

A closed loop in float32 carries every 1-ulp rounding difference along for 10 000 steps, so
another CPU's code generation, another XLA fusion decision or another per-device batch size
moves a metric that is itself at the rounding level (the nominal case's 0.24 mN RMS force
error) by several percent. Such a metric is zero for this study. Each comparison therefore
allows an absolute difference below which a quantity is zero in its own unit, plus a relative
part where the value is large; both are far below any change in the physics (a 1% change of a
large error, or of a gain, fails).

Bitwise equality is for the same program on the same machine only (chunk size, device count of
a sweep, process count, resume): see docs/reproducibility.md.
"""

from __future__ import annotations

import numpy as np

# The smallest difference that means anything, per unit. A force below 1 mN is 1e-4 of the
# 10 N set point and under float32's resolution of a contact force (k_e 1e4 N/m times 6e-8 m,
# float32's spacing at 1 m); 1 um is a thousandth of the position errors studied; 1 mN m is
# that 1 mN at the arm's ~1 m reach; 1 ms is one control step; a fraction of 1e-3 is 8 steps
# of the 8 s metrics window; 1 uJ and 1 mW are V_s = 1/2 s^T M_x s and its rate with s ~ 1 mm/s.
ZERO = {"m": 1e-6, "N": 1e-3, "N m": 1e-3, "s": 1e-3, "1": 1e-3, "J": 1e-6, "W": 1e-3}

METRIC_UNITS = {
    "rms_position_error": "m",
    "max_position_error": "m",
    "rms_force_error": "N",
    "max_force_error": "N",
    "peak_torque": "N m",
    "contact_loss_fraction": "1",
    "divergence_time": "s",
    "diverged": None,  # a flag: equal or not
}

# float32 closed-loop rounding across machines and XLA flags moves a metric beyond its floor by
# at most 1e-5 relative (measured against tests/data: fusion off, 2 host devices, 2-member
# tiles, an AMD EPYC machine); 2e-4 keeps a 20x margin and still fails a 0.1% physics change
RTOL = 2e-4


def metric_tolerance(metric: str, rtol: float = RTOL) -> dict[str, float]:
    """assert_allclose's rtol and atol for one metric (see `ZERO`)."""
    unit = METRIC_UNITS[metric]
    if unit is None:
        return {"rtol": 0.0, "atol": 0.0}
    return {"rtol": rtol, "atol": ZERO[unit]}


def assert_metrics_close(actual, desired, metric: str, rtol: float = RTOL, err_msg: str = ""):
    """Two runs' values of one metric (any shape) agree to that metric's floor plus rtol."""
    a, d = np.asarray(actual, np.float64), np.asarray(desired, np.float64)
    np.testing.assert_allclose(a, d, err_msg=err_msg or metric, **metric_tolerance(metric, rtol))
