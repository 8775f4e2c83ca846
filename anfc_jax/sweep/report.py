"""The report of a sweep directory: statistics, plots and a Markdown page beside them.

`write_report(DIR)` reads ``DIR/manifest.json`` and ``DIR/results.*`` and writes into
``DIR/report/``: ``report.md`` (self-contained text, images linked beside it), ``stats.json``,
``ecdf.png`` (ECDFs of RMS position and force error per controller; diverged rows are +inf,
so a curve that tops out below 1 shows the divergence rate), ``factors.png`` (binned medians
and quartiles of both errors against every varied factor) and ``failure_map.png`` (failure
rate over the two factors whose bins change the failure rate most).

A row *succeeds* when it did not diverge and each metric of the config's ``[success]`` table
is below its bound (default RMS force error < 1 N and RMS position error < 1 cm).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.sweep.store import atomic_file, read_table, write_json

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
ERRORS = (
    ("rms_position_error", "RMS position error", "mm", 1e3),
    ("rms_force_error", "RMS force error", "N", 1.0),
)
N_BINS = 10


def load_results(out_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(manifest, results table) of a finished sweep directory."""
    root = Path(out_dir)
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise ValueError(f"{root} holds no sweep (no manifest.json)")
    manifest = json.loads(mpath.read_text())
    fmt = manifest["config"]["format"]
    rpath = root / f"results.{fmt}"
    if not rpath.is_file():
        raise ValueError(f"{root} holds no results.{fmt}: the sweep has not finished (--resume)")
    return manifest, read_table(rpath)


def _quantile(v: np.ndarray, q: Any) -> Any:
    """Sample quantiles without interpolation, so +inf (diverged) rows give inf, not NaN."""
    return np.quantile(v, q, method="inverted_cdf")


def success_mask(table: dict[str, np.ndarray], success: dict[str, float]) -> np.ndarray:
    """Not diverged and every thresholded metric below its bound."""
    ok = ~table["diverged"].astype(bool)
    for m, bound in success.items():
        ok &= table[m] < bound
    return ok


def controller_stats(
    table: dict[str, np.ndarray], controllers: list[str], success: dict[str, float]
) -> dict[str, dict[str, Any]]:
    """Per controller: rows, success and divergence rate, error quantiles (m, N)."""
    ok = success_mask(table, success)
    out = {}
    for c in controllers:
        rows = table["controller"] == c
        n = int(rows.sum())
        st: dict[str, Any] = {
            "n": n,
            "success_rate": float(ok[rows].mean()) if n else float("nan"),
            "divergence_rate": float(table["diverged"][rows].mean()) if n else float("nan"),
        }
        for m, *_ in ERRORS:
            v = table[m][rows]
            st[m] = {
                f"q{round(q * 100):02d}": float(_quantile(v, q)) if n else float("nan")
                for q in QUANTILES
            }
        out[c] = st
    return out


def _bins(v: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray | None]:
    """Bin codes, labels, and numeric bin centres (None for a categorical factor)."""
    if v.dtype.kind in "US" or len(np.unique(v)) <= N_BINS:
        cats = np.unique(v)
        codes = np.searchsorted(cats, v)
        centres = None if v.dtype.kind in "US" else cats.astype(float)
        return codes, [f"{c:.3g}" if centres is not None else str(c) for c in cats], centres
    edges = np.quantile(v, np.linspace(0, 1, N_BINS + 1))
    edges = np.unique(edges)
    codes = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2)
    centres = 0.5 * (edges[:-1] + edges[1:])
    return codes, [f"{c:.3g}" for c in centres], centres


def influence(
    table: dict[str, np.ndarray], factors: list[str], controllers: list[str], ok: np.ndarray
) -> dict[str, float]:
    """Per factor: the spread (max - min) of binned failure rates, averaged over controllers."""
    out = {}
    for f in factors:
        codes, _, _ = _bins(table[f])
        spreads = []
        for c in controllers:
            rows = table["controller"] == c
            rates = [1 - ok[rows & (codes == b)].mean() for b in np.unique(codes[rows])]
            spreads.append(max(rates) - min(rates) if rates else 0.0)
        out[f] = float(np.mean(spreads))
    return out


def _plots(table, factors, controllers, success, ok, infl, out: Path) -> list[str]:
    import matplotlib

    from anfc_jax.plots import file_subplots

    made = []
    colors = {c: f"C{i}" for i, c in enumerate(controllers)}

    fig, axes = file_subplots(1, 2, figsize=(10, 4))
    for ax, (m, title, unit, scale) in zip(axes, ERRORS, strict=True):
        for c in controllers:
            v = np.sort(table[m][table["controller"] == c]) * scale
            if len(v):
                ax.step(
                    v, np.arange(1, len(v) + 1) / len(v), where="post", color=colors[c], label=c
                )
        if m in success:
            ax.axvline(success[m] * scale, color="k", ls="--", lw=1, label="threshold")
        ax.set_xscale("log")
        ax.set_xlabel(f"{title} ({unit})")
        ax.set_ylabel("fraction of scenarios")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "ecdf.png", dpi=110)
    made.append("ecdf.png")

    if factors:
        fig, axes = file_subplots(len(factors), 2, figsize=(10, 2.8 * len(factors)), squeeze=False)
        for i, f in enumerate(factors):
            codes, labels, centres = _bins(table[f])
            x = centres if centres is not None else np.arange(len(labels))
            for j, (m, title, unit, scale) in enumerate(ERRORS):
                ax = axes[i, j]
                for c in controllers:
                    rows = table["controller"] == c
                    qs = []
                    for b in range(len(labels)):
                        v = table[m][rows & (codes == b)] * scale
                        qs.append(_quantile(v, [0.25, 0.5, 0.75]) if len(v) else [np.nan] * 3)
                    qs = np.where(np.isfinite(qs), qs, np.nan)
                    ax.plot(x, qs[:, 1], "o-", color=colors[c], label=c, ms=3)
                    ax.fill_between(x, qs[:, 0], qs[:, 2], color=colors[c], alpha=0.15)
                if m in success:
                    ax.axhline(success[m] * scale, color="k", ls="--", lw=1)
                ax.set_yscale("log")
                ax.set_xlabel(f)
                ax.set_ylabel(f"{title} ({unit})")
                if centres is None:
                    ax.set_xticks(x, labels, rotation=30)
                ax.grid(alpha=0.3)
            axes[i, 0].legend(fontsize=8)
        fig.suptitle("binned medians (lines) and quartiles (bands)")
        fig.tight_layout()
        fig.savefig(out / "factors.png", dpi=100)
        made.append("factors.png")

    if len(factors) >= 2:
        f1, f2 = sorted(factors, key=lambda f: -infl[f])[:2]
        c1, l1, _ = _bins(table[f1])
        c2, l2, _ = _bins(table[f2])
        fig, axes = file_subplots(
            1, len(controllers), figsize=(5 * len(controllers), 4.2), squeeze=False
        )
        for ax, c in zip(axes[0], controllers, strict=True):
            rows = table["controller"] == c
            rate = np.full((len(l2), len(l1)), np.nan)
            for a in range(len(l1)):
                for b in range(len(l2)):
                    sel = rows & (c1 == a) & (c2 == b)
                    if sel.any():
                        rate[b, a] = 1 - ok[sel].mean()
            cmap = matplotlib.colormaps["magma_r"].with_extremes(bad="0.85")  # grey: no data
            im = ax.imshow(rate, origin="lower", vmin=0, vmax=1, cmap=cmap, aspect="auto")
            ax.set_xticks(range(len(l1)), l1, rotation=45, fontsize=7)
            ax.set_yticks(range(len(l2)), l2, fontsize=7)
            ax.set_xlabel(f1)
            ax.set_ylabel(f2)
            ax.set_title(f"{c}: failure rate")
            fig.colorbar(im, ax=ax)
        fig.tight_layout()
        fig.savefig(out / "failure_map.png", dpi=110)
        made.append("failure_map.png")
    return made


def _fmt(v: float, scale: float = 1.0) -> str:
    return "inf" if not np.isfinite(v) else f"{v * scale:.3g}"


def write_report(out_dir: str | Path) -> Path:
    """Write DIR/report/ (report.md, stats.json, PNGs) and return the Markdown path."""
    root = Path(out_dir)
    manifest, table = load_results(root)
    cfg = manifest["config"]
    controllers = list(manifest["controllers"])
    success = dict(cfg["success"])
    factors = [f for f in manifest["varied"] if f in table]
    ok = success_mask(table, success)
    stats = controller_stats(table, controllers, success)
    infl = influence(table, factors, controllers, ok) if factors else {}
    out = root / "report"
    out.mkdir(parents=True, exist_ok=True)
    images = _plots(table, factors, controllers, success, ok, infl, out)
    write_json(out / "stats.json", {"controllers": stats, "influence": infl, "success": success})

    summary = {}
    if (root / "summary.json").is_file():
        summary = json.loads((root / "summary.json").read_text())
    crit = " and ".join(f"{m} < {b:g}" for m, b in success.items())
    lines = [
        f"# Sweep report: {cfg['name']}",
        "",
        cfg.get("description") or "",
        "",
        f"- scenarios: {cfg['n']} x {len(controllers)} controllers ({', '.join(controllers)}), "
        f"seed {cfg['seed']}",
        f"- simulation: {cfg['duration']:g} s at dt = {cfg['dt']:g} s, {cfg['integrator']}, "
        f"{cfg['dtype']}, metrics from t = {cfg['transient']:g} s",
        f"- success: not diverged and {crit or 'nothing else'}",
        f"- config hash `{manifest['config_hash'][:16]}`, anfc-jax {manifest['package_version']}, "
        f"jax {manifest['jax_version']}",
    ]
    if manifest.get("overrides"):
        lines.append(f"- overrides: `{' '.join(manifest['overrides'])}`")
    if summary.get("run_s"):
        lines.append(
            f"- last run: {summary['wall_s']:.1f} s wall ({summary['compile_s']:.1f} s compile), "
            f"{summary['processes']} process(es) x {summary['devices_per_process']} "
            f"{summary['device_kind']} device(s); {summary['scenario_steps_per_s']:.3g} "
            "scenario-steps/s"
        )
    lines += ["", "## Parameter space", "", "| name | spec |", "|---|---|"]
    for n, spec in cfg["space"].items():
        txt = ", ".join(f"{k} = {v}" for k, v in spec.items() if k != "dist")
        lines.append(f"| `{n}` | {spec['dist']}: {txt} |")
    lines += [
        "",
        "## Per controller",
        "",
        "| controller | n | success | diverged | pos. error q50 / q95 / q99 (mm) "
        "| force error q50 / q95 / q99 (N) |",
        "|---|---|---|---|---|---|",
    ]
    for c, st in stats.items():
        p, f = st["rms_position_error"], st["rms_force_error"]
        lines.append(
            f"| {c} | {st['n']} | {100 * st['success_rate']:.2f}% | "
            f"{100 * st['divergence_rate']:.2f}% | "
            f"{_fmt(p['q50'], 1e3)} / {_fmt(p['q95'], 1e3)} / {_fmt(p['q99'], 1e3)} | "
            f"{_fmt(f['q50'])} / {_fmt(f['q95'])} / {_fmt(f['q99'])} |"
        )
    lines += ["", "Quantiles of RMS errors over the window; a diverged row counts as +inf.", ""]
    if infl:
        lines += [
            "## Influence on failure",
            "",
            "Spread (max - min) of the failure rate across bins of each factor, mean "
            "over controllers:",
            "",
            "| factor | spread |",
            "|---|---|",
        ]
        for f in sorted(infl, key=lambda k: -infl[k]):
            lines.append(f"| `{f}` | {infl[f]:.3f} |")
        lines.append("")
    titles = {
        "ecdf.png": "Error distributions",
        "factors.png": "Errors against each factor",
        "failure_map.png": "Failure map over the two most influential factors",
    }
    for img in images:
        lines += [f"## {titles[img]}", "", f"![{titles[img]}]({img})", ""]
    worst = root / "worst"
    if worst.is_dir():
        files = sorted(p.name for p in worst.glob("*.npz"))
        if files:
            lines += [
                "## Worst scenarios",
                "",
                f"Full time series (record=True) in `worst/`: {', '.join(files)}",
                "",
            ]
    path = out / "report.md"
    with atomic_file(path) as fh:
        fh.write("\n".join(lines).encode())
    return path
