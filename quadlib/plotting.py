"""Thesis-numbered figures from simulation results, in one style, saved reproducibly.

Computing and plotting are separate: every function here takes a :class:`quadlib.sim.Result` (or arrays)
and returns a Matplotlib figure; :func:`save_figure` writes it as ``figures/fig_4_6.png`` etc. with the PNG
metadata stripped so that reruns are byte-identical.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from quadlib.model import INPUT_NAMES, INPUT_UNITS, STATE_NAMES, STATE_UNITS, State

STYLE = {
    "figure.dpi": 100,
    "savefig.dpi": 110,
    "font.size": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.3,
    "legend.fontsize": 8,
    "legend.frameon": False,
    "svg.hashsalt": "quadlib",
}
AXIS_LABELS = {"x": "x [m]", "y": "y [m]", "z": "z [m]", "psi": r"$\psi$ [rad]"}
OUTPUT_AXES = (("x", State.X), ("y", State.Y), ("z", State.Z), ("psi", State.PSI))


def use_style() -> None:
    """Apply the project's Matplotlib style (call once per notebook)."""
    plt.rcParams.update(STYLE)


def figure_name(number: str) -> str:
    """File name of a thesis figure: ``'4.6' -> 'fig_4_6.png'``."""
    return "fig_" + number.replace(".", "_") + ".png"


def save_figure(fig, number: str, figures_dir: str | Path) -> Path:
    """Save ``fig`` as ``figures_dir/fig_<number>.png`` with no metadata (byte-identical reruns)."""
    path = Path(figures_dir) / figure_name(number)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, format="png", metadata={"Software": None}, bbox_inches="tight")
    tmp.replace(path)
    return path


def _feedback_label(result) -> str:
    return "estimate" if result.x_hat is not None else None


def plot_tracking(result, title: str):
    """Outputs x, y, z, psi against their references (Figures 4.6, 4.10, 4.15, 4.19)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
    for ax, (name, idx) in zip(axes, OUTPUT_AXES):
        ax.plot(result.t, result.x_ref[:, idx], "k--", label="reference")
        ax.plot(result.t, result.x[:, idx], label="true")
        if result.x_hat is not None:
            ax.plot(result.t, result.x_hat[:, idx], alpha=0.7, lw=0.9, label="EKF estimate")
        ax.set_ylabel(AXIS_LABELS[name])
    axes[0].legend(loc="best", ncol=3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def plot_tracking_errors(result, title: str):
    """Tracking errors e = ref - true for x, y, z, psi (Figures 4.7, 4.11, 4.16, 4.20)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
    for ax, (name, idx) in zip(axes, OUTPUT_AXES):
        ax.plot(result.t, result.x_ref[:, idx] - result.x[:, idx])
        ax.set_ylabel("e_" + AXIS_LABELS[name])
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def plot_states(result, title: str):
    """All twelve states (Figures 4.8, 4.12, 4.17, 4.21)."""
    fig, axes = plt.subplots(4, 3, figsize=(10, 8), sharex=True)
    for i, ax in enumerate(axes.ravel()):  # rows: positions, velocities, angles, body rates
        ax.plot(result.t, result.x[:, i], label="true")
        if result.x_hat is not None:
            ax.plot(result.t, result.x_hat[:, i], alpha=0.7, lw=0.9, label="EKF estimate")
        ax.plot(result.t, result.x_ref[:, i], "k--", lw=0.8, label="reference")
        ax.set_ylabel(f"{STATE_NAMES[i]} [{STATE_UNITS[i]}]")
    axes[0, 0].legend(loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_inputs(result, title: str, limits=None):
    """Inputs T, M_phi, M_theta, M_psi with their saturations (Figures 4.9, 4.18)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
    t = result.t[:-1]
    for i, ax in enumerate(axes):
        ax.step(t, result.u[:, i], where="post")
        if limits is not None:
            for bound in (limits.u_min[i], limits.u_max[i]):
                ax.axhline(bound, color="r", ls=":", lw=0.8)
        ax.set_ylabel(f"{INPUT_NAMES[i]} [{INPUT_UNITS[i]}]")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def plot_3d(result, title: str):
    """Trajectory in 3D space against the reference (Figures 4.13, 4.22)."""
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*result.x_ref[:, :3].T, "k--", label="reference")
    ax.plot(*result.x[:, :3].T, label="true")
    if result.x_hat is not None:
        ax.plot(*result.x_hat[:, :3].T, alpha=0.6, lw=0.8, label="EKF estimate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left")
    fig.suptitle(title)
    return fig


def plot_xy(result, title: str):
    """Trajectory in the x-y plane (Figures 4.14, 4.23)."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(result.x_ref[:, State.X], result.x_ref[:, State.Y], "k--", label="reference")
    ax.plot(result.x[:, State.X], result.x[:, State.Y], label="true")
    if result.x_hat is not None:
        ax.plot(result.x_hat[:, State.X], result.x_hat[:, State.Y], alpha=0.6, lw=0.8, label="EKF estimate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    fig.suptitle(title)
    return fig


def plot_estimation_errors(result, title: str, states=(State.X, State.Y, State.Z, State.PHI, State.THETA, State.PSI,
                                                      State.XDOT, State.YDOT, State.ZDOT)):
    """Estimation error x_hat - x with the filter's +-3 sigma band from P."""
    n = len(states)
    fig, axes = plt.subplots((n + 2) // 3, 3, figsize=(10, 2.2 * ((n + 2) // 3)), sharex=True)
    for ax, idx in zip(axes.ravel(), states):
        err = result.x_hat[:, idx] - result.x[:, idx]
        band = 3.0 * np.sqrt(result.P_diag[:, idx])
        ax.fill_between(result.t, -band, band, color="C1", alpha=0.25, label=r"$\pm 3\sigma$")
        ax.plot(result.t, err, lw=0.8, label="error")
        ax.set_ylabel(f"{STATE_NAMES[idx]} [{STATE_UNITS[idx]}]")
    axes.ravel()[0].legend(loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_ga_history(best_per_generation, title: str = "GA: best J_G per generation"):
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    ax.plot(np.arange(1, len(best_per_generation) + 1), best_per_generation, "o-")
    ax.set_xlabel("generation")
    ax.set_ylabel(r"best $J_G$")
    ax.set_title(title)
    return fig
