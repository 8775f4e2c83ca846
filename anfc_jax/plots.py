"""Figures for one rollout: the counterparts of the paper's Figs 11-27 (matplotlib, PNG).

Each panel function draws on a given Axes from a single (unbatched) `Trajectory`;
`scenario_figure` puts them together in one PNG per scenario and controller. The panels of a
controller's own diagnostics read them from the `Trajectory` extras by name ("f_s_hat", "w",
"k_hat", "V_s_dot", "sKs": what the ANFC records) and say so on a controller that records none.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anfc_jax.sim import Trajectory


def _np(traj: Trajectory) -> dict[str, Any]:
    """The series as numpy arrays, the controller's (the `Trajectory` extras) beside the generic
    ones; a name the controller does not record reads None."""
    out: dict[str, Any] = {"f_s_hat": None, "w": None, "k_hat": None, "V_s_dot": None,
                           "sKs": None}  # fmt: skip
    out.update({k: np.asarray(v) for k, v in traj.extras.items()})
    out.update({
        k: (np.asarray(v) if v is not None and not isinstance(v, dict) else v)
        for k, v in vars(traj).items() if k != "extras"
    })  # fmt: skip
    return out


def _not_recorded(ax: Any, what: str) -> None:
    ax.set(title=f"no {what} recorded", xticks=[], yticks=[])


def member(traj: Trajectory, i: int) -> Trajectory:
    """The i-th rollout of a batched Trajectory, as numpy arrays."""
    fields = {}
    for k, v in vars(traj).items():
        if isinstance(v, dict):
            fields[k] = {kk: np.asarray(vv)[i] for kk, vv in v.items()}
        elif v is None or k == "t":
            fields[k] = None if v is None else np.asarray(v)
        else:
            fields[k] = np.asarray(v)[i]
    return Trajectory(**fields)


def plot_position(ax: Any, traj: Trajectory) -> None:
    """x1, x2 against their desired values (m), the Figs 11/13/15/16/18 position panels."""
    d = _np(traj)
    ax.plot(d["t"], d["x"][:, 0], label="x1")
    ax.plot(d["t"], d["x_des"][:, 0], "--", label="x1 desired")
    ax.plot(d["t"], d["x"][:, 1], label="x2")
    ax.plot(d["t"], d["x_des"][:, 1], "--", label="x2 desired")
    ax.set(xlabel="t (s)", ylabel="position (m)", title="position tracking")
    ax.legend(fontsize=7, loc="lower left")


def plot_path(ax: Any, traj: Trajectory) -> None:
    """The path in the x1-x2 plane against the desired circle."""
    d = _np(traj)
    ax.plot(d["x_des"][:, 0], d["x_des"][:, 1], "--", color="grey", label="desired")
    ax.plot(d["x"][:, 0], d["x"][:, 1], label="actual")
    ax.set(xlabel="x1 (m)", ylabel="x2 (m)", title="path in the plane", aspect="equal")
    ax.legend(fontsize=7)


def plot_position_error(ax: Any, traj: Trajectory) -> None:
    """Distance in the plane between the tip and its desired point (mm)."""
    d = _np(traj)
    err = np.hypot(d["x"][:, 0] - d["x_des"][:, 0], d["x"][:, 1] - d["x_des"][:, 1])
    ax.plot(d["t"], 1e3 * err)
    ax.set(xlabel="t (s)", ylabel="error (mm)", title="position error", yscale="log")


def plot_force(ax: Any, traj: Trajectory) -> None:
    """Normal force against the desired force (N); measured force in light grey."""
    d = _np(traj)
    ax.plot(d["t"], d["f_meas"], color="0.8", lw=0.5, label="measured")
    ax.plot(d["t"], d["f_e"], label="f_e")
    ax.plot(d["t"], d["f_des"], "--", label="f_d")
    ax.set(xlabel="t (s)", ylabel="force (N)", title="normal force")
    ax.legend(fontsize=7)


def plot_torques(ax: Any, traj: Trajectory) -> None:
    """Joint torques (N m), the Figs 12/14/20/22/24 counterparts."""
    d = _np(traj)
    for i in range(3):
        ax.plot(d["t"], d["tau"][:, i], label=f"tau{i + 1}")
    ax.set(xlabel="t (s)", ylabel="torque (N m)", title="joint torques")
    ax.legend(fontsize=7)


def plot_friction(ax: Any, traj: Trajectory) -> None:
    """Actual and estimated surface friction along x1, x2 (N), the Fig. 17 counterpart."""
    d = _np(traj)
    for i in range(2):
        ax.plot(d["t"], d["f_s"][:, i], label=f"f_s{i + 1} actual")
        if d["f_s_hat"] is not None:  # the controller's estimate, if it records one
            ax.plot(d["t"], d["f_s_hat"][:, i], "--", label=f"f_s{i + 1} estimated")
    ax.set(xlabel="t (s)", ylabel="friction (N)", title="surface friction")
    ax.legend(fontsize=7)


def plot_weights(ax: Any, traj: Trajectory, channel: int = 0) -> None:
    """Adaptive weights w_i of one subcontroller over time, the Fig. 26 counterpart."""
    d = _np(traj)
    if d["w"] is None:  # a controller without adaptive weights records none
        _not_recorded(ax, "adaptive weights")
        return
    ax.plot(d["t"], d["w"][:, channel, :], lw=0.8)
    ax.set(xlabel="t (s)", ylabel="weight (N)", title=f"weights w{channel + 1} (9 rules)")


def plot_stiffness(ax: Any, traj: Trajectory) -> None:
    """Estimated against true surface stiffness (N/m)."""
    d = _np(traj)
    if d["k_hat"] is not None:  # the controller's estimate, if it records one
        ax.plot(d["t"], d["k_hat"], label="k_hat")
    ax.plot(d["t"], d["stiffness"], "--", label="k_e")
    ax.set(xlabel="t (s)", ylabel="stiffness (N/m)", title="stiffness estimate (eq. 10)")
    ax.legend(fontsize=7)


def plot_lyapunov(ax: Any, traj: Trajectory) -> None:
    """dV_s/dt with V_s = 1/2 s^T M_x s, and -s^T K s (W), the Fig. 27 counterpart."""
    d = _np(traj)
    if d["V_s_dot"] is None:  # the controller records no sliding vector "s"
        _not_recorded(ax, "sliding vector")
        return
    ax.plot(d["t"], d["V_s_dot"], lw=0.6, label="dV_s/dt")
    if d["sKs"] is not None:  # recorded by the controller (the ANFC's sliding gain K)
        ax.plot(d["t"], d["sKs"], lw=0.6, label="-s^T K s")
    ax.set(xlabel="t (s)", ylabel="W", title="Lyapunov terms")
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.legend(fontsize=7)


PANELS = (
    plot_position,
    plot_path,
    plot_position_error,
    plot_force,
    plot_torques,
    plot_friction,
    plot_weights,
    plot_stiffness,
    plot_lyapunov,
)


def file_subplots(*args: Any, figsize: tuple[float, float], **kw: Any) -> tuple[Any, Any]:
    """(figure, axes) like `plt.subplots`, for a figure that is only saved to a file: a bare
    `matplotlib.figure.Figure`, outside pyplot, so no backend is switched (an inline notebook
    keeps its backend) and nothing needs closing."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


def scenario_figure(traj: Trajectory, title: str, path: str | Path) -> Path:
    """All panels for one rollout in one 3x3 PNG at `path`."""
    fig, axes = file_subplots(3, 3, figsize=(15, 11))
    for ax, panel in zip(axes.flat, PANELS, strict=True):
        panel(ax, traj)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    return path


def comparison_figure(trajs: dict[str, Trajectory], case: str, path: str | Path) -> Path:
    """Position and force error over time of several controllers on one case."""
    fig, (a1, a2) = file_subplots(1, 2, figsize=(12, 4))
    for label, traj in trajs.items():
        d = _np(traj)
        err = np.hypot(d["x"][:, 0] - d["x_des"][:, 0], d["x"][:, 1] - d["x_des"][:, 1])
        a1.plot(d["t"], 1e3 * err, label=label, lw=0.8)
        a2.plot(d["t"], d["f_e"] - d["f_des"], label=label, lw=0.8)
    a1.set(xlabel="t (s)", ylabel="position error (mm)", yscale="log", title=f"{case}: position")
    a2.set(xlabel="t (s)", ylabel="f_e - f_d (N)", yscale="symlog", title=f"{case}: force")
    a1.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    return path
