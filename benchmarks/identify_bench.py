"""Identification wall time: one 10 s log, 64 logs at once, autodiff against finite differences.

In float64 (both Jacobians at full accuracy; JAX_ENABLE_X64 is set here), 11 parameters
(stiffness, damping, g0, mass factor, three joint viscous and three Coulomb frictions, the
force bias) from the nominal start, segments of 100 steps, 5% sensor noise:

- one 10 s log at 1 kHz, fitted with `jax.jacfwd` Jacobians ("forward") and with central
  differences of every parameter and start state in one batched rollout per iteration
  ("central", the approach of finite-difference identifiers such as `mujoco.sysid`), each run
  twice: the first call compiles, the second is warm;
- 64 logs of 1 s, each fitted on its own in one vmapped problem (`identify_each`), warm.

For each: the LM wall time (warm), iterations, seconds per iteration, and the largest
difference of the fitted values between the two Jacobians relative to their interval's half
width. Writes benchmarks/identify_bench.json. Run: python benchmarks/identify_bench.py
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402

import anfc_jax as anfc  # noqa: E402
from anfc_jax.identify.fit import identify, identify_each  # noqa: E402
from anfc_jax.identify.logs import log_from_trajectory  # noqa: E402
from anfc_jax.sensors import SensorModel  # noqa: E402

OUT = Path(__file__).with_name("identify_bench.json")
PARAMS = ("stiffness", "damping", "g0", "mass_factor", "viscous1", "viscous2", "viscous3",
          "coulomb1", "coulomb2", "coulomb3", "force_bias")  # fmt: skip


def _timed(fn):
    fn()  # compile
    t0 = time.perf_counter()
    res = fn()
    return res, time.perf_counter() - t0


def main() -> None:
    sc = anfc.Scenario(noise=0.05, sensors=SensorModel(force_bias=0.3))
    one = anfc.simulate(sc, "anfc", duration=10.0, key=jax.random.PRNGKey(5))
    log = log_from_trajectory(one, sc, 1e-3, name="ten_seconds")
    out: dict = {"device": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                 "dtype": "float64", "params": list(PARAMS), "segment_steps": 100}  # fmt: skip
    fits = {}
    for jac in ("forward", "central"):
        res, wall = _timed(lambda jac=jac: identify(log, PARAMS, jacobian=jac))
        fits[jac] = res
        out[f"one_10s_log_{jac}"] = {"wall_seconds_warm": wall, "iterations": res["iterations"],
                                     "seconds_per_iteration": wall / (res["iterations"] + 1),
                                     "trustworthy": res["trustworthy"]}  # fmt: skip
    fwd, cen = fits["forward"]["parameters"], fits["central"]["parameters"]
    out["forward_vs_central_max_difference_over_half_width"] = max(
        abs(fwd[n]["value"] - cen[n]["value"]) / (0.5 * (fwd[n]["high95"] - fwd[n]["low95"]))
        for n in PARAMS
    )
    out["speedup_forward_over_central"] = (out["one_10s_log_central"]["wall_seconds_warm"]
                                           / out["one_10s_log_forward"]["wall_seconds_warm"])
    n = 64
    keys = jax.random.split(jax.random.PRNGKey(6), n)
    batch = anfc.simulate_batch(anfc.stack_scenarios([sc] * n), "anfc", duration=1.0, key=keys)
    logs = [log_from_trajectory(batch, sc, 1e-3, name=f"log{i}", member=i) for i in range(n)]
    res, wall = _timed(lambda: identify_each(logs, PARAMS))
    out["64_logs_1s_each_forward"] = {"wall_seconds_warm": wall,
                                      "iterations": res[0]["iterations"],
                                      "trustworthy_share": sum(r["trustworthy"] for r in res) / n}
    print(json.dumps(out, indent=1))
    OUT.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
