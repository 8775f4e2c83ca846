"""`simulate_batch` from a plain Python process: one device (the old default, now
``ANFC_HOST_DEVICES=0``), the new default (one host device per core, set by `import anfc_jax`)
and the flags `anfc bench` gives its two-device rows, side by side in one run.

Each variant runs in its own fresh process (XLA reads its flags once), interleaved over
`--rounds` rounds; each process times `--repeats` calls after a warm-up and reports its best
wall and CPU time. The batch: plants of the robustness_100k box (noisy), 2 s.

    .venv/bin/python benchmarks/host_devices_bench.py      # writes host_devices_bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

PROBE = r"""
import json, sys, time, tomllib
import numpy as np
import anfc_jax as anfc, jax
from anfc_jax.sweep.space import ParameterSpace
n, steps, repeats = (int(a) for a in sys.argv[1:4])
space = ParameterSpace.from_dict(tomllib.loads(open(sys.argv[4]).read())["space"])
sc, _ = space.sample(0, np.arange(n))
keys = space.keys(0, np.arange(n))
def run():
    t = anfc.simulate_batch(sc, "anfc", duration=steps * 1e-3, key=keys, record=False)
    jax.block_until_ready(t.metrics)
run()
best_w = best_c = float("inf")
for _ in range(repeats):
    w, c = time.perf_counter(), time.process_time()
    run()
    best_w = min(best_w, time.perf_counter() - w); best_c = min(best_c, time.process_time() - c)
print(json.dumps({"devices": len(jax.local_devices()), "wall_s": best_w, "cpu_s": best_c,
                  "steps_per_s": n * steps / best_w}))
"""

VARIANTS = {
    "one device (ANFC_HOST_DEVICES=0)": {"ANFC_HOST_DEVICES": "0"},
    "plain process (new default)": {},
    "anfc bench two-device flags": {
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2 --xla_cpu_multi_thread_eigen=false"
    },
}
CONFIG = Path(__file__).resolve().parents[1] / "sweeps" / "robustness_100k.toml"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("host_devices_bench.json"))
    args = p.parse_args(argv)
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ANFC_HOST_DEVICES")}
    best: dict[str, dict] = {}
    for _ in range(args.rounds):
        for name, env in VARIANTS.items():
            cmd = [sys.executable, "-c", PROBE, str(args.batch), str(args.steps),
                   str(args.repeats), str(CONFIG)]  # fmt: skip
            out = subprocess.run(cmd, env={**base, **env}, capture_output=True, text=True)
            if out.returncode:
                print(out.stderr[-2000:], file=sys.stderr)
                return 1
            row = json.loads(out.stdout.strip().splitlines()[-1])
            if name not in best or row["wall_s"] < best[name]["wall_s"]:
                best[name] = row
            print(name, row, flush=True)
    ref = best["anfc bench two-device flags"]["steps_per_s"]
    for row in best.values():
        row["vs_bench_two_devices"] = row["steps_per_s"] / ref
    settings = {k: v for k, v in vars(args).items() if k != "json"}
    result = {"machine": platform.processor() or platform.machine(), "cores": os.cpu_count(),
              "settings": settings, "rows": best}  # fmt: skip
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print("| process | devices | M scenario-steps/s | wall (s) | CPU (s) | of anfc bench 2-dev |")
    print("|---|---|---|---|---|---|")
    for name, r in best.items():
        print(f"| {name} | {r['devices']} | {r['steps_per_s'] / 1e6:.2f} | {r['wall_s']:.3f} | "
              f"{r['cpu_s']:.3f} | {r['vs_bench_two_devices']:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
