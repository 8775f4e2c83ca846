"""The outputs of a comparison: results.json, table.md and figures/ (matplotlib, PNG).

The table has one row per entry: what it knows, then for each part that ran its columns:
the paper cases as RMS position (mm) / RMS force (N) ("div": diverged), the Monte Carlo
success and divergence rates in % with Wilson 95% intervals and the p95 RMS errors, and the
worst spec margin rho found (< 0: a violation; positive: none found in the budget).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.atomic import atomic_file
from anfc_jax.jsonio import dump_json
from anfc_jax.plots import file_subplots
from anfc_jax.scenario import PAPER_CASES


def _num(v: Any, fmt: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(scale * v, fmt)


def _pct(r: dict[str, Any]) -> str:
    return f"{100 * r['rate']:.2f} [{100 * r['lo']:.2f}, {100 * r['hi']:.2f}]"


def _cases(doc: dict[str, Any]) -> list[str]:
    """The paper cases that ran, in the paper's order (stored results have sorted keys)."""
    first = next(iter(doc["paper_cases"].values()), {})
    return sorted(first, key=lambda c: PAPER_CASES.index(c) if c in PAPER_CASES else len(first))


def table_md(doc: dict[str, Any]) -> str:
    """The Markdown table of a results document (see module docstring)."""
    cases = _cases(doc)
    mc, wc = doc["monte_carlo"]["controllers"], doc["worst_case"]
    head = ["controller", "knows", *cases]
    if mc:
        head += ["MC success % [95% CI]", "MC diverged %", "MC p95 RMS pos (mm)",
                 "MC p95 RMS force (N)"]  # fmt: skip
    if wc:
        head.append("worst margin (fixed budget)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, info in doc["controllers"].items():
        row = [label, info["knows"]]
        for c in cases:
            r = doc["paper_cases"][label][c]
            row.append("div" if r["diverged"] else
                       f"{_num(r['rms_position_error'], '.2f', 1e3)} / "
                       f"{_num(r['rms_force_error'], '.2f')}")  # fmt: skip
        if mc:
            m = mc[label]
            q = m["quantiles"]
            row += [_pct(m["success"]), _pct(m["divergence"]),
                    _num(q["rms_position_error"]["p95"], ".2f", 1e3),
                    _num(q["rms_force_error"]["p95"], ".2f")]  # fmt: skip
        if wc:
            row.append(_num(wc[label]["worst_value"], ".3g"))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def success_figure(doc: dict[str, Any], path: Path) -> Path:
    """Monte Carlo success rate of each entry with its Wilson 95% interval (horizontal bars)."""
    mc = doc["monte_carlo"]["controllers"]
    labels = list(mc)
    rate = np.array([100 * mc[k]["success"]["rate"] for k in labels])
    lo = np.array([100 * mc[k]["success"]["lo"] for k in labels])
    hi = np.array([100 * mc[k]["success"]["hi"] for k in labels])
    fig, ax = file_subplots(1, 1, figsize=(7, 0.4 * len(labels) + 1.5))
    y = np.arange(len(labels))
    ax.barh(y, rate, xerr=[rate - lo, hi - rate], color="tab:blue", alpha=0.8, capsize=3)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    n = next(iter(mc.values()))["n"]
    ax.set_xlabel(f"Monte Carlo success % ({n} plants, Wilson 95% interval)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def paper_figure(doc: dict[str, Any], path: Path) -> Path:
    """RMS position against RMS force error in each paper case, one marker per entry (log-log;
    diverged runs are left out)."""
    cases = _cases(doc)
    fig, ax = file_subplots(1, 1, figsize=(8, 5.5))
    markers = "osD^v<>"  # 7 markers against 10 colours: distinct up to 70 entries
    for i, (label, pc) in enumerate(doc["paper_cases"].items()):
        pts = [(1e3 * pc[c]["rms_position_error"], pc[c]["rms_force_error"]) for c in cases
               if not pc[c]["diverged"] and pc[c]["rms_position_error"] is not None
               and pc[c]["rms_force_error"] is not None]  # fmt: skip
        if pts:
            x, f = np.array(pts).T
            ax.scatter(x, np.maximum(f, 1e-3), marker=markers[i % len(markers)], label=label,
                       alpha=0.8)  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMS position error (mm)")
    ax.set_ylabel("RMS force error (N, floored at 1e-3)")
    ax.set_title(f"paper cases ({', '.join(cases)})")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def worst_figure(doc: dict[str, Any], path: Path) -> Path:
    """The worst spec margin rho each entry's fixed-budget search found (< 0: a violation)."""
    wc = doc["worst_case"]
    labels = list(wc)
    rho = np.array([np.nan if wc[k]["worst_value"] is None else wc[k]["worst_value"]
                    for k in labels])  # fmt: skip
    fig, ax = file_subplots(1, 1, figsize=(7, 0.4 * len(labels) + 1.5))
    y = np.arange(len(labels))
    ax.barh(y, rho, color=np.where(rho < 0, "tab:red", "tab:green"), alpha=0.8)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel("worst spec margin rho found (< 0: violation)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def _write_text(path: Path, text: str) -> None:
    with atomic_file(path) as f:
        f.write(text.encode())


def write_outputs(doc: dict[str, Any], out: Path) -> list[Path]:
    """Write results.json (strict JSON), table.md and the figures of each part that ran."""
    dump_json(out / "results.json", doc, indent=1)
    _write_text(out / "table.md", table_md(doc) + "\n")
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    paths = [out / "results.json", out / "table.md"]
    if doc["paper_cases"]:
        paths.append(paper_figure(doc, figs / "paper_errors.png"))
    if doc["monte_carlo"]["controllers"]:
        paths.append(success_figure(doc, figs / "mc_success.png"))
    if doc["worst_case"]:
        paths.append(worst_figure(doc, figs / "worst_margin.png"))
    return paths
