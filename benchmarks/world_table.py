"""The world table: the controllers on every named scenario beyond the paper's world.

Each named scenario of `anfc_jax.catalogue.WORLD_CASES` (paths and force profiles, sensors and
actuators and timing, surfaces; the paper's nominal case for reference) is run for 10 s at
1 ms (key 0, float32, metrics from 2 s) with each controller's default preset. A controller
that does not support a surface frame is not run on a non-flat surface (marked "n/a").
Writes results.json and table.md to --out.

  python benchmarks/world_table.py --out docs/results/world
  python benchmarks/world_table.py --controllers anfc,ctm,pid_force --families paths
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(names: list[str], kinds: list[str], duration: float) -> dict[str, dict[str, Any]]:
    from anfc_jax.catalogue import named_scenario
    from anfc_jax.controllers import registry
    from anfc_jax.sim import simulate

    out: dict[str, dict[str, Any]] = {}
    for name in names:
        sc = named_scenario(name)
        out[name] = {}
        for k in kinds:
            flat = sc.surface.kind == "flat" and sc.nominal_surface().kind == "flat"
            if not flat and not registry.get(k).supports_surface_frame:
                out[name][k] = None
                continue
            t0 = time.perf_counter()
            m = simulate(sc, k, duration=duration, record=False).metrics
            m = {key: float(np.asarray(v)) for key, v in m.items()}
            m["wall_s"] = time.perf_counter() - t0
            out[name][k] = m
        print(f"  {name}", flush=True)
    return out


def _cell(m: dict[str, Any] | None) -> str:
    if m is None:
        return "n/a"
    if m["diverged"]:
        t = m.get("divergence_time", math.nan)
        return f"diverged ({t:.2f} s)" if math.isfinite(t) else "diverged"
    return f"{1e3 * m['rms_position_error']:.2f} / {m['rms_force_error']:.3g}"


def table_md(res: dict[str, Any]) -> str:
    kinds = res["controllers"]
    lines = [
        "| family | scenario | " + " | ".join(kinds) + " |",
        "|---|---|" + "---|" * len(kinds),
    ]
    for family, names in res["families"].items():
        for name in names:
            row = res["results"][name]
            lines.append(
                f"| {family} | {name} | " + " | ".join(_cell(row[k]) for k in kinds) + " |"
            )
    lines.append("")
    d = res["duration_s"]
    window = f"[{min(2.0, d / 5):g}, {d:g}] s"
    lines.append(f"Cells: RMS position error (mm) / RMS force error (N) over t in {window}; "
                 "n/a: the controller takes no surface frame.")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "world")
    p.add_argument("--controllers", default="anfc,ctm")
    p.add_argument("--families", default="paths,sensing,surfaces")
    p.add_argument("--duration", type=float, default=10.0)
    args = p.parse_args(argv)
    from anfc_jax.catalogue import WORLD_CASES

    kinds = args.controllers.split(",")
    families = {"paper": ("nominal",)}
    families.update({f: WORLD_CASES[f] for f in args.families.split(",")})
    names = [n for ns in families.values() for n in ns]
    res = {
        "controllers": kinds,
        "families": {f: list(n) for f, n in families.items()},
        "duration_s": args.duration,
        "results": run(names, kinds, args.duration),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=1) + "\n")
    (args.out / "table.md").write_text(table_md(res) + "\n")
    print(table_md(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
