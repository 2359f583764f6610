"""Figures of notebook 08 (swarms, beyond the thesis): formations of many agents in 3D and from above, the
minimum inter-agent distance over time, a leader election, and an HTML5/JS animation.

As :mod:`quadlib.reproduction.plotting`: every function takes a
:class:`quadlib.simulation.formation.FormationResult` and returns a figure without a title (captions live in the
notebook), drawn in the package's one style; :func:`quadlib.reproduction.plotting.show_and_save` saves and shows it.
The current leader of each sample (``result.leader_index``, after an election the new one) anchors the
formation links and the desired positions.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from quadlib.reproduction.plotting import LINK_STYLE, TIME_LABEL, figure_legend, state_label, top_view_axes
from quadlib.simulation.formation import desired_positions
from quadlib.simulation.formation.followers import POSITION
from quadlib.vehicle.model import State


def _leaders(fr) -> np.ndarray:
    """(K+1,) index of the leading agent at every sample."""
    return np.zeros(len(fr.t), dtype=int) if fr.leader_index is None else np.asarray(fr.leader_index, int)


def _snapshots(fr, times) -> np.ndarray:
    """Sample indices nearest to ``times`` [s] (clipped to the run)."""
    return np.unique(np.clip(np.searchsorted(fr.t, np.asarray(times, float)), 0, len(fr.t) - 1))


def _colour(k: int, n: int) -> str:
    return "k" if k == 0 else f"C{(k - 1) % 10}"


def _draw_links(ax, fr, k: int, coords, **style) -> None:
    """Links from the leader of sample ``k`` to every other agent (``coords``: which position components)."""
    lead = _leaders(fr)[k]
    for f in range(fr.n_agents):
        if f != lead:
            ax.plot(*fr.x[k, [lead, f]][:, coords].T, **{**LINK_STYLE, "lw": 0.6, **style})


def plot_swarm(fr, snapshot_times=None):
    """(a) 3D trajectories with the formation at a few instants (links from the leader); (b) the same from above,
    with the desired positions (5.64) at those instants (open circles)."""
    times = fr.t[[0, -1]] if snapshot_times is None else snapshot_times
    idx = _snapshots(fr, times)
    fig = plt.figure(figsize=(11.5, 5.2), layout="constrained")
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    top = fig.add_subplot(1, 2, 2)
    n = fr.n_agents
    for k in range(n):
        style = {"color": _colour(k, n), "lw": 1.4 if k == 0 else 0.7, "alpha": 1.0 if k == 0 else 0.8}
        ax3.plot(*fr.x[:, k, :3].T, **style, label="original leader" if k == 0 else None)
        top.plot(fr.x[:, k, State.X], fr.x[:, k, State.Y], **style)
    desired = desired_positions(fr)
    for m, k in enumerate(idx):
        _draw_links(ax3, fr, k, POSITION, label="formation at " + ", ".join(f"{fr.t[i]:.3g}" for i in idx) + " s"
                    if m == 0 else None)
        _draw_links(top, fr, k, [State.X, State.Y])
        ax3.scatter(*fr.x[k, :, :3].T, c=[_colour(a, n) for a in range(n)], s=10, depthshade=False)
        top.scatter(fr.x[k, :, State.X], fr.x[k, :, State.Y], c=[_colour(a, n) for a in range(n)], s=12, zorder=4)
        d = desired[k]
        top.scatter(d[:, 0], d[:, 1], s=36, facecolors="none", edgecolors="k", linewidths=0.6, zorder=5,
                    label=r"desired position $\lambda^d(t)$ (5.64)" if m == 0 else None)
    ax3.set_xlabel(state_label(State.X))
    ax3.set_ylabel(state_label(State.Y))
    ax3.set_zlabel(state_label(State.Z))
    ax3.set_title("(a) 3D", loc="left")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel(state_label(State.X))
    top.set_ylabel(state_label(State.Y))
    top.set_title("(b) from above", loc="left")
    figure_legend(fig, ncols=3)
    return fig


def plot_shapes(fr, snapshot_times):
    """One panel per instant: the followers' true positions relative to the leader in its heading frame (x forward,
    y left; colour: height above the leader) against the desired offsets lambda^d(t) (open circles)."""
    from quadlib.formation.geometry import earth_to_body
    idx = _snapshots(fr, snapshot_times)
    fig, axes = plt.subplots(1, len(idx), figsize=(3.0 * len(idx) + 1.0, 3.6), layout="constrained", squeeze=False)
    lead = _leaders(fr)
    rel = fr.x[:, :, :3] - fr.x[np.arange(len(fr.t)), lead][:, None, :3]
    psi = fr.x[np.arange(len(fr.t)), lead, State.PSI][:, None]
    bx, by = earth_to_body(rel[..., 0], rel[..., 1], psi)
    lam_d = np.asarray(fr.meta["offsets"], float)[None].repeat(len(fr.t), 0) if fr.desired_offsets is None \
        else fr.desired_offsets
    z_range = max(1.0, float(np.nanmax(np.abs(rel[..., 2]))))
    for ax, k in zip(axes[0], idx):
        followers = [a for a in range(fr.n_agents) if a != lead[k]]
        ax.scatter(lam_d[k, :, 0], lam_d[k, :, 1], s=70, facecolors="none", edgecolors="k", linewidths=0.7,
                   label=r"desired $\lambda^d$")
        dots = ax.scatter(bx[k, followers], by[k, followers], c=rel[k, followers, 2], cmap="coolwarm", s=22,
                          vmin=-z_range, vmax=z_range, zorder=4)
        ax.scatter([0.0], [0.0], marker="^", color="k", s=50, zorder=5, label="leader")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"t = {fr.t[k]:.3g} s", loc="left")
        ax.set_xlabel(r"$x$ in the leader's frame [m]")
    axes[0, 0].set_ylabel(r"$y$ [m]")
    fig.colorbar(dots, ax=axes[0, -1], label="height above the leader [m]", shrink=0.8)
    figure_legend(fig)
    return fig


def plot_min_distance(runs: dict, d_min: float | None = None, pair: tuple[int, int] | None = None):
    """The smallest distance between two agents over time for each labelled run (``pair``: of those two agents
    only), with d_min dashed."""
    fig, ax = plt.subplots(figsize=(7.5, 3.4), layout="constrained")
    for m, (label, fr) in enumerate(runs.items()):
        d = fr.min_distance_series() if pair is None else fr.distances[:, pair[0], pair[1]]
        ax.plot(fr.t, d, color=f"C{m}", lw=1.3, label=f"{label} (min {np.min(d):.2f} m)")
    if d_min is not None:
        ax.axhline(d_min, color="k", ls=(0, (4, 3)), lw=0.9, label=f"$d_{{min}}$ = {d_min:g} m")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel("distance [m]")
    figure_legend(fig, ncols=3)
    return fig


def plot_swap_paths(runs: dict):
    """The swapping followers seen from the side (y-z plane) for each labelled run."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5.0 * len(runs), 3.4), layout="constrained", sharey=True,
                             squeeze=False)
    for ax, (label, fr) in zip(axes[0], runs.items()):
        for k in range(1, fr.n_agents):
            ax.plot(fr.x[:, k, State.Y], fr.x[:, k, State.Z], color=_colour(k, fr.n_agents), lw=1.2,
                    label=fr.agent_names[k])
        ax.set_title(label, loc="left")
        ax.set_xlabel(state_label(State.Y))
    axes[0, 0].set_ylabel(state_label(State.Z))
    figure_legend(fig)
    return fig


def plot_election(fr):
    """(a) from above: every agent's path, the election instants marked on each path; (b) the altitudes (a failed
    leader falls: the axis spans the agents never lost, 3 m below and 1 m above them); (c) the planar formation
    error of every follower (relative to the leader of the time) and the elections."""
    fig, (top, alt, err) = plt.subplots(1, 3, figsize=(13.5, 4.2), layout="constrained",
                                        gridspec_kw={"width_ratios": (1.0, 1.0, 1.2)})
    n = fr.n_agents
    k_e = [int(np.searchsorted(fr.t, e["t"] - 1e-9)) for e in fr.elections]
    for k in range(n):
        top.plot(fr.x[:, k, State.X], fr.x[:, k, State.Y], color=_colour(k, n), lw=1.1, label=fr.agent_names[k])
        for m, ke in enumerate(k_e):
            top.scatter(fr.x[ke, k, State.X], fr.x[ke, k, State.Y], marker="x", color="C3", s=30, zorder=5,
                        label="election" if k == 0 and m == 0 else None)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel(state_label(State.X))
    top.set_ylabel(state_label(State.Y))
    top.set_title("(a) from above", loc="left")
    for k in range(n):
        alt.plot(fr.t, fr.x[:, k, State.Z], color=_colour(k, n), lw=1.1)
    for e in fr.elections:
        alt.axvline(e["t"], color="C3", lw=1.0, ls=(0, (2, 2)))
    lost = {e["lost"] for e in fr.elections}
    kept = [k for k in range(n) if fr.agent_names[k] not in lost] or list(range(n))
    alt.set_ylim(max(alt.get_ylim()[0], float(np.min(fr.x[:, kept, State.Z])) - 3.0),
                 float(np.max(fr.x[:, kept, State.Z])) + 1.0)
    alt.set_xlabel(TIME_LABEL)
    alt.set_ylabel(state_label(State.Z))
    alt.set_title("(b) altitude", loc="left")
    planar = np.linalg.norm(fr.formation_error[..., :2], axis=-1)
    for j in range(n - 1):
        err.plot(fr.t, planar[:, j], color=_colour(j + 1, n), lw=1.1)
    for m, e in enumerate(fr.elections):
        err.axvline(e["t"], color="C3", lw=1.0, ls=(0, (2, 2)))
        err.annotate(f"{e['elected']} elected ({e['cause']})", (e["t"], 1.0), xycoords=("data", "axes fraction"),
                     xytext=(4, -12 * (m + 1)), textcoords="offset points", color="C3")
    err.set_xlabel(TIME_LABEL)
    err.set_ylabel(r"$\|(e_x, e_y)\|$ [m]")
    err.set_title("(c) formation error about the leader of the time", loc="left")
    figure_legend(fig, ncols=5)
    return fig


def swarm_animation(fr, frames: int = 60, interval_ms: int = 100) -> str:
    """An HTML5/JS animation (``FuncAnimation`` -> ``to_jshtml``, no ffmpeg needed) of the formation from above:
    agents, short trails, links from the current leader, the desired positions (open circles)."""
    from matplotlib import animation
    fig, ax, xy = top_view_axes(fr, (6.0, 5.4), pad=1.0)
    desired = desired_positions(fr)
    lead = _leaders(fr)
    n = fr.n_agents
    colours = [_colour(k, n) for k in range(n)]
    trails = [ax.plot([], [], color=colours[k], lw=0.7, alpha=0.5)[0] for k in range(n)]
    links = [ax.plot([], [], color="0.45", lw=0.6)[0] for _ in range(n)]
    dots = ax.scatter(xy[0, :, 0], xy[0, :, 1], c=colours, s=18, zorder=4)
    slots = ax.scatter(desired[0, :, 0], desired[0, :, 1], s=40, facecolors="none", edgecolors="k",
                       linewidths=0.6, zorder=5)
    stamp = ax.text(0.02, 0.95, "", transform=ax.transAxes)
    idx = np.linspace(0, len(fr.t) - 1, frames).astype(int)
    tail = max(1, len(fr.t) // 15)

    def draw(m):
        k = idx[m]
        for a in range(n):
            trails[a].set_data(xy[max(0, k - tail):k + 1, a, 0], xy[max(0, k - tail):k + 1, a, 1])
            links[a].set_data(xy[k, [lead[k], a], 0], xy[k, [lead[k], a], 1])
        dots.set_offsets(xy[k])
        d = desired[k, :, :2]
        slots.set_offsets(d[np.all(np.isfinite(d), axis=1)])
        stamp.set_text(f"t = {fr.t[k]:.1f} s, leader {fr.agent_names[lead[k]]}")
        return trails + links + [dots, slots, stamp]

    anim = animation.FuncAnimation(fig, draw, frames=len(idx), interval=interval_ms, blit=True)
    html = anim.to_jshtml()
    plt.close(fig)
    return html
