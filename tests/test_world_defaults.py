"""Issue 14's regression guard: with default fields, the paper cases give the metrics they gave
before the richer world (surfaces, paths, sensors, actuators, timing) was added.

`tests/data/paper_metrics_v0.json` was written by `python tests/test_world_defaults.py` at commit
485a30c (the paper's six cases, 10 s, working ANFC preset and computed torque, key 0, float32),
before any of those features existed. It is a committed reference from an older version of the
code, not a number derived from the code under test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import anfc_jax as anfc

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
            # float rounding only: XLA may fuse differently once new (inactive) options exist
            np.testing.assert_allclose(now[label][m], ref[label][m], rtol=2e-4, atol=1e-7,
                                       err_msg=f"{label} {m}")  # fmt: skip


if __name__ == "__main__":
    import jax

    batch = anfc.stack_scenarios([anfc.paper_scenario(c) for c in anfc.PAPER_CASES])
    key = jax.random.PRNGKey(0)
    runs = {c: anfc.simulate_batch(batch, c, key=key, record=False) for c in ("anfc", "ctm")}
    DATA.write_text(json.dumps({"cases": list(anfc.PAPER_CASES), **_table(runs)}, indent=1) + "\n")
    print(f"wrote {DATA}")
