"""The figures' one style, their axis labels, and how a figure leaves the process: files and inline display.

Every figure a notebook makes goes through :func:`show_and_save` (thesis figures: PNG + vector PDF under
``figures/``, then displayed inline and closed) or :func:`show` (figures that are not saved).  The inline
display does not depend on the kernel's Matplotlib backend: the figure is rendered to PNG here and handed
to ``IPython.display`` as an image, so it appears in JupyterLab, in papermill's executed notebook and in
the nbconvert HTML even when ``MPLBACKEND=Agg``.  Outside a Jupyter kernel (scripts, tests) nothing is
displayed.  Closing every figure after display keeps Matplotlib's open-figure count at zero.

Files are byte-identical across reruns: no PNG ``Software`` tag, no PDF creation date/producer, and a
fixed SVG hash salt (``svg.hashsalt``) and no SVG date should an SVG be written.
"""
from __future__ import annotations

import base64
import io
import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from quadlib.core.io import atomic_write_bytes
from quadlib.vehicle.model import INPUT_UNITS, N_INPUTS, N_STATES, STATE_UNITS

log = logging.getLogger(__name__)

#: Resolution of the saved PNGs [dots per inch]; the inline display shows them at half size (sharp on HiDPI).
PNG_DPI = 200
#: Resolution the inline display is sized for (a PNG of ``PNG_DPI`` is shown at ``DISPLAY_DPI / PNG_DPI``).
DISPLAY_DPI = 100
#: Vector formats :func:`save_figure` can write, with the metadata that would change from run to run removed.
VECTOR_METADATA = {
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
    "svg": {"Date": None, "Creator": None},
}
STYLE = {
    "figure.dpi": DISPLAY_DPI,
    "savefig.dpi": PNG_DPI,
    "savefig.bbox": "tight",
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.formatter.limits": (-3, 4),
    "mathtext.fontset": "dejavusans",
    "lines.linewidth": 1.2,
    "legend.fontsize": 8,
    "legend.frameon": False,
    "pdf.fonttype": 42,
    "svg.fonttype": "path",
    "svg.hashsalt": "quadlib",
}

# --- labels: mathematical symbols and units ---------------------------------------------------------------
#: Mathtext symbols of the states, order of (3.24).
STATE_SYMBOLS = ("x", "y", "z", r"\dot x", r"\dot y", r"\dot z", r"\phi", r"\theta", r"\psi", "p", "q", "r")
#: Mathtext symbols of the inputs, order of (3.25).
INPUT_SYMBOLS = ("T", r"M_\phi", r"M_\theta", r"M_\psi")
TIME_LABEL = r"$t$ [s]"
assert len(STATE_SYMBOLS) == N_STATES and len(INPUT_SYMBOLS) == N_INPUTS


def state_label(index: int, template: str = "{}") -> str:
    """Axis label of state ``index`` with its unit, e.g. ``'$\\dot x$ [m/s]'``; ``template`` decorates the
    symbol (``'e_{{{}}}'`` -> ``'$e_{x}$ [m]'``, ``'\\hat{{{0}}} - {0}'`` -> ``'$\\hat{x} - x$ [m]'``)."""
    return f"${template.format(STATE_SYMBOLS[index])}$ [{STATE_UNITS[index]}]"


def input_label(index: int) -> str:
    """Axis label of input ``index`` with its unit, e.g. ``'$M_\\phi$ [N m]'``."""
    return f"${INPUT_SYMBOLS[index]}$ [{INPUT_UNITS[index]}]"


def use_style() -> None:
    """Apply the project's Matplotlib style (``notebook.setup`` calls it once per notebook)."""
    plt.rcParams.update(STYLE)


# --- file names ----------------------------------------------------------------------------------------------

def figure_stem(number: str) -> str:
    """File stem of a figure: ``'4.6' -> 'fig_4_6'``, ``'nb02_ga_history' -> 'fig_nb02_ga_history'``."""
    if not isinstance(number, str) or not number or any(c in number for c in "/\\ "):
        raise ValueError(f"figure number must be a non-empty string without '/', '\\' or spaces, got {number!r}")
    return "fig_" + number.replace(".", "_")


def figure_name(number: str) -> str:
    """PNG file name of a figure: ``'4.6' -> 'fig_4_6.png'``."""
    return figure_stem(number) + ".png"


@dataclass(frozen=True)
class FigureFiles:
    """The files :func:`save_figure` wrote: the PNG and the vector copy."""

    png: Path
    vector: Path


def render(fig, fmt: str = "png") -> bytes:
    """``fig`` rendered to bytes in ``fmt`` (``'png'`` at :data:`PNG_DPI`, ``'pdf'`` or ``'svg'``), with the
    metadata that changes between runs stripped."""
    metadata = {"png": {"Software": None}, **VECTOR_METADATA}
    if fmt not in metadata:
        raise ValueError(f"figure format must be one of {sorted(metadata)}, got {fmt!r}")
    buffer = io.BytesIO()
    with plt.rc_context({"svg.hashsalt": STYLE["svg.hashsalt"]}):
        fig.savefig(buffer, format=fmt, dpi=PNG_DPI, metadata=metadata[fmt], bbox_inches="tight")
    return buffer.getvalue()


def save_figure(fig, number: str, figures_dir: str | Path, vector: str = "pdf") -> FigureFiles:
    """Save ``fig`` as ``figures_dir/fig_<number>.png`` (:data:`PNG_DPI`) and ``.pdf`` (or ``.svg``), both
    free of run-dependent metadata so reruns are byte-identical.  The figure stays open."""
    if vector not in VECTOR_METADATA:
        raise ValueError(f"vector must be one of {sorted(VECTOR_METADATA)}, got {vector!r}")
    folder = Path(figures_dir)
    folder.mkdir(parents=True, exist_ok=True)
    stem = figure_stem(number)
    files = FigureFiles(folder / f"{stem}.png", folder / f"{stem}.{vector}")
    atomic_write_bytes(files.png, render(fig, "png"))
    atomic_write_bytes(files.vector, render(fig, vector))
    log.info("saved %s and %s", files.png, files.vector.name)
    return files


# --- inline display ------------------------------------------------------------------------------------------

def in_kernel() -> bool:
    """True inside a Jupyter kernel (JupyterLab, papermill, nbconvert --execute), where display reaches a
    notebook; False in scripts, tests and the terminal IPython."""
    try:
        from IPython import get_ipython
    except ImportError:  # pragma: no cover - IPython is pinned
        return False
    shell = get_ipython()
    return shell is not None and getattr(shell, "kernel", None) is not None


def png_size(png: bytes) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's IHDR chunk."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG image (bad signature)")
    return struct.unpack(">II", png[16:24])


def image_bundle(png: bytes, label: str, figure: str | None = None) -> tuple[dict, dict]:
    """The (data, metadata) display bundle of a PNG: shown at :data:`DISPLAY_DPI`, ``label`` as its text
    form, and (for a saved figure) ``metadata['quadlib_figure']`` = the figure's file stem."""
    width, height = png_size(png)
    scale = DISPLAY_DPI / PNG_DPI
    data = {"image/png": base64.b64encode(png).decode("ascii"), "text/plain": label}
    metadata = {"image/png": {"width": round(width * scale), "height": round(height * scale)}}
    if figure is not None:
        metadata["quadlib_figure"] = figure
    return data, metadata


def display_png(png: bytes, label: str, figure: str | None = None, display_id: bool = False):
    """Display PNG bytes in the notebook (nothing outside a kernel); returns the display handle if
    ``display_id`` (for later ``handle.update(...)``), else None."""
    if not in_kernel():
        return None
    from IPython.display import display

    data, metadata = image_bundle(png, label, figure)
    return display(data, raw=True, metadata=metadata, display_id=True if display_id else None)


def show(fig, label: str = "figure") -> None:
    """Display ``fig`` inline (as a PNG, whatever the backend) when in a kernel, then close it."""
    try:
        if in_kernel():
            display_png(render(fig, "png"), label)
    finally:
        plt.close(fig)


def show_and_save(fig, number: str, figures_dir: str | Path, vector: str = "pdf") -> None:
    """Save ``fig`` (:func:`save_figure`), display the saved PNG inline in a kernel, and close the figure.

    Returns None so that a notebook cell ending with this call prints nothing else.
    """
    try:
        files = save_figure(fig, number, figures_dir, vector)
        display_png(files.png.read_bytes(), f"Figure {number} ({files.png.name})", figure_stem(number))
    finally:
        plt.close(fig)


# --- noisy references ----------------------------------------------------------------------------------------

#: A signal is noisy when the median |second difference| exceeds this multiple of the median |first
#: difference|: white noise gives sqrt(3) = 1.73, a smooth course sampled at dt about omega dt (0.01 for the
#: helix), a reference built from EKF estimates 1.3-1.7 (the followers' of chapter 5).
NOISY_ROUGHNESS = 1.0


def is_noisy(signal) -> bool:
    """Whether ``signal`` (1-D samples) is dominated by sample-to-sample noise rather than a smooth course.

    Roughness = median |second difference| / median |first difference| (:data:`NOISY_ROUGHNESS`); medians
    ignore the few samples of a step.  A signal whose range is at round-off level (a constant) is not noisy.
    """
    y = np.asarray(signal, dtype=float)
    y = y[np.isfinite(y)]
    if y.size < 8 or np.ptp(y) <= 1e-9 * max(1.0, float(np.abs(y).max())):
        return False
    step = np.median(np.abs(np.diff(y)))
    if step == 0.0:
        return False
    return bool(np.median(np.abs(np.diff(y, 2))) > NOISY_ROUGHNESS * step)
