import json, time, numpy as np, jax
from anfc_jax.identify import synthetic_log, identify
from anfc_jax.scenario import Scenario
from anfc_jax.sensors import SensorModel
sc = Scenario(noise=0.05, sensors=SensorModel(force_bias=0.3))
log = synthetic_log(sc, duration=4.0, key=jax.random.PRNGKey(3))
init = {"stiffness": 7000.0, "damping": 30.0, "g0": 0.3, "mass_factor": 1.3}
out = {}
for L in (20, 50, 100, 200):
    res = identify(log, segment_steps=L, initial=init)
    tr = log.meta["truth"]
    row = {"iterations": res["iterations"], "seconds": res["seconds"], "first_call_seconds": res["first_call_seconds"],
           "params": {n: [p["value"], p["low95"], p["high95"], tr[n]] for n, p in res["parameters"].items()},
           "covered": sum(p["low95"] <= tr[n] <= p["high95"] for n, p in res["parameters"].items()),
           "rms_over_noise": {c: v["rms_over_noise"] for c, v in res["channels"].items()}}
    out[L] = row
    print(L, json.dumps(row))
json.dump(out, open("benchmarks/identify_segments.json", "w"), indent=1)
