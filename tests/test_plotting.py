"""Figures: reproducible files (PNG >= 200 dpi + PDF/SVG), inline display whatever the backend, one style
with symbols and units, noisy references kept out of the way, data-scaled axes, legible 3D ticks."""
import base64
import struct
import warnings

import matplotlib.pyplot as plt
import numpy as np
import pytest

from quadlib.reproduction import figure_output, plotting
from quadlib.simulation.closed_loop import Result
from quadlib.vehicle.model import State
from quadlib.vehicle.params import InputLimits


@pytest.fixture(autouse=True)
def style_and_cleanup():
    plotting.use_style()
    yield
    plt.close("all")


def synthetic_result(rng, noisy_reference=False, estimate=True, u_scale=0.01, dt=0.01, t_final=20.0):
    """A Result shaped like a chapter-4 run: helix reference, truth close to it, optional EKF estimate."""
    t = np.arange(0.0, t_final + 1e-9, dt)
    x_ref = np.zeros((t.size, 12))
    x_ref[:, State.X] = 2 * np.sin(0.1 * t)
    x_ref[:, State.Y] = 2 - 2 * np.cos(0.1 * t)
    x_ref[:, State.Z] = 0.1 * t
    x_ref[:, State.XDOT] = 0.2 * np.cos(0.1 * t)
    x_ref[:, State.YDOT] = 0.2 * np.sin(0.1 * t)
    x_ref[:, State.ZDOT] = 0.1
    x_ref[:, State.PSI] = np.where((t % 20.0) < 10.0, 0.5, 0.0)
    x = x_ref + 0.05 * np.exp(-t)[:, None]
    if noisy_reference:
        x_ref = x_ref + rng.normal(0.0, 0.02, x_ref.shape)
    x_hat = x + rng.normal(0.0, 0.01, x.shape) if estimate else None
    p_diag = np.full(x.shape, 0.4) if estimate else None
    u = np.zeros((t.size - 1, 4))
    u[:, 0] = 1.962 + u_scale * np.exp(-t[:-1])
    u[:, 1:] = u_scale * np.sin(t[:-1])[:, None]
    return Result(t=t, x=x, u=u, x_ref=x_ref, x_hat=x_hat, P_diag=p_diag)


@pytest.fixture(scope="module")
def formation_run():
    from quadlib.simulation.formation import FormationScenario, run_formation
    return run_formation(FormationScenario.thesis(controller="pd", t_final=2.0))


# --- files ---------------------------------------------------------------------------------------------------

def _png_dpi(png: bytes) -> float:
    """Resolution from the pHYs chunk (pixels per metre -> dots per inch)."""
    pos = png.index(b"pHYs")
    ppm_x, _, unit = struct.unpack(">IIB", png[pos + 4:pos + 13])
    assert unit == 1
    return ppm_x * 0.0254


@pytest.mark.parametrize("vector", ["pdf", "svg"])
def test_saved_figures_are_byte_identical_and_free_of_run_metadata(tmp_path, rng, vector):
    result = synthetic_result(rng)
    first = plotting.save_figure(plotting.plot_tracking(result), "4.6", tmp_path / "a", vector=vector)
    second = plotting.save_figure(plotting.plot_tracking(result), "4.6", tmp_path / "b", vector=vector)
    assert first.png.name == "fig_4_6.png" and first.vector.name == f"fig_4_6.{vector}"
    assert first.png.read_bytes() == second.png.read_bytes()
    assert first.vector.read_bytes() == second.vector.read_bytes()
    png, vec = first.png.read_bytes(), first.vector.read_bytes()
    assert b"Software" not in png and b"matplotlib" not in png.lower()
    if vector == "pdf":
        assert vec.startswith(b"%PDF") and b"CreationDate" not in vec and b"Producer" not in vec
    else:
        assert b"<svg" in vec and b"<dc:date>" not in vec
    assert not list((tmp_path / "a").glob("*.tmp"))


def test_png_is_saved_at_publication_resolution(tmp_path, rng):
    files = plotting.save_figure(plotting.plot_tracking(synthetic_result(rng)), "4.6", tmp_path)
    png = files.png.read_bytes()
    assert _png_dpi(png) >= 199.9
    width, height = figure_output.png_size(png)
    assert width >= 7 * 200 * 0.9 and height >= 7 * 200 * 0.9  # a 7 x 7 in figure


def test_bad_figure_names_and_formats_are_errors(tmp_path, rng):
    fig = plotting.plot_tracking(synthetic_result(rng))
    with pytest.raises(ValueError, match="figure number"):
        plotting.save_figure(fig, "../4.6", tmp_path)
    with pytest.raises(ValueError, match="vector must be one of"):
        plotting.save_figure(fig, "4.6", tmp_path, vector="eps")
    with pytest.raises(ValueError, match="figure format"):
        figure_output.render(fig, "jpg")


# --- inline display ---------------------------------------------------------------------------------------------

class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, *objs, **kwargs):
        self.calls.append((objs, kwargs))


@pytest.fixture
def fake_kernel(monkeypatch):
    """Pretend to run inside a Jupyter kernel and record what is displayed."""
    import IPython.display
    recorder = Recorder()
    monkeypatch.setattr(figure_output, "in_kernel", lambda: True)
    monkeypatch.setattr(IPython.display, "display", recorder)
    return recorder


def test_show_and_save_displays_the_saved_png_and_closes(tmp_path, rng, fake_kernel):
    fig = plotting.plot_tracking(synthetic_result(rng))
    assert plotting.show_and_save(fig, "4.6", tmp_path) is None
    assert not plt.fignum_exists(fig.number)
    (data,), kwargs = fake_kernel.calls[0]
    assert kwargs["raw"] is True
    assert base64.b64decode(data["image/png"]) == (tmp_path / "fig_4_6.png").read_bytes()
    assert kwargs["metadata"]["quadlib_figure"] == "fig_4_6"
    width, _ = figure_output.png_size((tmp_path / "fig_4_6.png").read_bytes())
    assert kwargs["metadata"]["image/png"]["width"] == round(width * figure_output.DISPLAY_DPI / figure_output.PNG_DPI)
    assert (tmp_path / "fig_4_6.pdf").exists()


def test_outside_a_kernel_nothing_is_displayed_but_figures_close(tmp_path, rng, monkeypatch):
    import IPython.display
    recorder = Recorder()
    monkeypatch.setattr(IPython.display, "display", recorder)
    assert not figure_output.in_kernel()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "More than 20 figures have been opened" would be a RuntimeWarning
        for k in range(3):
            plotting.show_and_save(plt.figure(figsize=(1, 1)), f"nb_test_{k}", tmp_path)
        for _ in range(25):
            plotting.show(plotting.plot_ga_history([3.0, 2.0]))
    assert plt.get_fignums() == []
    assert recorder.calls == []


# --- style -------------------------------------------------------------------------------------------------------

def _figures(rng, formation_run):
    result = synthetic_result(rng)
    limits = InputLimits()
    follower = formation_run.agent_result(1)
    return {
        "tracking": plotting.plot_tracking(result), "errors": plotting.plot_tracking_errors(result),
        "states": plotting.plot_states(result), "inputs": plotting.plot_inputs(result, limits=limits),
        "3d": plotting.plot_3d(result), "xy": plotting.plot_xy(result),
        "estimation": plotting.plot_estimation_errors(result), "ga": plotting.plot_ga_history([2.0, 1.5, 1.2]),
        "formation_errors": plotting.plot_formation_errors(formation_run, 1),
        "velocity": plotting.plot_velocity_tracking(formation_run, 1),
        "follower": plotting.plot_tracking(follower),
        "formation_3d": plotting.plot_formation_3d(formation_run),
        "formation_yz": plotting.plot_formation_plane(formation_run, plane="yz"),
        "top_view": plotting.plot_formation_top_view(formation_run),
    }


def test_every_axis_has_units_and_no_figure_burns_in_a_caption(rng, formation_run):
    for name, fig in _figures(rng, formation_run).items():
        assert fig.get_suptitle() == "", name
        visible = [ax for ax in fig.axes if ax.get_visible()]
        for ax in visible:
            assert "[" in ax.get_ylabel() and "]" in ax.get_ylabel(), (name, ax.get_ylabel())
            if ax.name == "3d":
                assert all("[" in lbl for lbl in (ax.get_xlabel(), ax.get_zlabel())), name
        assert any("[" in ax.get_xlabel() for ax in visible), name


def test_labels_use_mathematical_symbols(rng):
    fig = plotting.plot_states(synthetic_result(rng))
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels[State.XDOT] == r"$\dot x$ [m/s]"
    assert labels[State.PHI] == r"$\phi$ [rad]" and labels[State.THETA] == r"$\theta$ [rad]"
    assert labels[State.PSI] == r"$\psi$ [rad]"
    inputs = [ax.get_ylabel() for ax in plotting.plot_inputs(synthetic_result(rng)).axes]
    assert inputs == ["$T$ [N]", r"$M_\phi$ [N m]", r"$M_\theta$ [N m]", r"$M_\psi$ [N m]"]
    assert plotting.plot_tracking_errors(synthetic_result(rng)).axes[0].get_ylabel() == "$e_{x}$ [m]"


def test_is_noisy_tells_noise_from_smooth_courses(rng):
    for dt in (0.01, 0.05):
        t = np.arange(0.0, 60.0, dt)
        helix = 2 * np.sin(0.1 * t)
        assert not figure_output.is_noisy(helix)
        assert not figure_output.is_noisy(np.where((t % 20) < 10, 0.5, 0.0))  # square yaw signal
        assert not figure_output.is_noisy(0.1 + 1e-17 * rng.normal(size=t.size))  # constant + round-off
        assert figure_output.is_noisy(helix + rng.normal(0.0, 0.01, t.size))
        assert figure_output.is_noisy(rng.normal(0.0, 0.02, t.size))
    assert not figure_output.is_noisy(np.zeros(100))


def _line(ax, label_start):
    return next(line for line in ax.get_lines() if line.get_label().startswith(label_start))


def test_noisy_reference_is_drawn_light_and_behind_the_traces(rng):
    noisy = plotting.plot_tracking(synthetic_result(rng, noisy_reference=True))
    ax = noisy.axes[0]
    ref, true, est = _line(ax, "reference"), _line(ax, "true"), _line(ax, "EKF estimate")
    assert ref.get_label() == plotting.NOISY_REFERENCE_STYLE["label"]
    assert ref.get_zorder() < est.get_zorder() < true.get_zorder()
    assert ref.get_linewidth() < est.get_linewidth() < true.get_linewidth()
    assert ref.get_linestyle() == "-" and ref.get_color() != "k"
    smooth = plotting.plot_tracking(synthetic_result(rng))
    ref = _line(smooth.axes[0], "reference")
    assert ref.get_label() == "reference" and ref.get_color() == "k" and ref.get_linestyle() == "--"


def test_inputs_are_scaled_to_the_data_and_saturations_are_in_the_legend(rng):
    limits = InputLimits()
    small = plotting.plot_inputs(synthetic_result(rng, u_scale=0.01), limits=limits)
    for ax in small.axes[1:]:  # moments of 0.01 N m against saturations of +-2 N m
        lo, hi = ax.get_ylim()
        assert -0.05 < lo < 0 < hi < 0.05
        assert not [line for line in ax.get_lines() if line.get_label() == "saturation"]
        assert any("off scale" in text.get_text() for text in ax.texts)
    assert [t.get_text() for t in small.legends[0].get_texts()] == ["input"]
    saturated = plotting.plot_inputs(synthetic_result(rng, u_scale=2.0), limits=limits)
    for ax in saturated.axes[1:]:
        assert len([line for line in ax.get_lines() if line.get_label() == "saturation"]) == 2
        lo, hi = ax.get_ylim()
        assert lo <= -2.0 and hi >= 2.0
    assert [t.get_text() for t in saturated.legends[0].get_texts()] == ["input", "saturation"]


def test_estimation_errors_are_scaled_to_the_error(rng):
    fig = plotting.plot_estimation_errors(synthetic_result(rng))
    lo, hi = fig.axes[0].get_ylim()
    assert hi < 0.1  # error ~0.01 m, the 3-sigma band 1.9 m
    assert any("off scale" in text.get_text() for text in fig.axes[0].texts)


def _drawn_tick_label_boxes(fig, axis) -> list:
    """Window extents of ``axis``'s tick labels as drawn (a 3D axis places them only while drawing)."""
    from matplotlib.text import Text
    wanted = {id(label) for label in axis.get_ticklabels()}
    boxes = []
    original = Text.draw

    def draw(text, renderer):
        original(text, renderer)
        if id(text) in wanted and text.get_visible() and text.get_text():
            boxes.append(text.get_window_extent(renderer))

    Text.draw = draw
    try:
        fig.canvas.draw()
    finally:
        Text.draw = original
    return boxes


def test_3d_tick_labels_do_not_overlap(rng, formation_run):
    for fig in (plotting.plot_3d(synthetic_result(rng)), plotting.plot_formation_3d(formation_run)):
        ax = fig.axes[0]
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            boxes = _drawn_tick_label_boxes(fig, axis)
            assert len(boxes) >= 2
            assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:]), \
                [label.get_text() for label in axis.get_ticklabels()]


def test_formation_snapshots_and_desired_positions_are_in_the_legend(formation_run):
    labels = [t.get_text() for t in plotting.plot_formation_3d(formation_run).legends[0].get_texts()]
    assert labels[:3] == ["L", "F1", "F2"] and labels[3].startswith("formation at t = 0, ")
    top = plotting.plot_formation_top_view(formation_run)
    labels = [t.get_text() for t in top.legends[0].get_texts()]
    assert any(label.startswith("desired follower position") for label in labels)
    earth, body = top.axes
    assert earth.get_aspect() == 1.0 and body.get_aspect() == 1.0
    assert "body frame" in body.get_xlabel()
    with pytest.raises(ValueError, match="plane must be one of"):
        plotting.plot_formation_plane(formation_run, plane="zz")


def test_fault_shading_joins_the_figure_legend(rng):
    result = synthetic_result(rng)
    fig = plotting.plot_tracking(result)
    flags = (result.t > 5) & (result.t < 6)
    plotting.mark_faults(fig, result.t, flags, label="GPS lost")
    assert len(fig.legends) == 1
    assert "GPS lost" in [t.get_text() for t in fig.legends[0].get_texts()]
