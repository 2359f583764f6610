"""The notebooks' interactive explorers, without a browser: a control change reruns the short closed loop and
redraws the displayed image; bad settings are reported in the status line; outside a kernel nothing is shown."""
import base64

import matplotlib.pyplot as plt
import pytest

from quadlib.reproduction import figure_output, interactive, plotting


@pytest.fixture(autouse=True)
def style():
    plotting.use_style()
    yield
    plt.close("all")


class FakeHandle:
    def __init__(self):
        self.updates = []

    def update(self, data, **kwargs):
        self.updates.append((data, kwargs))


@pytest.fixture
def fake_kernel(monkeypatch):
    """Inside a 'kernel': record displays; display_id requests get a FakeHandle."""
    import IPython.display
    shown = []

    def display(*objs, display_id=None, **kwargs):
        shown.append((objs, display_id, kwargs))
        return FakeHandle() if display_id else None

    monkeypatch.setattr(figure_output, "in_kernel", lambda: True)
    monkeypatch.setattr(IPython.display, "display", display)
    return shown


def counting_explorer():
    """An explorer over a trivial 'simulation' (a line of slope a) that counts its runs."""
    import ipywidgets as widgets
    calls = []

    def simulate(values):
        if values["slope"] < 0:
            raise ValueError(f"slope must be >= 0, got {values['slope']}")
        calls.append(dict(values))
        return values["slope"]

    def draw(slope, values):
        fig, ax = plt.subplots(figsize=(2, 2))
        ax.plot([0, 1], [0, slope])
        return fig

    explorer = interactive.Explorer({"slope": widgets.FloatSlider(value=1.0, min=-5, max=5)}, simulate, draw,
                                    lambda slope, values: f"slope {slope:g}")
    return explorer, calls


def test_a_control_change_reruns_and_redraws(fake_kernel):
    explorer, calls = counting_explorer()
    assert explorer.runs == 1 and calls == [{"slope": 1.0}]
    explorer.show()
    (widget,), _, _ = fake_kernel[0]
    (data,), display_id, kwargs = fake_kernel[1]
    assert display_id is True
    assert widget._repr_mimebundle_()["text/plain"] == ("[interactive figure: interactive in JupyterLab; the figure "
                                                        "shows the initial settings]")  # a static report's text
    assert base64.b64decode(data["image/png"]) == explorer.png
    first = explorer.png
    explorer.controls["slope"].value = 3.0  # what a user's drag does: the observer reruns
    assert explorer.runs == 2 and calls[-1] == {"slope": 3.0} and explorer.result == 3.0
    assert explorer.png != first
    assert len(explorer._handle.updates) == 1
    data, kwargs = explorer._handle.updates[0]
    assert base64.b64decode(data["image/png"]) == explorer.png and kwargs["raw"] is True
    assert "slope 3" in explorer.status.value
    assert plt.get_fignums() == []


def test_update_sets_controls_and_runs_once():
    explorer, calls = counting_explorer()
    explorer.update(slope=2.0)
    assert explorer.controls["slope"].value == 2.0 and explorer.runs == 2 and len(calls) == 2
    with pytest.raises(ValueError, match=r"unknown control\(s\) \['slop'\]"):
        explorer.update(slop=1.0)


def test_rejected_settings_show_in_the_status_and_keep_the_figure():
    explorer, _ = counting_explorer()
    before = explorer.png
    assert explorer.update(slope=-1.0) is None
    assert "slope must be &gt;= 0, got -1.0" in explorer.status.value
    assert explorer.png == before and explorer.runs == 1 and explorer.error.startswith("ValueError")


def test_outside_a_kernel_show_displays_nothing(monkeypatch):
    import IPython.display
    shown = []
    monkeypatch.setattr(IPython.display, "display", lambda *a, **k: shown.append(a))
    explorer, _ = counting_explorer()
    explorer.show()
    assert shown == [] and explorer._handle is None


def test_nmpc_explorer_reruns_with_the_new_horizon_backend_and_weights():
    explorer = interactive.nmpc_explorer(horizon=5, backend="rti", t_final=0.5)
    assert explorer.result.meta["horizon"] == 5
    first = explorer.png
    explorer.controls["horizon"].value = 10
    assert explorer.runs == 2 and explorer.result.meta["horizon"] == 10 and explorer.png != first
    explorer.update(backend="sqp", r_scale=10.0)
    assert explorer.result.meta["backend"] == "sqp" and explorer.runs == 3
    assert "N = 10, sqp, R scale 10" in explorer.status.value


def test_formation_explorer_reruns_with_new_offsets_and_reports_invalid_ones():
    explorer = interactive.formation_explorer(horizon=5, t_final=0.5)
    assert explorer.result.meta["follower_reference"] == "prediction"
    explorer.update(controller="pd", f1_x=-1.0, f1_y=-3.0)
    assert explorer.result.meta["controllers"] == ["pd", "pd", "pd"]
    assert explorer.result.meta["offsets"][0] == [-1.0, -3.0]
    assert explorer.controls["reference"].disabled
    runs = explorer.runs
    assert explorer.update(f1_x=0.0, f1_y=0.0) is None  # a follower on the leader's spot
    assert "FormationGeometry.offsets[0]" in explorer.status.value and explorer.runs == runs
    explorer.update(controller="nmpc", reference="naive", f1_x=-2.0, f1_y=-2.0)
    assert explorer.result.meta["follower_reference"] == "naive" and not explorer.controls["reference"].disabled
