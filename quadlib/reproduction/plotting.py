"""Thesis-numbered figures from simulation results, in one style.

Computing and plotting are separate: every ``plot_*`` function takes a
:class:`quadlib.simulation.closed_loop.Result` or :class:`quadlib.simulation.formation.FormationResult` and
returns a Matplotlib figure without a title (the caption lives in the notebook's markdown);
:func:`show_and_save` writes it under ``figures/`` (PNG + PDF, byte-identical reruns), displays it inline
and closes it.  The ``draw_*`` functions fill given axes, so a composite figure (e.g. the interactive
explorers of :mod:`quadlib.reproduction.interactive`) draws exactly what the thesis figures draw.

How traces are drawn: the true state on top, the EKF estimate thinner below it, a smooth reference dashed
over both; a noisy reference (built from EKF estimates, e.g. the followers' in chapter 5) thin and light
behind everything, so that it cannot hide the traces (:func:`quadlib.reproduction.figure_output.is_noisy`).
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from quadlib.reproduction.figure_output import (  # noqa: F401 (re-exported: the notebooks' one import)
    TIME_LABEL, FigureFiles, figure_name, input_label, is_noisy, save_figure, show, show_and_save, state_label,
    use_style)
from quadlib.vehicle.model import INPUT_UNITS, STATE_UNITS, State

OUTPUT_STATES = (State.X, State.Y, State.Z, State.PSI)
TRUE_STYLE = {"color": "C0", "lw": 1.2, "zorder": 3, "label": "true"}
ESTIMATE_STYLE = {"color": "C1", "lw": 0.7, "alpha": 0.85, "zorder": 2, "label": "EKF estimate"}
REFERENCE_STYLE = {"color": "k", "ls": (0, (4, 3)), "lw": 0.9, "zorder": 4, "label": "reference"}
NOISY_REFERENCE_STYLE = {"color": "0.62", "lw": 0.5, "zorder": 1, "label": "reference (noisy: from estimates)"}
SATURATION_STYLE = {"color": "C3", "ls": (0, (1, 1.5)), "lw": 1.0, "zorder": 1, "label": "saturation"}
LINK_STYLE = {"color": "0.2", "lw": 0.9, "ls": (0, (3, 1.5)), "zorder": 3}


def figure_legend(fig, ncols: int | None = None) -> None:
    """One legend above the axes with every labelled artist of the figure, each label once (replaces a
    legend made before, so artists added later, e.g. by :func:`mark_faults`, join it)."""
    for old in list(fig.legends):
        old.remove()
    handles, labels = [], []
    for ax in fig.axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    if handles:  # above the axes, or below them when the figure has a title (constrained layout stacks neither)
        where = "outside lower center" if fig.get_suptitle() else "outside upper center"
        fig.legend(handles, labels, loc=where, ncols=ncols or min(len(labels), 4))


def _finish(fig, title: str | None, ncols: int | None = None):
    """The optional title (thesis figures have none: their caption is in the notebook) and the legend."""
    if title:
        fig.suptitle(title)
    figure_legend(fig, ncols)
    return fig


def _trace(ax, t, true, reference=None, estimate=None, noisy_reference: bool = False) -> None:
    """One panel: reference (smooth: dashed on top; noisy: light, behind), estimate, truth."""
    if reference is not None:
        ax.plot(t, reference, **(NOISY_REFERENCE_STYLE if noisy_reference else REFERENCE_STYLE))
    if estimate is not None:
        ax.plot(t, estimate, **ESTIMATE_STYLE)
    ax.plot(t, true, **TRUE_STYLE)


def _noisy(reference, columns) -> bool:
    return any(is_noisy(reference[:, c]) for c in columns)


def _estimate(result, idx):
    return None if result.x_hat is None else result.x_hat[:, idx]


def draw_tracking(axes, result) -> None:
    """Outputs x, y, z, psi against their references on four axes."""
    noisy = _noisy(result.x_ref, OUTPUT_STATES)
    for ax, idx in zip(axes, OUTPUT_STATES):
        _trace(ax, result.t, result.x[:, idx], result.x_ref[:, idx], _estimate(result, idx), noisy)
        ax.set_ylabel(state_label(idx))
    axes[-1].set_xlabel(TIME_LABEL)


def plot_tracking(result, title: str | None = None):
    """Outputs x, y, z, psi against their references (Figures 4.6, 4.10, 4.15, 4.19, 5.5, 5.7, 5.15, 5.17)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True, layout="constrained")
    draw_tracking(axes, result)
    return _finish(fig, title)


def plot_tracking_errors(result, title: str | None = None):
    """Tracking errors e = reference - true for x, y, z, psi (Figures 4.7, 4.11, 4.16, 4.20, 5.6, ...)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True, layout="constrained")
    for ax, idx in zip(axes, OUTPUT_STATES):
        ax.plot(result.t, result.x_ref[:, idx] - result.x[:, idx], color="C0", lw=0.9)
        ax.axhline(0.0, color="0.3", lw=0.6, zorder=1)
        ax.set_ylabel(state_label(idx, "e_{{{}}}"))
    axes[-1].set_xlabel(TIME_LABEL)
    return _finish(fig, title)


def plot_states(result, title: str | None = None):
    """All twelve states, rows: positions, velocities, angles, body rates (Figures 4.8, 4.12, 4.17, 4.21,
    5.10, 5.20)."""
    fig, axes = plt.subplots(4, 3, figsize=(10, 8), sharex=True, layout="constrained")
    noisy = _noisy(result.x_ref, range(12))
    for i, ax in enumerate(axes.ravel()):
        _trace(ax, result.t, result.x[:, i], result.x_ref[:, i], _estimate(result, i), noisy)
        ax.set_ylabel(state_label(i))
    for ax in axes[-1]:
        ax.set_xlabel(TIME_LABEL)
    return _finish(fig, title)


def _off_scale_note(ax, text: str) -> None:
    """A small note just above the top right corner of an axes, about a line outside its view."""
    ax.text(1.0, 1.01, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=7, color="0.25")


def _saturation(ax, values, bounds, unit: str) -> None:
    """Saturation lines where they are near the data (within half its range), else a note above the axes;
    the view always shows the data itself."""
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    span = max(hi - lo, 1e-3 * max(abs(lo), abs(hi)), 1e-9)
    view_lo, view_hi = lo - 0.08 * span, hi + 0.08 * span
    off_scale = []
    for bound in bounds:
        if lo - 0.5 * span <= bound <= hi + 0.5 * span:
            ax.axhline(bound, **SATURATION_STYLE)
            view_lo, view_hi = min(view_lo, bound - 0.05 * span), max(view_hi, bound + 0.05 * span)
        else:
            off_scale.append(f"{bound:g}")
    ax.set_ylim(view_lo, view_hi)
    if off_scale:
        _off_scale_note(ax, f"saturation at {' and '.join(off_scale)} {unit}: off scale")


def draw_inputs(axes, result, limits=None) -> None:
    """Inputs T, M_phi, M_theta, M_psi on four axes, scaled to the data, with the saturations of ``limits``."""
    t = result.t[:-1]
    for i, ax in enumerate(axes):
        ax.step(t, result.u[:, i], where="post", color="C0", lw=1.0, label="input", zorder=3)
        if limits is not None:
            _saturation(ax, result.u[:, i], (limits.u_min[i], limits.u_max[i]), INPUT_UNITS[i])
        ax.set_ylabel(input_label(i))
    axes[-1].set_xlabel(TIME_LABEL)


def plot_inputs(result, title: str | None = None, limits=None):
    """Inputs T, M_phi, M_theta, M_psi with their saturations (Figures 4.9, 4.18)."""
    fig, axes = plt.subplots(4, 1, figsize=(7, 7), sharex=True, layout="constrained")
    draw_inputs(axes, result, limits)
    return _finish(fig, title)


def _tidy_3d(ax) -> None:
    """Few ticks on each 3D axis (no overlapping labels) and the axis labels clear of them."""
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
    ax.tick_params(axis="both", labelsize=7, pad=1)
    ax.set_xlabel(state_label(State.X), labelpad=2)
    ax.set_ylabel(state_label(State.Y), labelpad=2)
    ax.set_zlabel(state_label(State.Z), labelpad=2)
    ax.set_box_aspect(None, zoom=0.88)


def plot_3d(result, title: str | None = None):
    """Trajectory in 3D space against the reference (Figures 4.13, 4.22, 5.11, 5.21)."""
    fig = plt.figure(figsize=(6, 5.2), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    noisy = _noisy(result.x_ref, (State.X, State.Y, State.Z))
    ax.plot(*result.x_ref[:, :3].T, **(NOISY_REFERENCE_STYLE if noisy else REFERENCE_STYLE))
    if result.x_hat is not None:
        ax.plot(*result.x_hat[:, :3].T, **ESTIMATE_STYLE)
    ax.plot(*result.x[:, :3].T, **TRUE_STYLE)
    _tidy_3d(ax)
    return _finish(fig, title)


def plot_xy(result, title: str | None = None):
    """Trajectory in the x-y plane (Figures 4.14, 4.23, 5.12, 5.22)."""
    fig, ax = plt.subplots(figsize=(5.5, 5.2), layout="constrained")
    noisy = _noisy(result.x_ref, (State.X, State.Y))
    ax.plot(result.x_ref[:, State.X], result.x_ref[:, State.Y], **(NOISY_REFERENCE_STYLE if noisy else REFERENCE_STYLE))
    if result.x_hat is not None:
        ax.plot(result.x_hat[:, State.X], result.x_hat[:, State.Y], **ESTIMATE_STYLE)
    ax.plot(result.x[:, State.X], result.x[:, State.Y], **TRUE_STYLE)
    ax.set_xlabel(state_label(State.X))
    ax.set_ylabel(state_label(State.Y))
    ax.set_aspect("equal", adjustable="datalim")
    return _finish(fig, title)


DEFAULT_ESTIMATION_STATES = (State.X, State.Y, State.Z, State.PHI, State.THETA, State.PSI,
                             State.XDOT, State.YDOT, State.ZDOT)


def plot_estimation_errors(result, title: str | None = None, states=DEFAULT_ESTIMATION_STATES):
    """Estimation errors x_hat - x with the filter's +-3 sigma band from the diagonal of P."""
    n = len(states)
    rows = (n + 2) // 3
    fig, axes = plt.subplots(rows, min(n, 3), figsize=(10, 2.2 * rows), sharex=True, layout="constrained",
                             squeeze=False)
    for ax, idx in zip(axes.ravel(), states):
        error = result.x_hat[:, idx] - result.x[:, idx]
        band = 3.0 * np.sqrt(result.P_diag[:, idx])
        ax.fill_between(result.t, -band, band, color="C1", alpha=0.25, lw=0, label=r"$\pm 3\sigma$ from $P$")
        ax.plot(result.t, error, color="C0", lw=0.7, label="estimation error")
        ax.set_ylabel(state_label(idx, r"\hat{{{0}}} - {0}"))
        # scale to the error; the band joins the view only when it is of the error's size
        reach = 1.15 * max(float(np.nanmax(np.abs(error))), 1e-12)
        band_max = float(np.nanmax(band))
        if band_max <= 3.0 * reach:
            reach = max(reach, 1.05 * band_max)
        else:
            _off_scale_note(ax, rf"$3\sigma$ up to {band_max:.3g} {STATE_UNITS[idx]}: off scale")
        ax.set_ylim(-reach, reach)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel(TIME_LABEL)
    return _finish(fig, title)


def plot_ga_history(best_per_generation, title: str | None = None):
    """Best cost J_G (4.15)-(4.20) of each GA generation."""
    fig, ax = plt.subplots(figsize=(5.5, 3.2), layout="constrained")
    ax.plot(np.arange(1, len(best_per_generation) + 1), best_per_generation, "o-", ms=4)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("generation [–]")
    ax.set_ylabel(r"best $J_G$ [–]")
    return _finish(fig, title)


# --- chapter 5: formations ------------------------------------------------------------------------------

def plot_formation_errors(fr, follower: int, title: str | None = None):
    """Formation errors e_x, e_y, e_psi of one follower, (5.14)-(5.16) (Figure 5.4)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 5.5), sharex=True, layout="constrained")
    labels = (r"$e_x$ [m]", r"$e_y$ [m]", r"$e_\psi$ [rad]")
    for k, (ax, label) in enumerate(zip(axes, labels)):
        if fr.formation_error_est is not None:
            ax.plot(fr.t, fr.formation_error_est[:, follower - 1, k], **{**ESTIMATE_STYLE, "label": "from estimates"})
        ax.plot(fr.t, fr.formation_error[:, follower - 1, k], **TRUE_STYLE)
        ax.set_ylabel(label)
    axes[-1].set_xlabel(TIME_LABEL)
    return _finish(fig, title)


def plot_velocity_tracking(fr, follower: int, title: str | None = None):
    """Follower velocities against the formation controller's references (Figures 5.9, 5.19)."""
    from quadlib.vehicle.model import euler_rates
    x, x_ref = fr.x[:, follower], fr.x_ref[:, follower]
    series = ((x[:, State.XDOT], x_ref[:, State.XDOT], state_label(State.XDOT)),
              (x[:, State.YDOT], x_ref[:, State.YDOT], state_label(State.YDOT)),
              (euler_rates(x)[:, 2], fr.v_ref[:, follower - 1, 2], r"$\dot\psi$ [rad/s]"))
    noisy = any(is_noisy(ref) for _, ref, _ in series)
    fig, axes = plt.subplots(3, 1, figsize=(7, 5.5), sharex=True, layout="constrained")
    for ax, (y, y_ref, label) in zip(axes, series):
        _trace(ax, fr.t, y, y_ref, None, noisy)
        ax.set_ylabel(label)
    axes[-1].set_xlabel(TIME_LABEL)
    return _finish(fig, title)


def _agent_style(k: int, names) -> dict:
    return {"color": f"C{k}", "label": names[k], "lw": 1.1}


def _snapshot_indices(fr, snapshots: int) -> np.ndarray:
    return np.unique(np.linspace(0, len(fr.t) - 1, snapshots).round().astype(int))


def _snapshot_label(fr, idx) -> str:
    return "formation at t = " + ", ".join(f"{fr.t[k]:g}" for k in idx) + " s"


def plot_formation_3d(fr, title: str | None = None, snapshots: int = 6):
    """Trajectories of all agents in 3D with the V drawn at a few instants (Figures 5.13, 5.25)."""
    fig = plt.figure(figsize=(6.5, 5.6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    names = fr.agent_names
    for k in range(fr.n_agents):
        ax.plot(*fr.x[:, k, :3].T, **_agent_style(k, names))
    idx = _snapshot_indices(fr, snapshots)
    for n, k in enumerate(idx):
        for f in range(1, fr.n_agents):
            first = n == 0 and f == 1
            ax.plot(*fr.x[k, [0, f], :3].T, **LINK_STYLE, label=_snapshot_label(fr, idx) if first else None)
        ax.scatter(*fr.x[k, :, :3].T, c=[f"C{a}" for a in range(fr.n_agents)], s=9, depthshade=False)
    _tidy_3d(ax)
    return _finish(fig, title)


def draw_formation_plane(ax, fr, plane: str = "yz", snapshots: int = 6) -> None:
    """All agents projected on ``plane``, with the formation (leader-follower links) at a few instants;
    in ``'xy'`` also the desired follower positions (5.64) at those instants."""
    from quadlib.simulation.formation import desired_positions
    axes_idx = {"xy": (State.X, State.Y), "yz": (State.Y, State.Z), "xz": (State.X, State.Z)}
    if plane not in axes_idx:
        raise ValueError(f"plane must be one of {sorted(axes_idx)}, got {plane!r}")
    a, b = axes_idx[plane]
    names = fr.agent_names
    for k in range(fr.n_agents):
        ax.plot(fr.x[:, k, a], fr.x[:, k, b], **_agent_style(k, names))
    idx = _snapshot_indices(fr, snapshots)
    for n, k in enumerate(idx):
        for f in range(1, fr.n_agents):
            ax.plot(fr.x[k, [0, f], a], fr.x[k, [0, f], b], **LINK_STYLE,
                    label=_snapshot_label(fr, idx) if n == 0 and f == 1 else None)
        ax.scatter(fr.x[k, :, a], fr.x[k, :, b], c=[f"C{m}" for m in range(fr.n_agents)], s=14, zorder=4,
                   edgecolors="k", linewidths=0.4)
    if plane == "xy":
        desired = desired_positions(fr)[idx]
        ax.scatter(desired[..., 0].ravel(), desired[..., 1].ravel(), s=40, facecolors="none", edgecolors="k",
                   linewidths=0.7, zorder=5, label=r"desired follower position $\lambda^d$ (5.64)")
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(state_label(a))
    ax.set_ylabel(state_label(b))


def plot_formation_plane(fr, title: str | None = None, plane: str = "yz", snapshots: int = 6):
    """All agents on a plane: ``'yz'`` for Figures 5.14, 5.26; ``'xy'``, the plane the V is defined in,
    for the formation seen from above."""
    fig, ax = plt.subplots(figsize=(6.2, 5.4), layout="constrained")
    draw_formation_plane(ax, fr, plane, snapshots)
    return _finish(fig, title, ncols=3)


def plot_formation_top_view(fr, title: str | None = None, snapshots: int = 4):
    """The V seen from above: (a) the agents in the earth x-y plane with the formation at a few instants and
    the desired follower positions (5.64); (b) the followers' positions lambda_i (5.6)-(5.7) in the leader's
    body frame, the plane the V is defined in, converging to the desired offsets lambda_i^d."""
    fig, (earth, body) = plt.subplots(1, 2, figsize=(10.5, 5.0), layout="constrained",
                                      gridspec_kw={"width_ratios": (1.25, 1.0)})
    draw_formation_plane(earth, fr, "xy", snapshots)
    earth.set_title("(a) earth frame", loc="left")
    lam_d = np.asarray(fr.meta["offsets"], float)
    for f in range(lam_d.shape[0]):  # the desired formation: a link from the leader to each offset
        body.plot([0.0, lam_d[f, 0]], [0.0, lam_d[f, 1]], **LINK_STYLE)
    body.scatter([0.0], [0.0], s=40, color="C0", edgecolors="k", linewidths=0.5, zorder=5)
    body.annotate("", xy=(0.6, 0.0), xytext=(0.0, 0.0), arrowprops={"arrowstyle": "->", "color": "C0", "lw": 1.2})
    for f in range(fr.n_agents - 1):
        lam = fr.relative_position[:, f]
        body.plot(lam[:, 0], lam[:, 1], color=f"C{f + 1}", lw=1.1)
        body.scatter(*lam[0], s=18, marker="s", color=f"C{f + 1}", zorder=4)
        body.scatter(*lam_d[f], s=60, facecolors="none", edgecolors="k", linewidths=0.8, zorder=5)
    body.scatter([], [], s=18, marker="s", color="0.4", label="follower at $t$ = 0")
    body.set_aspect("equal", adjustable="datalim")
    body.set_xlabel(r"$\lambda_x$ [m] (leader's body frame, $x_L$ forward)")
    body.set_ylabel(r"$\lambda_y$ [m]")
    body.set_title(r"(b) leader's body frame: $\lambda_i(t) \to \lambda_i^d$", loc="left")
    return _finish(fig, title, ncols=4)


def plot_leader_velocity_predictions(fr, state: int, title: str | None = None,
                                     instants=(0.0, 2.0, 5.0, 10.0, 20.0)):
    """The leader's NMPC-predicted velocity over the horizon at a few instants, against what it flew
    (Figures 5.23, 5.24)."""
    if fr.predictions is None:
        raise ValueError("this formation run kept no NMPC predictions")
    fig, ax = plt.subplots(figsize=(7, 3.6), layout="constrained")
    ax.plot(fr.t, fr.x[:, 0, state], color="k", lw=1.4, label="leader (flown)", zorder=2)
    dt = fr.meta["dt"]
    for j, t0 in enumerate(instants):
        k = int(round(t0 / dt))
        if k >= fr.predictions.shape[0]:
            continue
        pred = fr.predictions[k, 0, :, state]
        valid = np.isfinite(pred)
        ax.plot(fr.t[k] + dt * np.arange(pred.size)[valid], pred[valid], ls="--", lw=1.3, color=f"C{j}", zorder=3,
                label=f"predicted at $t$ = {fr.t[k]:g} s")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(state_label(state))
    return _finish(fig, title, ncols=3)


def top_view_axes(fr, figsize: tuple, pad: float):
    """(fig, ax, xy) of an animation seen from above: equal axes spanning every agent's path (``xy`` (K+1, n, 2)
    [m]) with ``pad`` [m] around it."""
    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    xy = fr.x[:, :, [State.X, State.Y]]
    ax.set_xlim(xy[..., 0].min() - pad, xy[..., 0].max() + pad)
    ax.set_ylim(xy[..., 1].min() - pad, xy[..., 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel(state_label(State.X))
    ax.set_ylabel(state_label(State.Y))
    return fig, ax, xy


def formation_animation(fr, frames: int = 80, interval_ms: int = 80):
    """An HTML5/JS animation (``matplotlib.animation`` -> ``to_jshtml``) of the formation seen from above."""
    from matplotlib import animation
    fig, ax, xy = top_view_axes(fr, (5.5, 5), pad=0.5)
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
    if isinstance(target, Figure) and target.legends and patches:
        figure_legend(target)
    return patches
