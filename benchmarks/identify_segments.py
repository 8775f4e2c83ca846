"""How long a multiple-shooting segment `anfc identify` should default to.

One synthetic 4 s log at 1 kHz (the nominal scenario, 5% sensor noise, a 0.3 N force bias,
noise key 3) is fitted with segments of 20, 50, 100 and 200 steps from the same start
(stiffness 7000 N/m, damping 30 N s/m, g0 0.3, mass factor 1.3); per length the fitted values,
their 95% intervals, the truth, whether each interval covers it, the residual RMS over the
noise level, the iterations and the wall time (the first call compiles). Writes
benchmarks/identify_segments.json. Run: python benchmarks/identify_segments.py
"""

from __future__ import annotations

import json
from pathlib import Path

import jax

from anfc_jax.identify import identify, synthetic_log
from anfc_jax.scenario import Scenario
from anfc_jax.sensors import SensorModel

OUT = Path(__file__).with_name("identify_segments.json")
START = {"stiffness": 7000.0, "damping": 30.0, "g0": 0.3, "mass_factor": 1.3}


def main() -> None:
    sc = Scenario(noise=0.05, sensors=SensorModel(force_bias=0.3))
    log = synthetic_log(sc, duration=4.0, key=jax.random.PRNGKey(3))
    truth = log.meta["truth"]
    out = {}
    for steps in (20, 50, 100, 200):
        res = identify(log, segment_steps=steps, initial=START)
        params = res["parameters"]
        out[steps] = {
            "iterations": res["iterations"],
            "seconds": res["seconds"],
            "first_call_seconds": res["first_call_seconds"],
            "params": {n: [p["value"], p["low95"], p["high95"], truth[n]]
                       for n, p in params.items()},  # fmt: skip
            "covered": sum(p["low95"] <= truth[n] <= p["high95"] for n, p in params.items()),
            "rms_over_noise": {c: v["rms_over_noise"] for c, v in res["channels"].items()},
        }
        print(steps, json.dumps(out[steps]))
    OUT.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
