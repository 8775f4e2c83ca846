"""Render an `anfc bench --json` file as the Markdown tables of benchmarks/RESULTS.md.

    python benchmarks/render_results.py benchmarks/results.json > /tmp/tables.md

Throughput in millions of closed-loop scenario-steps per second (batch x steps / median wall s).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _m(v: float | None) -> str:
    return "" if v is None else f"{v / 1e6:.3g}"


def throughput_table(rows: list[dict[str, Any]]) -> str:
    """One row per (controller, dtype, integrator, batch): 1 device, all devices, NumPy."""
    tp = [r for r in rows if r["kind"] == "throughput" and not r.get("noise")]
    npy = {(r["controller"], r["dtype"], r["integrator"], r["batch"]): r["steps_per_s"]
           for r in rows if r["kind"] == "numpy" and "steps_per_s" in r}  # fmt: skip
    n_all = max((r["devices"] for r in tp), default=1)
    keys = sorted({(r["controller"], r["dtype"], r["integrator"], r["batch"]) for r in tp},
                  key=lambda k: (k[0], k[1], k[2] != "semi_implicit_euler", k[3]))  # fmt: skip
    by = {(r["controller"], r["dtype"], r["integrator"], r["batch"], r["devices"]): r for r in tp}
    out = [
        f"| controller | dtype | integrator | batch | steps | 1 device (M/s) | {n_all} devices "
        "(M/s) | NumPy (M/s) | JAX best / NumPy | compile 1 dev (s) | flops / step | "
        "transc. / step | bytes / step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in keys:
        one, alln = by.get(k + (1,)), by.get(k + (n_all,))
        ref = one or alln
        best = max(r["steps_per_s"] for r in (one, alln) if r)
        ratio = f"{best / npy[k]:.1f}x" if k in npy else ""
        out.append(
            f"| {k[0]} | {k[1]} | {k[2].replace('semi_implicit_euler', 'semi-implicit Euler')} "
            f"| {k[3]} | {ref['steps']} | {_m(one and one['steps_per_s'])} | "
            f"{_m(alln and alln['steps_per_s'])} | {_m(npy.get(k))} | {ratio} | "
            f"{one['compile_s']:.1f} | {ref.get('flops_per_step', 0):.0f} | "
            f"{ref.get('transcendentals_per_step', 0):.0f} | {ref.get('bytes_per_step', 0):.0f} |"
            if one
            else f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {ref['steps']} | | "
            f"{_m(alln['steps_per_s'])} | {_m(npy.get(k))} | {ratio} | | | | |"
        )
    noisy = [r for r in rows if r["kind"] == "throughput" and r.get("noise")]
    if noisy:
        head = "With sensor noise drawn from a key per scenario (the headline configuration):"
        out += ["", head, "", "| devices | batch | steps | M/s |", "|---|---|---|---|"]
        out += [f"| {r['devices']} | {r['batch']} | {r['steps']} | {_m(r['steps_per_s'])} |"
                for r in noisy]  # fmt: skip
    return "\n".join(out)


def other_tables(rows: list[dict[str, Any]]) -> str:
    out = []
    grad = [r for r in rows if r["kind"] == "grad"]
    if grad:
        out += ["| gradient (batch, steps) | wall s | / forward | compile s |", "|---|---|---|---|"]
        out += [f"| {r['detail'].split(':')[0]} ({r['batch']}, {r['steps']}) | {r['wall_s']:.2f} | "
                f"{r['ratio_to_forward']:.2f} | {r['compile_s']:.1f} |" for r in grad]  # fmt: skip
        out.append("")
    mem = [r for r in rows if r["kind"] == "memory"]
    if mem:
        out += ["| memory (batch 64) | steps | XLA temp (MB) | RSS peak (MB) | RSS growth in "
                "the run (MB) | wall s |", "|---|---|---|---|---|---|"]  # fmt: skip
        out += [f"| {r['mode']} | {r['steps']} | {r['xla_temp_mb']:.1f} | {r['rss_peak_mb']:.0f} | "
                f"{r['rss_peak_mb'] - r['rss_before_mb']:.1f} | {r['wall_s']:.2f} |"
                for r in mem]  # fmt: skip
        out.append("")
    cache = [r for r in rows if r["kind"] == "cache"]
    if cache:
        out += ["| paper run (6 cases; ANFC both presets, CTM) | first call s | steady s | "
                "compile or cache load s | import s |", "|---|---|---|---|---|"]  # fmt: skip
        for r, label in zip(cache, ("cold cache", "warm cache"), strict=False):
            out.append(f"| {label} | {r['first_s']:.2f} | {r['steady_s']:.2f} | "
                       f"{r['compile_s']:.2f} | {r['import_s']:.2f} |")  # fmt: skip
    return "\n".join(out)


def comparison_table(rows: list[dict[str, Any]]) -> str:
    """This tree against the `--baseline` tree, measurement by measurement (same run)."""

    def key(r: dict[str, Any]) -> tuple:
        return (
            r["kind"],
            r.get("controller"),
            r.get("dtype"),
            r.get("integrator"),
            r.get("batch"),
            r.get("devices"),
            r.get("noise", ""),
            r.get("steps"),
            r.get("detail", "").split(":")[0] if r["kind"] in ("grad", "cache") else "",
        )

    base = {key(r): r for r in rows if r.get("tree") == "baseline"}
    out = ["| measure | controller | dtype | batch | devices | this tree | baseline | ratio |",
           "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        b = base.get(key(r))
        if r.get("tree", "this") != "this" or b is None or r["kind"] == "memory":
            continue
        if r["kind"] == "cache":
            what, v, w = r["detail"].split(":")[0], r["first_s"], b["first_s"]
            cells = (f"{v:.2f} s", f"{w:.2f} s", f"{w / v:.2f}x faster")
        elif r["kind"] == "grad":
            what = r["detail"].split(":")[0] + " (x forward)"
            v, w = r["ratio_to_forward"], b["ratio_to_forward"]
            cells = (f"{v:.2f}x ({r['wall_s']:.3f} s)", f"{w:.2f}x ({b['wall_s']:.3f} s)",
                     f"{b['wall_s'] / r['wall_s']:.2f}x faster")  # fmt: skip
        else:
            what = r["kind"] + (" (noisy, a key per scenario)" if r.get("noise") else "")
            v, w = r["steps_per_s"], b["steps_per_s"]
            cells = (f"{_m(v)} M/s", f"{_m(w)} M/s", f"{v / w:.2f}x")
        out.append(f"| {what} | {r.get('controller')} | {r.get('dtype')} | {r.get('batch')} | "
                   f"{r.get('devices')} | " + " | ".join(cells) + " |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str]) -> int:
    doc = json.loads(Path(argv[0]).read_text())
    if any(r.get("tree") == "baseline" for r in doc["rows"]):
        print(comparison_table(doc["rows"]))
        print()
        doc["rows"] = [r for r in doc["rows"] if r.get("tree", "this") == "this"]
    m = doc["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}, JAX {m['jax']}.\n")
    cmds = doc["command"] if isinstance(doc["command"], list) else [doc["command"]]
    print("Command(s): " + "; ".join(f"`{c}`" for c in cmds) + "\n")
    print(throughput_table(doc["rows"]))
    print()
    print(other_tables(doc["rows"]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
