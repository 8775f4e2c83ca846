"""The paper's simulation study (sec. 6) from one call: six cases, ANFC against computed torque.

`run_paper_study` simulates the six cases with the paper's three controllers (ANFC with the
working preset or user gains, ANFC with the printed gains, computed torque) and, by default,
the four rivals of `anfc_jax.controllers` (computed torque with integral action, PD/PI force,
impedance, Slotine-Li), one compiled batch per controller,
writes the metrics table (CSV and JSON) and the figures, and returns the table rows.
`register` adds the `anfc paper` subcommand.

A controller label is "anfc_paper" (the ANFC with the gains the paper prints) or anything
`anfc compare` takes (`anfc_jax.compare.entries.parse_entry`): a registered name, an installed
entry point's name or a "package.module:ATTRIBUTE" import string, each alone (its default
preset, or the `--gains` file for the kind that file names) or as NAME:PRESET or
NAME:GAINS_FILE. The label names the controller in the table and, made safe for a file name
(`anfc_jax.compare.run.file_label`), in the figures' names.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from anfc_jax import run_dir
from anfc_jax.compare.entries import parse_entry
from anfc_jax.controllers import ControllerKind, registry
from anfc_jax.gains_io import load_gains
from anfc_jax.jsonio import dump_json
from anfc_jax.metrics import METRIC_NAMES
from anfc_jax.plant import INTEGRATORS
from anfc_jax.plots import comparison_figure, member, scenario_figure
from anfc_jax.scenario import PAPER_CASES, paper_scenario, stack_scenarios
from anfc_jax.sim import Trajectory, simulate_batch

# the paper's three, then the four rivals (each its default preset): every comparison
# figure shows them all
DEFAULT_CONTROLLERS = ("anfc", "anfc_paper", "ctm", "ctm_i", "pid_force", "impedance", "slotine_li")
# labels of the study's own, and the entries they stand for
ALIASES = {"anfc_paper": "anfc:paper"}


def controller_labels() -> tuple[str, ...]:
    """The labels of the registered controllers `anfc paper --controllers` accepts: each
    registered name, "anfc_paper" (the printed ANFC gains) and "KIND:PRESET" for every other
    preset of a kind (e.g. "pid_force:tuned"). Entry points, import strings and gains files
    are accepted too (module docstring)."""
    labels: list[str] = []
    for name in registry.names():
        kind = registry.get(name)
        labels.append(name)
        if name == "anfc":
            labels += list(ALIASES)
        labels += [f"{name}:{p}" for p in list(kind.presets)[1:]
                   if f"{name}:{p}" not in ALIASES.values()]  # fmt: skip
    return tuple(labels)


def resolve_controllers(controllers: tuple[str, ...], gains: Any = None
                        ) -> dict[str, tuple[ControllerKind, Any]]:  # fmt: skip
    """{label: (kind, gains)} of the labels asked for (module docstring); `gains` replaces the
    default preset of the labels that name its kind alone. ValueError listing the allowed
    labels for an unknown one, `anfc_jax.controllers.errors.ControllerError` for a plug-in
    that fails."""
    allowed = (
        f"{', '.join(controller_labels())}, an installed entry point or "
        "package.module:ATTRIBUTE (each also as NAME:PRESET or NAME:GAINS_FILE)"
    )
    table: dict[str, tuple[ControllerKind, Any]] = {}
    for label in controllers:
        entry = parse_entry(ALIASES.get(label, label), allowed=allowed)
        bare = label not in ALIASES and entry.label == entry.controller
        if bare and gains is not None and type(gains) is entry.kind.gains_cls:
            table[label] = (entry.kind, gains)
        else:
            table[label] = (entry.kind, entry.gains())
    return table


def run_paper_study(
    out_dir: str | Path | None,
    *,
    gains: Any = None,
    cases: tuple[str, ...] = PAPER_CASES,
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS,
    dt: float = 1e-3,
    duration: float = 10.0,
    transient: float | None = None,
    integrator: str = "semi_implicit_euler",
    dtype: str = "float32",
    seed: int = 0,
    figures: bool = True,
    verbose: bool = True,
    overwrite: bool = False,
) -> tuple[list[dict[str, Any]], dict[str, Trajectory]]:
    """Run the study; returns (metrics rows, {controller label: batched Trajectory}).

    `out_dir` must be new, empty or hold a paper study, which is refused unless `overwrite`
    (then deleted first); see `anfc_jax.run_dir.claim`.
    """
    for c in cases:
        paper_scenario(c)  # validates the name
    table = resolve_controllers(controllers, gains)
    out = None if out_dir is None else Path(out_dir)
    if out is not None:  # before the simulations: a directory that cannot be made fails fast
        run_dir.claim(out, "paper", overwrite=overwrite)
    batch = stack_scenarios([paper_scenario(c) for c in cases])
    key = jax.random.PRNGKey(seed)
    rows: list[dict[str, Any]] = []
    trajs: dict[str, Trajectory] = {}
    for label in controllers:
        kind, g = table[label]
        t0 = time.perf_counter()
        traj = simulate_batch(
            batch,
            kind,
            gains=g,
            dt=dt,
            duration=duration,
            key=key,
            integrator=integrator,
            dtype=dtype,
            transient=transient,
        )
        jax.block_until_ready(traj.x)
        wall = time.perf_counter() - t0
        trajs[label] = traj
        m = {k: np.asarray(v) for k, v in traj.metrics.items()}
        for i, case in enumerate(cases):
            row: dict[str, Any] = {"case": case, "controller": label}
            for name in METRIC_NAMES:
                v = m[name][i]
                row[name] = bool(v) if name == "diverged" else float(v)
            rows.append(row)
        if verbose:
            print(f"  {label}: {len(cases)} cases in {wall:.1f} s (compile included)", flush=True)
    if out is not None:
        write_table(rows, out)
        if figures:
            write_figures(trajs, cases, out)
    return rows, trajs


def write_table(rows: list[dict[str, Any]], out: Path) -> None:
    """metrics.csv and metrics.json in `out`."""
    with open(out / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    dump_json(out / "metrics.json", rows)  # a diverged run's NaN / inf metrics: null


def write_figures(trajs: dict[str, Trajectory], cases: tuple[str, ...], out: Path) -> None:
    """One 3x3 PNG per case and controller (named CASE_LABEL.png, the label made safe for a
    file name), and one comparison PNG per case."""
    # loaded here: the compare package is loaded by `anfc compare`, not by `anfc paper`'s import
    from anfc_jax.compare.run import file_label

    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    for i, case in enumerate(cases):
        members = {label: member(tr, i) for label, tr in trajs.items()}
        for label, tr in members.items():
            name = f"{case}_{file_label(label)}.png"
            scenario_figure(tr, f"{case} - {label}", fig_dir / name)
        comparison_figure(members, case, fig_dir / f"{case}_comparison.png")


def format_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of the headline metrics (mm, N)."""
    head = (
        "| case | controller | RMS pos (mm) | max pos (mm) | RMS force (N) | max force (N) "
        "| contact loss | peak torque (N m) | diverged (t) |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        div = f"yes ({r['divergence_time']:.2f} s)" if r["diverged"] else "no"
        lines.append(
            f"| {r['case']} | {r['controller']} | {1e3 * r['rms_position_error']:.2f} "
            f"| {1e3 * r['max_position_error']:.2f} | {r['rms_force_error']:.3f} "
            f"| {r['max_force_error']:.2f} | {r['contact_loss_fraction']:.3f} "
            f"| {r['peak_torque']:.1f} | {div} |"
        )
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    gains = load_gains(args.gains) if args.gains else None
    args.controllers = [c for item in args.controllers for c in item.split(",") if c]
    resolve_controllers(tuple(args.controllers), gains)  # a bad label fails before any output
    run_dir.check(args.out, "paper", overwrite=args.overwrite)  # and a taken --out
    print(
        f"anfc paper: {len(args.cases)} cases x {len(args.controllers)} controllers -> {args.out}"
    )
    rows, _ = run_paper_study(
        args.out,
        gains=gains,
        cases=tuple(args.cases),
        controllers=tuple(args.controllers),
        dt=args.dt,
        duration=args.duration,
        transient=args.transient,
        integrator=args.integrator,
        dtype=args.dtype,
        seed=args.seed,
        figures=not args.no_figures,
        overwrite=args.overwrite,
    )
    print(format_table(rows))
    print(f"wrote {args.out}/metrics.csv, metrics.json" + ("" if args.no_figures else ", figures/"))
    return 0


def register(sub: Any) -> None:
    """Add the `paper` subcommand."""
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's study: six cases, ANFC vs computed torque, with figures",
        description=(
            "Simulate the paper's six cases (nominal, +100%% stiffness, mass, joint friction, "
            "surface friction at t = 5 s, and 10%% sensor noise) with ANFC (working preset or "
            "--gains), ANFC with the printed gains, computed torque, and the four rival "
            "controllers (ctm_i, pid_force, impedance, slotine_li; see --controllers). Writes "
            "metrics.csv, metrics.json and figures/ (one 3x3 panel per case and controller, one "
            "comparison per case with every controller) to --out and prints the table."
        ),
    )
    p.add_argument("--out", type=Path, default=Path("anfc-paper"), help="output directory")
    p.add_argument(
        "--gains",
        type=Path,
        default=None,
        help="gains file (JSON/TOML, e.g. from `anfc tune`) replacing the default preset of the "
        "controller it names (controller = 'anfc': the working ANFC preset)",
    )
    p.add_argument(
        "--cases",
        nargs="+",
        default=list(PAPER_CASES),
        choices=PAPER_CASES,
        metavar="CASE",
        help=f"subset of cases (default all: {', '.join(PAPER_CASES)})",
    )
    p.add_argument(
        "--controllers",
        nargs="+",
        default=list(DEFAULT_CONTROLLERS),
        metavar="CTRL",
        help="controllers to compare, space- or comma-separated: anfc (working preset or "
        "--gains), anfc_paper (printed gains), ctm, any other registered kind (its default "
        "preset) or KIND:PRESET (e.g. ctm_i:tuned), an installed entry point's name or "
        "package.module:ATTRIBUTE, each also as NAME:PRESET or NAME:GAINS_FILE. Default: "
        + ",".join(DEFAULT_CONTROLLERS)
        + "; all: "
        + ",".join(controller_labels()),
    )
    p.add_argument("--dt", type=float, default=1e-3, help="time step in s (default 1e-3)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time in s (default 10)")
    p.add_argument(
        "--transient",
        type=float,
        default=None,
        help="metrics are computed over t >= transient, in s (default min(2, duration / 5))",
    )
    p.add_argument(
        "--integrator",
        choices=INTEGRATORS,
        default="semi_implicit_euler",
        help="plant integrator (default semi_implicit_euler)",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default="float32",
        help="float32 (default, fast) or float64 (turns on 64-bit JAX)",
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the sensor noise")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run_dir.add_overwrite_argument(p)
    p.set_defaults(run=_run)
