"""The report of a sweep directory, rendered: a Markdown page and its figures.

`write_report(DIR)` reads ``DIR/manifest.json`` and ``DIR/results.*``, computes every
statistic with `anfc_jax.sweep.summary.analyse` (with ``DIR/dgsm.json`` when it exists and
belongs to the same config; ``write_report(DIR, gradient_rows=K)`` first computes it,
`anfc_jax.sweep.dgsm.write_dgsm`) and writes into ``DIR/report/``: ``stats.json`` (all of it),
``report.md`` (self-contained text, images linked beside it), ``ecdf.png`` (ECDFs of RMS
position and force error per controller; diverged rows are +inf, so a curve that tops out
below 1 shows the divergence rate), ``factors.png`` (binned medians and quartiles of both
errors against every varied factor), ``failure_map.png`` (failure rate over the two factors
whose bins change the failure rate most) and ``sensitivity.png`` (a tornado chart of the
Sobol' indices, with the DGSM bounds). The Markdown sections: every rate with a 95% interval
(Wilson's; Clopper-Pearson's in stats.json) and the runs that would halve it, error quantiles
with distribution-free intervals, Sobol' indices (first-order and total from a Saltelli
design, else first-order from the given data), the DGSM and their ranking against the Sobol'
one, and the importance-sampling estimate of an ``importance`` design.

A row *succeeds* when it meets the config's ``[success]`` spec (`anfc_jax.metrics.meets_spec`:
not diverged and each metric below its bound; by default RMS force error < 1 N and RMS
position error < 1 cm).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.atomic import atomic_file
from anfc_jax.metrics import meets_spec
from anfc_jax.plots import file_subplots
from anfc_jax.sweep.dgsm import SWITCHING, read_dgsm, write_dgsm
from anfc_jax.sweep.store import write_json
from anfc_jax.sweep.summary import QUANTILES, analyse, factor_bins, sample_quantile
from anfc_jax.sweep.table import load_results
from anfc_jax.validate import check_int

__all__ = ["stats_sections", "write_report"]

# How the report shows each error: (metric, title, unit, scale from the metric's unit)
ERRORS = (
    ("rms_position_error", "RMS position error", "mm", 1e3),
    ("rms_force_error", "RMS force error", "N", 1.0),
)


def _plots(table, factors, controllers, success, ok, infl, out: Path) -> list[str]:
    import matplotlib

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
            codes, labels, centres = factor_bins(table[f])
            x = centres if centres is not None else np.arange(len(labels))
            for j, (m, title, unit, scale) in enumerate(ERRORS):
                ax = axes[i, j]
                for c in controllers:
                    rows = table["controller"] == c
                    qs = []
                    for b in range(len(labels)):
                        v = table[m][rows & (codes == b)] * scale
                        qs.append(sample_quantile(v, [0.25, 0.5, 0.75]) if len(v) else [np.nan] * 3)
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
        c1, l1, _ = factor_bins(table[f1])
        c2, l2, _ = factor_bins(table[f2])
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


def write_report(
    out_dir: str | Path, *, gradient_rows: int | None = None, n_boot: int = 200
) -> Path:
    """Write DIR/report/ (report.md, stats.json, PNGs) and return the Markdown path.

    Args:
      out_dir: a finished sweep directory.
      gradient_rows: an integer >= 1 (anything else is a ValueError): first compute the DGSM
        of that many rows per controller (re-run through `jax.vjp`, see
        `anfc_jax.sweep.dgsm.metric_gradients`) into DIR/dgsm.json; None (default) reports
        an existing DIR/dgsm.json of the same config.
      n_boot: bootstrap replicates of the Sobol' intervals.
    """
    if gradient_rows is not None:
        check_int("gradient_rows", gradient_rows, 1)
    root = Path(out_dir)
    manifest, table = load_results(root)
    cfg = manifest["config"]
    controllers = list(manifest["controllers"])
    success = dict(cfg["success"])
    factors = [f for f in manifest["varied"] if f in table]
    if gradient_rows is not None:
        write_dgsm(root, gradient_rows)
    extra = analyse(
        table, cfg, controllers=controllers, factors=factors, n_boot=n_boot,
        dgsm_result=read_dgsm(root, manifest["config_hash"]),
    )  # fmt: skip
    stats, infl = extra["controllers"], extra["influence"]
    out = root / "report"
    out.mkdir(parents=True, exist_ok=True)
    ok = meets_spec(table, success)
    images = _plots(table, factors, controllers, success, ok, infl, out)
    images += _tornado(extra, out)
    write_json(out / "stats.json", extra)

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
        if n == "design":
            continue
        txt = ", ".join(f"{k} = {v}" for k, v in spec.items() if k != "dist")
        lines.append(f"| `{n}` | {spec['dist']}: {txt} |")
    design = cfg["space"].get("design", {"kind": "random"})
    lines += ["", f"Design: `{json.dumps(design)}` (see `anfc_jax.sweep.design`)."]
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
    lines += ["", "Quantiles of RMS errors over the window; a diverged row counts as +inf."]
    if extra["design"] == "importance":
        lines.append(
            "These are rates of the proposal's sample, not of the space: the weighted "
            "estimates are under *Rare failures* below."
        )
    lines.append("")
    lines += stats_sections(extra)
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
        "sensitivity.png": "Tornado chart of the Sobol' indices (and DGSM bounds)",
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



def _iv(r: dict[str, Any], scale: float = 100.0, digits: int = 2) -> str:
    lo, hi = scale * r["lo"], scale * r["hi"]
    return f"{scale * r['rate']:.{digits}f}% [{lo:.{digits}f}, {hi:.{digits}f}]"


def _ci(v: float, lo: float, hi: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    return f"{v:.3f} [{lo:.3f}, {hi:.3f}]"


def stats_sections(extra: dict[str, Any]) -> list[str]:
    """The Markdown of the statistics sections (see module docstring)."""
    lines: list[str] = []
    pct = round(100 * extra["level"])
    if "rates" in extra:
        lines += [
            f"## Rates with {pct}% intervals",
            "",
            "Wilson score intervals (Clopper-Pearson's exact ones are in stats.json); "
            "*halve* is the total number of runs whose interval would be half as wide at the "
            "same rate. A spec is violated when its metric is not below the bound (a diverged "
            "row violates every error spec).",
            "",
            "| controller | rate | estimate [interval] | halve |",
            "|---|---|---|---|",
        ]
        for c, r in extra["rates"].items():
            rows = [("success", r["success"]), ("diverged", r["divergence"])]
            rows += [(f"violates {m}", v) for m, v in r["violation"].items()]
            for what, v in rows:
                lines.append(f"| {c} | {what} | {_iv(v)} | {v['runs_to_halve']} |")
        lines.append("")
    lines += [
        f"## Error quantiles with {pct}% intervals",
        "",
        "Distribution-free (order-statistic) intervals; a diverged row counts as +inf.",
        "",
        "| controller | metric | "
        + " | ".join(f"q{round(100 * q):02d}" for q in QUANTILES)
        + " |",
        "|---|---|" + "---|" * len(QUANTILES),
    ]
    for c, per in extra["quantiles"].items():
        for m, qs in per.items():
            scale, unit = (1e3, "mm") if "position" in m else (1.0, "N")
            cells = [
                f"{_fmt(q['value'], scale)} [{_fmt(q['lo'], scale)}, {_fmt(q['hi'], scale)}]"
                for q in qs
            ]
            lines.append(f"| {c} | {m} ({unit}) | " + " | ".join(cells) + " |")
    lines.append("")
    if "importance" in extra:
        lines += _importance_lines(extra)
    if "sobol" in extra:
        lines += _sobol_lines(extra)
    if extra.get("dgsm"):
        lines += _dgsm_lines(extra)
    return lines


def _sobol_lines(extra: dict[str, Any]) -> list[str]:
    saltelli = extra["design"] == "saltelli"
    lines = [
        "## Global sensitivity: Sobol' indices",
        "",
        (
            "First-order (S1, Saltelli 2010) and total (ST, Jansen) indices from the Saltelli "
            "design, with percentile-bootstrap intervals over the base points. S1: the share of "
            "the output's variance that the factor explains alone; ST: with all its interactions."
            if saltelli
            else "First-order indices (S1) from the given data (binned correlation ratio, "
            'bias-corrected, bootstrap intervals); total indices need `design = "saltelli"`.'
        ),
        "Outputs: the failure indicator, divergence, log10 of each error metric (a diverged "
        "row at its cap) and the contact-loss fraction.",
        "",
    ]
    for c, per in extra["sobol"].items():
        for name, res in per.items():
            if name not in (
                "failure",
                "log10 rms_position_error",
                "log10 rms_force_error",
                "diverged",
            ):
                continue
            lines += [f"### {c}: {name}", ""]
            if not res["_variance"] > 0:
                lines += ["Constant output: no variance to apportion.", ""]
                continue
            fs = [f for f in extra["sobol_factors"] if f in res]
            key = "ST" if saltelli else "S1"
            fs.sort(key=lambda f: -np.nan_to_num(res[f][key]))
            hdr = "| factor | S1 | ST |" if saltelli else "| factor | S1 |"
            lines += [hdr, "|---|---|---|" if saltelli else "|---|---|"]
            for f in fs:
                r = res[f]
                row = f"| `{f}` | {_ci(r['S1'], r['S1_lo'], r['S1_hi'])} |"
                if saltelli:
                    row += f" {_ci(r['ST'], r['ST_lo'], r['ST_hi'])} |"
                lines.append(row)
            if saltelli:
                s1 = sum(np.nan_to_num(res[f]["S1"]) for f in fs)
                lines += ["", f"Sum of S1: {s1:.3f} (1 - sum = the share of interactions)."]
            lines.append("")
    return lines


def _dgsm_lines(extra: dict[str, Any]) -> list[str]:
    lines = [
        "## Derivative-based sensitivity (DGSM) against Sobol'",
        "",
        "nu = mean over rows of (d output / d factor)^2, from `jax.vjp` through the batched "
        "closed loop (log10 of the RMS error = 0.5 log10 of the mean square, the smooth loss "
        "term), over the gradient rows that met the specs; *RMS effect* = sqrt(nu) x the "
        "factor's range (log10 units: the typical change of the output across the range); "
        "*normalised* = nu (b - a)^2 / (pi^2 V) for a uniform factor on [a, b], an upper bound "
        "on its total Sobol' index within those rows. Rows near the stability boundary are left "
        "out because the gradient of the long closed loop explodes there (*largest left out*: "
        "the largest |gradient| x range among them); the Sobol' indices above cover the whole "
        "box, failures included (a diverged row's error at its cap), so the two rankings answer "
        "different questions: what decides failure, and what moves the error where the "
        "controller works. "
        f"Switching times ({', '.join(SWITCHING)}) have no DGSM: a discrete-time metric is "
        "piecewise constant in them, so their gradient is zero almost everywhere.",
        "",
    ]
    for c, per in extra["dgsm"].items():
        for name, res in per.items():
            fs = sorted(
                (f for f in res if not f.startswith("_")), key=lambda f: -res[f]["normalised"]
            )
            lines += [
                f"### {c}: {name} ({res['_rows']} rows, {res.get('_left_out', 0)} left out)",
                "",
                "| factor | nu (per unit^2) | RMS effect | normalised [95% bootstrap] | "
                "largest left out |",
                "|---|---|---|---|---|",
            ]
            worst = res.get("_max_left_out", {})
            for f in fs:
                r = res[f]
                lines.append(
                    f"| `{f}` | {r['nu']:.3g} | {r.get('rms_effect', float('nan')):.3g} | "
                    f"{r['normalised']:.3g} [{r.get('normalised_lo', float('nan')):.3g}, "
                    f"{r.get('normalised_hi', float('nan')):.3g}] | "
                    f"{worst.get(f, float('nan')):.3g} |"
                )
            rk = extra["ranking"].get(c, {}).get(name)
            if rk:
                lines += [
                    "",
                    f"Ranking by {rk['index']} (Sobol'): {', '.join(rk['by_sobol'])}; by DGSM: "
                    f"{', '.join(rk['by_dgsm'])}; Spearman's rho = {rk['spearman']:.2f}.",
                ]
            lines.append("")
    return lines


def _importance_lines(extra: dict[str, Any]) -> list[str]:
    lines = [
        "## Rare failures: importance sampling",
        "",
        "Rows drawn from the design's proposal q and weighted by 1 / q(u); the variance is "
        "against plain Monte Carlo's p (1 - p) / N at the same number of runs N.",
        "",
        "| controller | rate | estimate [95% normal interval] | failures seen | variance ratio "
        "(MC / IS) | equivalent MC runs | ESS |",
        "|---|---|---|---|---|---|---|",
    ]
    for c, per in extra["importance"].items():
        for what, r in per.items():
            lines.append(
                f"| {c} | {what} | {100 * r['rate']:.3f}% [{100 * r['lo']:.3f}, "
                f"{100 * r['hi']:.3f}] | {r['failures']} / {r['n']} | {r['variance_ratio']:.2f} "
                f"| {r['equivalent_mc_runs']:.0f} | {r['ess']:.0f} |"
            )
    return [*lines, ""]


def _tornado(extra: dict[str, Any], out: Path) -> list[str]:
    """Bars of S1 and ST (whiskers: intervals) per factor, DGSM bounds as diamonds."""
    if "sobol" not in extra or not extra["sobol_factors"]:
        return []

    outputs = ("failure", "log10 rms_position_error", "log10 rms_force_error")
    panels = [
        (c, o) for c in extra["sobol"] for o in outputs if extra["sobol"][c][o]["_variance"] > 0
    ]
    if not panels:
        return []
    saltelli = extra["design"] == "saltelli"
    nf = len(extra["sobol_factors"])
    fig, axes = file_subplots(
        1, len(panels), figsize=(4.6 * len(panels), 0.5 * nf + 1.8), squeeze=False
    )
    for ax, (c, o) in zip(axes[0], panels, strict=True):
        res = extra["sobol"][c][o]
        key = "ST" if saltelli else "S1"
        fs = sorted(extra["sobol_factors"], key=lambda f: np.nan_to_num(res[f][key]))
        y = np.arange(len(fs))
        for name, off, col in (("ST", 0.2, "C0"), ("S1", -0.2, "C1")):
            if name == "ST" and not saltelli:
                continue
            v = np.array([res[f][name] for f in fs])
            err = np.abs(np.array([[res[f][f"{name}_lo"], res[f][f"{name}_hi"]] for f in fs]).T - v)
            ax.barh(y + off, v, height=0.38, color=col, xerr=err, capsize=2, label=name)
        dg = extra.get("dgsm", {}).get(c, {}).get(o)
        if dg:
            b = [dg[f]["normalised"] if f in dg else np.nan for f in fs]
            ax.plot(
                np.minimum(b, 1.05),
                y,
                "kD",
                ms=4,
                label="DGSM bound, rows that met the specs (clip 1.05)",
            )
        ax.set_yticks(y, fs, fontsize=8)
        ax.set_xlim(min(0.0, ax.get_xlim()[0]), 1.1)
        ax.set_title(f"{c}: {o}", fontsize=9)
        ax.grid(alpha=0.3, axis="x")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "sensitivity.png", dpi=110)
    return ["sensitivity.png"]
