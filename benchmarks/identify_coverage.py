"""Coverage of `anfc identify`'s 95% intervals over many synthetic logs with a known truth.

N synthetic 1 s logs at 1 kHz of the nominal scenario (5% sensor noise, a 0.3 N force bias),
each with its own noise key, are fitted one by one in a single vmapped problem
(`anfc_jax.identify.fit.identify_each`, segments of 100 steps, from the sidecar's nominal plant)
and the share of intervals that cover the truth is counted per parameter. Writes
benchmarks/identify_coverage.json. Run: python benchmarks/identify_coverage.py [N]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax

import anfc_jax as anfc
from anfc_jax.identify.fit import identify_each
from anfc_jax.identify.logs import log_from_trajectory
from anfc_jax.sensors import SensorModel

OUT = Path(__file__).with_name("identify_coverage.json")
PARAMS = ("stiffness", "damping", "g0", "mass_factor", "force_bias")


def main(n: int = 200) -> None:
    sc = anfc.Scenario(noise=0.05, sensors=SensorModel(force_bias=0.3))
    keys = jax.random.split(jax.random.PRNGKey(11), n)
    traj = anfc.simulate_batch(anfc.stack_scenarios([sc] * n), "anfc", duration=1.0, key=keys)
    logs = [log_from_trajectory(traj, sc, 1e-3, name=f"log{i}", member=i) for i in range(n)]
    t0 = time.perf_counter()
    results = identify_each(logs, PARAMS, segment_steps=100)
    wall = time.perf_counter() - t0
    truth = logs[0].meta["truth"]
    cover = {p: sum(r["parameters"][p]["low95"] <= truth[p] <= r["parameters"][p]["high95"]
                    for r in results) / n for p in PARAMS}  # fmt: skip
    out = {"n_logs": n, "duration_s": 1.0, "segment_steps": 100, "params": list(PARAMS),
           "coverage_95": cover, "overall": sum(cover.values()) / len(cover),
           "trustworthy_share": sum(r["trustworthy"] for r in results) / n,
           "fit_wall_seconds_with_compile": wall}  # fmt: skip
    print(json.dumps(out, indent=1))
    OUT.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
