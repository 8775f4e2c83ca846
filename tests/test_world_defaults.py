"""The regression guard: with default fields, the paper cases give the metrics they gave before
the richer world (surfaces, paths, sensors, actuators, timing) was added.

`tests/data/paper_metrics_v0.json` was written by `python tests/test_world_defaults.py` at commit
485a30c (the paper's six cases, 10 s, working ANFC preset and computed torque, key 0, float32),
before any of those features existed. It is a committed reference from an older version of the
code, not a number derived from the code under test. It is compared to each metric's floor in
its unit plus 2e-4 relative (`tests/tolerances.py`): float32 rounding on another CPU or under
other XLA flags passes, a 1% change of any error above its floor fails.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tolerances import assert_metrics_close

import anfc_jax as anfc

pytestmark = pytest.mark.regression

DATA = Path(__file__).parent / "data" / "paper_metrics_v0.json"
COMPARED = ("rms_position_error", "rms_force_error", "max_force_error", "peak_torque",
            "contact_loss_fraction", "diverged")  # fmt: skip


def _table(runs: dict) -> dict:
    return {
        label: {m: np.asarray(traj.metrics[m]).astype(float).tolist() for m in COMPARED}
        for label, traj in runs.items()
    }


def test_paper_cases_reproduce_the_metrics_from_before_the_richer_world(paper_runs):
    ref = json.loads(DATA.read_text())
    assert ref["cases"] == list(anfc.PAPER_CASES)
    now = _table(paper_runs)
    for label in ("anfc", "ctm"):
        for m in COMPARED:
            # float32 rounding only (another CPU, XLA flags, new inactive options): each
            # metric's floor in its unit plus 2e-4 relative (tests/tolerances.py)
            assert_metrics_close(now[label][m], ref[label][m], m, err_msg=f"{label} {m}")


def test_the_tolerance_fails_a_one_percent_change_of_a_large_error():
    ref = json.loads(DATA.read_text())
    for label in ("anfc", "ctm"):
        for m in ("rms_position_error", "rms_force_error", "max_force_error", "peak_torque"):
            v = np.asarray(ref[label][m])
            big = np.abs(v) > 0.1 if m != "rms_position_error" else np.abs(v) > 1e-4  # N, N m; m
            assert big.any(), (label, m)
            with pytest.raises(AssertionError):
                assert_metrics_close(np.where(big, 1.01 * v, v), v, m)
            assert_metrics_close(v * (1 + 5e-5), v, m)  # rounding-sized: passes


if __name__ == "__main__":
    import jax

    batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in anfc.PAPER_CASES])
    key = jax.random.PRNGKey(0)
    runs = {c: anfc.simulate_batch(batch, c, key=key, record=False) for c in ("anfc", "ctm")}
    DATA.write_text(json.dumps({"cases": list(anfc.PAPER_CASES), **_table(runs)}, indent=1) + "\n")
    print(f"wrote {DATA}")
