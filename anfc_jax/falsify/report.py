"""What a search writes besides its tables: witnesses, the best-value figure and report.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import cast_floats
from anfc_jax.atomic import atomic_file
from anfc_jax.experiment import set_fields
from anfc_jax.falsify.box import BLACK_BOX_FIELDS, Box
from anfc_jax.falsify.config import FalsifyConfig
from anfc_jax.falsify.objective import GRADIENT_METRICS, spec_margin
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.plots import file_subplots, member, scenario_figure
from anfc_jax.scenario import Scenario
from anfc_jax.sim import simulate_batch


def resimulate(cfg: FalsifyConfig, box: Box, U: np.ndarray) -> Any:
    """The plants at unit-cube points U (n, d) re-simulated with ``record=True``.

    The scenarios are built as the search built them (the field values computed from u in the
    config's dtype), with the search's noise key, so a witness replays its evaluation (up to
    the floating-point differences between batch layouts).

    Returns:
      The batched `anfc_jax.sim.Trajectory`.
    """
    dtype = cfg.jax_dtype
    base = cast_floats(cfg.base, dtype)
    rows = [set_fields(base, box.values_jax(jnp.asarray(u, dtype))) for u in np.atleast_2d(U)]
    stacked: Scenario = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *rows)
    keys = jnp.tile(jnp.asarray(cfg.noise_key)[None], (len(rows), 1))
    return simulate_batch(
        stacked,
        controller=cfg.controller,
        gains=cfg.gains,
        dt=cfg.sweep.dt,
        duration=cfg.sweep.duration,
        key=keys,
        integrator=cfg.sweep.integrator,
        dtype=cfg.sweep.dtype,
        transient=cfg.sweep.transient,
        record=True,
    )


def _u_of(table: dict[str, np.ndarray], names: tuple[str, ...], rows: np.ndarray) -> np.ndarray:
    return np.stack([table[f"u.{n}"][rows] for n in names], axis=-1)


def save_witness(path: Path, traj: Any, i: int, extra: dict[str, Any]) -> None:
    """Member i of a batched trajectory (and `extra` arrays) to an NPZ, atomically."""
    tr = member(traj, i)
    arrays = {k: np.asarray(v) for k, v in vars(tr).items() if v is not None and k != "metrics"}
    for k, v in tr.metrics.items():
        arrays[f"resim_{k}"] = np.asarray(v)
    arrays.update({k: np.asarray(v) for k, v in extra.items()})
    with atomic_file(path) as f:
        np.savez_compressed(f, **arrays)


def write_witnesses(cfg: FalsifyConfig, table: dict[str, np.ndarray], summary: dict[str, Any],
                    out: Path) -> None:  # fmt: skip
    """Re-simulate each method's worst plant: ``<method>.npz`` and ``<method>.png`` in `out`.

    Adds ``resim_objective`` (rho of the re-simulation) to each method's summary.
    """
    out.mkdir(parents=True, exist_ok=True)
    methods = list(summary["methods"])
    rows = []
    for m in methods:
        s = summary["methods"][m]
        sel = (table["method"] == m) & (table["trial"] == s["worst_trial"])
        sel &= table["index"] == s["worst_index"]
        rows.append(int(np.nonzero(sel)[0][0]))
    rows_a = np.asarray(rows)
    traj = resimulate(cfg, cfg.box, _u_of(table, cfg.box.names, rows_a))
    resim = spec_margin({k: np.asarray(v) for k, v in traj.metrics.items()}, cfg.spec)
    for i, (m, j) in enumerate(zip(methods, rows, strict=True)):
        extra = {f"search_{k}": table[k][j] for k in (*METRIC_NAMES, "objective")}
        extra.update({n: table[n][j] for n in cfg.box.names})
        extra.update({f"u.{n}": table[f"u.{n}"][j] for n in cfg.box.names})
        extra["resim_objective"] = resim[i]
        save_witness(out / f"{m}.npz", traj, i, extra)
        summary["methods"][m]["resim_objective"] = float(resim[i])
        params = ", ".join(f"{n} = {table[n][j]:.4g}" for n in cfg.box.names)
        title = f"{cfg.name}: worst plant of {m} (rho = {table['objective'][j]:.3g})\n{params}"
        scenario_figure(member(traj, i), title, out / f"{m}.png")


def best_so_far(table: dict[str, np.ndarray], method: str, grid: np.ndarray) -> np.ndarray:
    """(trials, len(grid)): the best rho found within each budget of `grid`, per trial."""
    sel = table["method"] == method
    out = []
    for t in np.unique(table["trial"][sel]):
        r = np.nonzero(sel & (table["trial"] == t))[0]
        r = r[np.argsort(table["index"][r], kind="stable")]
        best = np.minimum.accumulate(table["objective"][r])
        pos = np.searchsorted(table["sims"][r], grid + 1e-9, side="right") - 1
        out.append(np.where(pos >= 0, best[np.maximum(pos, 0)], np.nan))
    return np.asarray(out)


def best_value_figure(table: dict[str, np.ndarray], methods: list[str], budget: int,
                      path: Path) -> Path:  # fmt: skip
    """Median (and quartiles over trials) of the best rho found against simulations spent."""
    grid = np.unique(np.round(np.geomspace(1, budget, 200)))
    fig, ax = file_subplots(1, 1, figsize=(7, 4.5))
    for m in methods:
        b = best_so_far(table, m, grid)
        with np.errstate(all="ignore"):
            q = np.nanquantile(b, [0.25, 0.5, 0.75], axis=0)
        (line,) = ax.plot(grid, q[1], label=m)
        ax.fill_between(grid, q[0], q[2], color=line.get_color(), alpha=0.15)
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("simulation-equivalents")
    ax.set_ylabel("best spec margin rho found (< 0: violation)")
    ax.set_title("best value against simulations (median, quartiles over trials)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "-"
    return f"{v:.3g}{unit}"


def fields_note(box: Box, spec_names: list[str]) -> str:
    """Which fields and spec metrics gradients see."""
    grad = [n for n in box.names if n not in BLACK_BOX_FIELDS]
    bb = [n for n in box.names if n in BLACK_BOX_FIELDS]
    no_grad = [m for m in spec_names if m not in GRADIENT_METRICS]
    text = f"Gradient-searched fields: {', '.join(grad) or 'none'}. "
    text += f"Black-box only (kept at the screen's value by `gradient`): {', '.join(bb) or 'none'}."
    if no_grad:
        text += f" Spec metrics without a gradient (searched black-box): {', '.join(no_grad)}."
    return text


def write_report(cfg: FalsifyConfig, table: dict[str, np.ndarray], summary: dict[str, Any],
                 root: Path) -> Path:  # fmt: skip
    """``report.md`` and ``best_vs_simulations.png`` of a search."""
    methods = list(summary["methods"])
    best_value_figure(table, methods, cfg.search.budget, root / "best_vs_simulations.png")
    spec = ", ".join(f"{k} < {v:g}" for k, v in cfg.spec.bounds)
    lines = [
        f"# Worst-case search: {cfg.name}",
        "",
        f"Controller `{cfg.controller}` (gains: {cfg.gains_label}), horizon "
        f"{cfg.spec.horizon:g} s at dt = {cfg.sweep.dt:g} s, metrics from t = "
        f"{cfg.sweep.transient:g} s. Spec: not diverged and {spec}. Objective "
        f"`{cfg.spec.objective}` (rho > 0 meets the spec, rho < 0 violates it; a diverged plant "
        f"scores below -{cfg.spec.diverged_floor + 1:.3g}). Budget {cfg.search.budget} "
        f"simulation-equivalents per trial (a value-and-grad counts {cfg.search.grad_cost:g}), "
        f"{cfg.search.trials} trials per method.",
        "",
        "Box: "
        + ", ".join(
            f"{n} in [{lo:g}, {hi:g}]"
            for n, lo, hi in zip(cfg.box.names, cfg.box.low, cfg.box.high, strict=True)
        )
        + ".",  # fmt: skip
        "",
        fields_note(cfg.box, [k for k, _ in cfg.spec.bounds]),
        "",
        "| method | falsification rate | median sims to falsify | worst rho | median best rho "
        "[q25, q75] | simulations |",
        "|---|---|---|---|---|---|",
    ]
    for m in methods:
        s = summary["methods"][m]
        lines.append(
            f"| {m} | {100 * s['falsification_rate']:.0f}% | {_fmt(s['median_sims_to_falsify'])} "
            f"| {s['worst_value']:.3g} | {s['worst_value_q50']:.3g} [{s['worst_value_q25']:.3g}, "
            f"{s['worst_value_q75']:.3g}] | {s['n_simulations']:.0f} |"
        )
    lines += ["", "![best value against simulations](best_vs_simulations.png)", ""]
    lines += ["## Witnesses", ""]
    for m in methods:
        s = summary["methods"][m]
        params = ", ".join(f"{n} = {v:.4g}" for n, v in s["worst_params"].items())
        resim = s.get("resim_objective")
        lines.append(
            f"- **{m}** (trial {s['worst_trial']}, evaluation {s['worst_index']}): rho = "
            f"{s['worst_value']:.4g}{' (diverged)' if s['worst_diverged'] else ''}"
            f"{'' if resim is None else f', re-simulated {resim:.4g}'}; {params}"
            f"{f' ([panels](worst/{m}.png))' if resim is not None else ''}"
        )
    lines += [
        "",
        "Every evaluated plant is in `evaluations.parquet` with its unit-cube point, field "
        "values and noise key (key0, key1): `anfc_jax.falsify.resimulate` replays any of them.",
        "",
    ]
    path = root / "report.md"
    with atomic_file(path) as f:
        f.write("\n".join(lines).encode())
    return path
