"""``reports/index.html``: every notebook's report, its one-line summary, when and how it ran, and thumbnails.

The index is rebuilt after every run from the run manifest (``reports/manifest.json``, one entry per notebook,
kept across runs), so that ``reproduce --only 06`` still lists all six reports.  The thumbnails are made from
the figures each notebook saved (as the pipeline recorded them) and are embedded, so the index opens offline.
"""
from __future__ import annotations

import base64
import html
import io
import json
import logging
import re
from pathlib import Path

from quadlib.core.io import atomic_write_text

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
#: Largest thumbnail, in pixels (width, height).
THUMBNAIL_SIZE = (240, 180)

_STYLE = """
body { font-family: "DejaVu Sans", Arial, sans-serif; margin: 2em auto; max-width: 70em; color: #222; }
li.notebook { list-style: none; margin: 0 0 1.5em 0; padding: 0.8em; border: 1px solid #ddd; border-radius: 6px; }
li.notebook h2 { font-size: 1.15em; margin: 0 0 0.3em 0; }
.run { color: #555; font-size: 0.9em; margin: 0.3em 0; }
.missing { color: #a33; }
.thumbnails { display: flex; flex-wrap: wrap; gap: 6px; margin-top: 0.5em; }
.thumbnails figure { margin: 0; text-align: center; font-size: 0.75em; color: #555; }
.thumbnails img { border: 1px solid #eee; display: block; }
"""


def read_manifest(reports_dir: str | Path) -> dict:
    """The run manifest (``{}`` if there is none yet, or if it is unreadable: it is rebuilt by the next run)."""
    path = Path(reports_dir) / MANIFEST_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def record_runs(reports_dir: str | Path, entries: dict[str, dict]) -> Path:
    """Merge ``{notebook: entry}`` into the manifest (other notebooks' entries are kept)."""
    manifest = read_manifest(reports_dir)
    manifest.update(entries)
    return atomic_write_text(Path(reports_dir) / MANIFEST_NAME, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def _pngs(paths: list[str]) -> list[str]:
    """The PNG files among ``paths`` (one per figure; vector copies are not counted again)."""
    return [p for p in paths if p.endswith(".png")]


def _natural(name: str) -> list:
    """Sort key putting fig_5_4 before fig_5_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def thumbnail_data_uri(png: Path) -> str:
    """A small PNG of ``png`` (128 colours) as a ``data:`` URI."""
    from PIL import Image

    with Image.open(png) as image:
        image.thumbnail(THUMBNAIL_SIZE)
        buffer = io.BytesIO()
        image.convert("RGB").quantize(colors=128).save(buffer, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _entry_html(name: str, summary: str, expected_figures: tuple[str, ...], entry: dict | None,
                reports_dir: Path, output_root: Path) -> str:
    report = reports_dir / f"{name}.html"
    title = html.escape(name)
    if report.exists():
        heading = f'<a href="{html.escape(report.name)}">{title}</a>'
    else:
        heading = f'{title} <span class="missing">(no report yet: <code>quadlib reproduce --only {name[:2]}</code>)</span>'
    parts = [f'<li class="notebook" id="{title}"><h2>{heading}</h2><div class="summary">{html.escape(summary)}</div>']
    if entry:
        mode = "quick (smoke) mode" if entry.get("quick") else "full mode"
        parts.append(f'<div class="run">Ran {html.escape(str(entry.get("finished", "")))} in {mode}, '
                     f'{float(entry.get("seconds", 0.0)):.1f} s; {len(_pngs(entry.get("figures", [])))} figure(s), '
                     f'{len(entry.get("results", []))} results file(s).</div>')
    figures = _pngs(entry.get("figures", [])) if entry else [f"figures/{f}" for f in expected_figures]
    thumbs = []
    for rel in sorted(figures, key=_natural):
        png = output_root / rel  # "figures/...", as the pipeline recorded it
        if not png.is_file():
            continue
        alt = html.escape(png.stem)
        try:
            uri = thumbnail_data_uri(png)
        except (OSError, ValueError) as exc:  # a broken PNG is listed, not hidden, and does not stop the index
            logger.warning("no thumbnail for %s: %s", png, exc)
            thumbs.append(f'<figure class="missing">{alt}<br>(unreadable image)</figure>')
            continue
        thumbs.append(f'<figure><a href="{html.escape(report.name)}"><img src="{uri}" '
                      f'alt="{alt}" title="{alt}"></a><figcaption>{alt}</figcaption></figure>')
    if thumbs:
        parts.append(f'<div class="thumbnails">{"".join(thumbs)}</div>')
    parts.append("</li>")
    return "".join(parts)


def write_index(reports_dir: str | Path, output_root: str | Path, notebooks) -> Path:
    """Write ``reports_dir/index.html`` listing every notebook in ``notebooks`` (``NotebookSpec``-like objects
    with ``name``, ``summary``, ``figures``), whether or not this run executed it."""
    reports_dir, output_root = Path(reports_dir), Path(output_root)
    manifest = read_manifest(reports_dir)
    items = "\n".join(_entry_html(nb.name, nb.summary, nb.figures, manifest.get(nb.name), reports_dir, output_root)
                      for nb in notebooks)
    text = (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>quadlib reports</title>"
            f"<style>{_STYLE}</style></head><body>\n<h1>quadlib: reproduction reports</h1>\n"
            f"<p>Every notebook executed, as a self-contained report that opens offline. Figures are in "
            f"<code>{html.escape(str(output_root / 'figures'))}</code>, tables in "
            f"<code>{html.escape(str(output_root / 'results'))}</code>; the side-by-side comparison with "
            f"the thesis is <code>results/reproduction.md</code>.</p>\n<ul>\n{items}\n</ul>\n</body></html>\n")
    return atomic_write_text(reports_dir / "index.html", text)
