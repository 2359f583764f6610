"""Interactive exploration in JupyterLab: controls that rerun a short closed loop and redraw its figure.

An :class:`Explorer` holds ipywidgets controls, a ``simulate`` function (control values -> result) and a
``draw`` function (result -> figure).  :meth:`Explorer.show` displays the controls and, as an ordinary image
output with a display id, the figure of the initial settings.  Batch runs (papermill, nbconvert, CI) are
therefore unaffected: the executed notebook keeps that image, and nothing waits for input.  In JupyterLab,
every change of a control reruns the short simulation and replaces the image in place; a status line says
what ran (or why it could not).

Two explorers: :func:`nmpc_explorer` (notebook 03: horizon N, backend, input-weight scaling) and
:func:`formation_explorer` (notebook 05: controller, followers' reference mode, formation offsets).
"""
from __future__ import annotations

import html
import logging
import time
from dataclasses import replace
from typing import Any, Callable

import ipywidgets as widgets
import matplotlib.pyplot as plt
import numpy as np

from quadlib.reproduction.figure_output import display_png, image_bundle, render
from quadlib.reproduction.plotting import (TIME_LABEL, draw_formation_plane, draw_inputs, draw_tracking,
                                           figure_legend)

log = logging.getLogger(__name__)


class ControlPanel(widgets.VBox):
    """The explorer's controls and status line; its text form (what a static report shows in place of the
    widgets; ipywidgets cuts it at 110 characters) says what they are."""

    def __init__(self, children, text: str):
        super().__init__(children)
        self._text = text

    def __repr__(self) -> str:
        return self._text


class Explorer:
    """Controls -> ``simulate(values)`` -> ``draw(result, values)`` -> the displayed image.

    ``controls`` : name -> ipywidgets value widget (its ``value`` is passed to ``simulate`` under ``name``);
    ``summarize(result, values)`` : one line for the status (e.g. an error measure).  The initial settings
    are simulated at construction, so :attr:`png` and :attr:`result` are ready before anything is shown.
    """

    def __init__(self, controls: dict, simulate: Callable[[dict], Any], draw: Callable[[Any, dict], Any],
                 summarize: Callable[[Any, dict], str], label: str = "interactive figure"):
        if not controls:
            raise ValueError("Explorer.controls must name at least one control, got none")
        self.controls = dict(controls)
        self.simulate, self.draw, self.summarize, self.label = simulate, draw, summarize, label
        self.status = widgets.HTML()
        self.runs = 0
        self.result = None
        self.png: bytes | None = None
        self.error: str | None = None
        self._handle = None
        self._quiet = False
        for control in self.controls.values():
            control.observe(self._on_change, names="value")
        self.update()
        if self.result is None:
            raise ValueError(f"the initial settings of the explorer do not run: {self.error}")

    def values(self) -> dict:
        """The current control values, by name."""
        return {name: control.value for name, control in self.controls.items()}

    def update(self, **values):
        """Set the named controls (if any) to ``values``, rerun the simulation once and redraw.

        Returns the new result, or None if the simulation failed (the status line then shows why and the
        previous figure stays).
        """
        unknown = sorted(set(values) - set(self.controls))
        if unknown:
            raise ValueError(f"unknown control(s) {unknown}; the explorer has {sorted(self.controls)}")
        self._quiet = True
        try:
            for name, value in values.items():
                self.controls[name].value = value
        finally:
            self._quiet = False
        current = self.values()
        t0 = time.perf_counter()
        try:
            result = self.simulate(current)
            fig = self.draw(result, current)
            try:
                png = render(fig, "png")
            finally:
                plt.close(fig)
        except Exception as exc:  # shown to the user: a callback's exception is otherwise invisible in JupyterLab
            if isinstance(exc, ValueError):  # settings the model rejects (the message names the field)
                log.info("explorer settings rejected: %s", exc)
            else:
                log.exception("explorer run failed for %s", current)
            self.error = f"{type(exc).__name__}: {exc}"
            self.status.value = f"<span style='color:#b00'>not run: {html.escape(self.error)}</span>"
            return None
        self.runs += 1
        self.result, self.png, self.error = result, png, None
        self.status.value = (f"{html.escape(self.summarize(result, current))} "
                             f"<span style='color:#666'>(run {self.runs}, {time.perf_counter() - t0:.1f} s)</span>")
        if self._handle is not None:
            data, metadata = image_bundle(png, self.label)
            self._handle.update(data, raw=True, metadata=metadata)
        return result

    def _on_change(self, change) -> None:
        if not self._quiet:
            self.update()

    @property
    def widget(self) -> ControlPanel:
        """The controls and the status line (the figure is a separate output, see :meth:`show`)."""
        text = f"[{self.label}: interactive in JupyterLab; the figure shows the initial settings]"
        row = widgets.HBox(list(self.controls.values()), layout=widgets.Layout(flex_flow="row wrap"))
        return ControlPanel([row, self.status], text)

    def show(self) -> None:
        """Display the controls and the current figure (outside a kernel: nothing)."""
        from quadlib.reproduction.figure_output import in_kernel
        if not in_kernel():
            return
        from IPython.display import display
        display(self.widget)
        self._handle = display_png(self.png, self.label, display_id=True)


# --- notebook 03: the leader's NMPC ---------------------------------------------------------------------

def nmpc_explorer(horizon: int = 20, backend: str = "rti", t_final: float = 6.0, limits=None) -> Explorer:
    """Section 4.5 closed loop with the NMPC for ``t_final`` seconds; controls: the horizon N, the backend,
    and a scale s of the input weight R = s R_(Table 4.4) in (4.40) against the fixed Q."""
    from quadlib.control.nmpc import R_TABLE_4_4, NMPCSettings, available_backends
    from quadlib.simulation.scenarios import run_chapter4_nmpc
    from quadlib.vehicle.params import InputLimits

    limits = limits or InputLimits()
    controls = {
        "horizon": widgets.IntSlider(value=horizon, min=5, max=max(100, horizon), step=5, description="N",
                                     continuous_update=False),
        "backend": widgets.Dropdown(options=available_backends(), value=backend, description="backend"),
        "r_scale": widgets.FloatLogSlider(value=1.0, base=10, min=-2, max=2, step=0.25, description="R scale",
                                          continuous_update=False, readout_format=".3g"),
    }

    def simulate(v):
        settings = NMPCSettings(horizon=v["horizon"], backend=v["backend"],
                                R=tuple(v["r_scale"] * r for r in R_TABLE_4_4))
        return run_chapter4_nmpc(settings, t_final, limits=limits)

    def draw(result, v):
        fig, axes = plt.subplots(4, 2, figsize=(10, 6.5), sharex=True, layout="constrained")
        draw_tracking(axes[:, 0], result)
        draw_inputs(axes[:, 1], result, limits)
        fig.suptitle(f"NMPC, N = {v['horizon']}, {v['backend']}, R = {v['r_scale']:.3g} R(Table 4.4), "
                     f"first {t_final:g} s", fontsize=9)
        figure_legend(fig, ncols=5)
        return fig

    def summarize(result, v):
        error = np.linalg.norm(result.x_ref[:, :3] - result.x[:, :3], axis=1)
        solve_ms = 1e3 * np.asarray(result.info["solve_time"])
        return (f"N = {v['horizon']}, {v['backend']}, R scale {v['r_scale']:.3g}: final position error "
                f"{error[-1]:.3g} m, median solve {np.median(solve_ms):.2f} ms, "
                f"{result.counters.get('nmpc_failures', 0)} solver failures")

    return Explorer(controls, simulate, draw, summarize, "NMPC explorer")


# --- notebook 05: the formation -----------------------------------------------------------------------------

def formation_explorer(horizon: int = 20, backend: str = "rti", t_final: float = 8.0, leader_gains=None,
                       follower_gains=None, offsets=((-2.0, -2.0), (-2.0, 2.0))) -> Explorer:
    """Section 5.3 formation (full state) for ``t_final`` seconds; controls: the agents' controller, the
    NMPC followers' reference mode ((5.60)-(5.64) 'prediction' or 'naive') and the offsets lambda^d [m]."""
    from quadlib.control.nmpc import NMPCSettings
    from quadlib.formation.geometry import FormationGeometry
    from quadlib.simulation.formation import REFERENCE_MODES, FormationScenario, run_formation

    gains = {k: v for k, v in (("leader_gains", leader_gains), ("follower_gains", follower_gains)) if v is not None}

    def offset_slider(value, description):
        return widgets.FloatSlider(value=value, min=-4.0, max=4.0, step=0.5, description=description,
                                   continuous_update=False, readout_format=".1f")

    (f1x, f1y), (f2x, f2y) = offsets
    controls = {
        "controller": widgets.Dropdown(options=("pd", "nmpc"), value="nmpc", description="controller"),
        "reference": widgets.Dropdown(options=REFERENCE_MODES, value="prediction", description="NMPC refs"),
        "f1_x": offset_slider(f1x, "F1 λx [m]"), "f1_y": offset_slider(f1y, "F1 λy [m]"),
        "f2_x": offset_slider(f2x, "F2 λx [m]"), "f2_y": offset_slider(f2y, "F2 λy [m]"),
    }

    def simulate(v):
        controls["reference"].disabled = v["controller"] != "nmpc"  # the PD followers have no reference horizon
        extra = {"nmpc": NMPCSettings(horizon=horizon, backend=backend)} if v["controller"] == "nmpc" else {}
        scenario = FormationScenario.thesis(controller=v["controller"], t_final=t_final,
                                            follower_reference=v["reference"], **gains, **extra)
        geometry = FormationGeometry(offsets=((v["f1_x"], v["f1_y"]), (v["f2_x"], v["f2_y"])))
        return run_formation(replace(scenario, geometry=geometry))

    def draw(fr, v):
        fig, (plane, errors) = plt.subplots(1, 2, figsize=(10, 4.4), layout="constrained",
                                            gridspec_kw={"width_ratios": (1.1, 1.0)})
        draw_formation_plane(plane, fr, "xy", snapshots=3)
        for f in range(fr.n_agents - 1):
            errors.plot(fr.t, np.linalg.norm(fr.formation_error[:, f, :2], axis=1), color=f"C{f + 1}")
        errors.set_xlabel(TIME_LABEL)
        errors.set_ylabel(r"$\|(e_x, e_y)\|$ [m] (5.14)-(5.15)")
        refs = f", {v['reference']} references" if v["controller"] == "nmpc" else ""
        fig.suptitle(f"{v['controller'].upper()} formation{refs}, first {t_final:g} s", fontsize=9)
        figure_legend(fig, ncols=3)
        return fig

    def summarize(fr, v):
        final = np.linalg.norm(fr.formation_error[-1, :, :2], axis=1)
        return (f"{v['controller']}" + (f" ({v['reference']})" if v["controller"] == "nmpc" else "")
                + ": final formation error " + ", ".join(f"F{i + 1} {e:.3g} m" for i, e in enumerate(final)))

    return Explorer(controls, simulate, draw, summarize, "formation explorer")
