"""Thesis-numbered figures from simulation results, in one style, saved reproducibly.

Computing and plotting are separate: every function here takes a
:class:`quadlib.simulation.closed_loop.Result` (or arrays)
and returns a Matplotlib figure; :func:`save_figure` writes it as ``figures/fig_4_6.png`` etc. with the PNG
metadata stripped so that reruns are byte-identical.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from quadlib.core.io import atomic_write
from quadlib.vehicle.model import INPUT_NAMES, INPUT_UNITS, STATE_NAMES, STATE_UNITS, State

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
    return atomic_write(Path(figures_dir) / figure_name(number),
                        lambda fh: fig.savefig(fh, format="png", metadata={"Software": None}, bbox_inches="tight"))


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


# --- chapter 5: formations ------------------------------------------------------------------------------

def plot_formation_errors(fr, follower: int, title: str):
    """Formation errors e_x, e_y, e_psi of one follower, (5.14)-(5.16) (Figure 5.4)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 5.5), sharex=True)
    labels = (r"$e_x$ [m]", r"$e_y$ [m]", r"$e_\psi$ [rad]")
    for k, (ax, label) in enumerate(zip(axes, labels)):
        ax.plot(fr.t, fr.formation_error[:, follower - 1, k], label="true")
        if fr.formation_error_est is not None:
            ax.plot(fr.t, fr.formation_error_est[:, follower - 1, k], lw=0.8, alpha=0.7, label="from estimates")
        ax.set_ylabel(label)
    axes[0].legend(loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def plot_velocity_tracking(fr, follower: int, title: str):
    """Follower velocities against the formation controller's references (Figures 5.9, 5.19)."""
    from quadlib.vehicle.model import euler_rates
    i = follower
    x, x_ref = fr.x[:, i], fr.x_ref[:, i]
    fig, axes = plt.subplots(3, 1, figsize=(7, 5.5), sharex=True)
    series = ((x[:, State.XDOT], x_ref[:, State.XDOT], r"$\dot x$ [m/s]"),
              (x[:, State.YDOT], x_ref[:, State.YDOT], r"$\dot y$ [m/s]"),
              (euler_rates(x)[:, 2], fr.v_ref[:, i - 1, 2], r"$\dot\psi$ [rad/s]"))
    for ax, (y, y_ref, label) in zip(axes, series):
        ax.plot(fr.t, y_ref, "k--", label="reference")
        ax.plot(fr.t, y, label="true")
        ax.set_ylabel(label)
    axes[0].legend(loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def _agent_style(k: int, names):
    return {"color": f"C{k}", "label": names[k]}


def plot_formation_3d(fr, title: str, snapshots: int = 6):
    """Trajectories of all agents in 3D with the V shape drawn at a few instants (Figures 5.13, 5.25)."""
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    names = fr.agent_names
    for k in range(fr.n_agents):
        ax.plot(*fr.x[:, k, :3].T, **_agent_style(k, names))
    for idx in np.linspace(0, len(fr.t) - 1, snapshots).astype(int):
        for f in range(1, fr.n_agents):
            seg = fr.x[idx, [0, f], :3]
            ax.plot(*seg.T, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left")
    fig.suptitle(title)
    return fig


def plot_formation_plane(fr, title: str, plane: str = "yz", snapshots: int = 6):
    """All agents projected on a plane ('yz' for Figures 5.14, 5.26; 'xy' for the V shape from above)."""
    axes_idx = {"xy": (State.X, State.Y), "yz": (State.Y, State.Z), "xz": (State.X, State.Z)}
    if plane not in axes_idx:
        raise ValueError(f"plane must be one of {sorted(axes_idx)}, got {plane!r}")
    a, b = axes_idx[plane]
    fig, ax = plt.subplots(figsize=(6, 5))
    names = fr.agent_names
    for k in range(fr.n_agents):
        ax.plot(fr.x[:, k, a], fr.x[:, k, b], **_agent_style(k, names))
    for idx in np.linspace(0, len(fr.t) - 1, snapshots).astype(int):
        for f in range(1, fr.n_agents):
            ax.plot(fr.x[idx, [0, f], a], fr.x[idx, [0, f], b], color="0.5", lw=0.8, ls=":")
        ax.plot(fr.x[idx, :, a], fr.x[idx, :, b], "k.", ms=4)
    ax.set_xlabel(f"{STATE_NAMES[a]} [m]")
    ax.set_ylabel(f"{STATE_NAMES[b]} [m]")
    ax.legend(loc="best")
    fig.suptitle(title)
    return fig


def plot_leader_velocity_predictions(fr, state: int, title: str, instants=(0.0, 2.0, 5.0, 10.0, 20.0)):
    """The leader's NMPC-predicted velocity over the horizon at a few instants, against what it flew
    (Figures 5.23, 5.24)."""
    if fr.predictions is None:
        raise ValueError("this formation run kept no NMPC predictions")
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(fr.t, fr.x[:, 0, state], "k", lw=1.6, label="leader (flown)")
    dt = fr.meta["dt"]
    for j, t0 in enumerate(instants):
        k = int(round(t0 / dt))
        if k >= fr.predictions.shape[0]:
            continue
        pred = fr.predictions[k, 0, :, state]
        valid = np.isfinite(pred)
        ax.plot(fr.t[k] + dt * np.arange(pred.size)[valid], pred[valid], ls="--", color=f"C{j}",
                label=f"predicted at t = {fr.t[k]:g} s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{STATE_NAMES[state]} [{STATE_UNITS[state]}]")
    ax.legend(loc="best", fontsize=7)
    fig.suptitle(title)
    return fig


def formation_animation(fr, frames: int = 80, interval_ms: int = 80):
    """An HTML5/JS animation (``matplotlib.animation`` -> ``to_jshtml``) of the formation seen from above."""
    from matplotlib import animation
    fig, ax = plt.subplots(figsize=(5.5, 5))
    xy = fr.x[:, :, [State.X, State.Y]]
    pad = 0.5
    ax.set_xlim(xy[..., 0].min() - pad, xy[..., 0].max() + pad)
    ax.set_ylim(xy[..., 1].min() - pad, xy[..., 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    names = fr.agent_names
    trails = [ax.plot([], [], color=f"C{k}", lw=0.8, alpha=0.6)[0] for k in range(fr.n_agents)]
    dots = [ax.plot([], [], "o", color=f"C{k}", label=names[k])[0] for k in range(fr.n_agents)]
    links = [ax.plot([], [], color="0.4", lw=1.0)[0] for _ in range(fr.n_agents - 1)]
    stamp = ax.text(0.02, 0.95, "", transform=ax.transAxes)
    ax.legend(loc="upper right")
    idx = np.linspace(0, len(fr.t) - 1, frames).astype(int)

    def draw(n):
        k = idx[n]
        for a in range(fr.n_agents):
            trails[a].set_data(xy[:k + 1, a, 0], xy[:k + 1, a, 1])
            dots[a].set_data([xy[k, a, 0]], [xy[k, a, 1]])
        for f in range(1, fr.n_agents):
            links[f - 1].set_data(xy[k, [0, f], 0], xy[k, [0, f], 1])
        stamp.set_text(f"t = {fr.t[k]:.1f} s")
        return trails + dots + links + [stamp]

    anim = animation.FuncAnimation(fig, draw, frames=len(idx), interval=interval_ms, blit=True)
    html = anim.to_jshtml()
    plt.close(fig)
    return html


# --- faults ------------------------------------------------------------------------------------------------

def mark_faults(target, t, flags, label: str | None = "fault", color: str = "C3", alpha: float = 0.15) -> list:
    """Shade the intervals where ``flags`` is set on an existing figure.

    ``target`` : a Matplotlib ``Axes``, an array/list of them, or a ``Figure`` (all its 2-D axes; 3-D axes are
    skipped).  ``t`` : (K+1,) sample times [s]; ``flags`` : (K+1,) booleans on that grid (e.g.
    ``result.fault_flags['gps_dropout']``, or a column of a formation result's flags), a flag at t_k shading
    [t_k, t_{k+1}) (:func:`quadlib.simulation.faults.fault_intervals`).  ``label`` goes on the first span of each axes
    (for its legend).  Returns the created patches (empty if no flag is set).
    """
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from quadlib.simulation.faults import fault_intervals

    if isinstance(target, Figure):
        axes = [ax for ax in target.axes if ax.name != "3d"]
    elif isinstance(target, Axes):
        axes = [target]
    else:
        axes = list(np.ravel(target))
        if not all(isinstance(ax, Axes) for ax in axes):
            raise ValueError(f"target must be an Axes, a sequence of Axes or a Figure, got {type(target).__name__}")
    intervals = fault_intervals(t, flags)
    patches = []
    for ax in axes:
        for n, (a, b) in enumerate(intervals):
            patches.append(ax.axvspan(a, b, color=color, alpha=alpha, lw=0, label=label if n == 0 else None))
    return patches
