"""Executed notebooks to HTML reports that open offline: nothing is fetched from the network.

* Images are embedded (``data:`` URIs).
* Equations are typeset by MathJax 2 from a local copy written beside the reports (``<reports>/mathjax/``,
  copied from the pinned ``jupyter-server-mathjax`` package); the template asks only for the configuration
  files and fonts that copy holds (:data:`MATHJAX_CONFIG`, STIX-Web web fonts).
* No require.js, no widget manager, no mermaid loader: the template ``templates/quadlib_offline`` drops them.
  Widgets saved with the notebook (tqdm progress bars) are rendered as static HTML from their saved state.
* matplotlib's ``to_jshtml`` animations ask for Font Awesome from a CDN: the link is removed and the
  template draws the same control icons with CSS.

:func:`external_loads` lists what a page would still fetch from outside; :func:`to_html` refuses to write
a report that has any.
"""
from __future__ import annotations

import html
import re
import shutil
import tempfile
from html.parser import HTMLParser
from pathlib import Path

from quadlib.core.io import atomic_write_text
from quadlib.reproduction.publish import make_world_readable

TEMPLATES_DIR = Path(__file__).resolve().parent / "templates"
TEMPLATE_NAME = "quadlib_offline"
#: Folder (inside the reports folder) holding the local MathJax copy.
MATHJAX_DIRNAME = "mathjax"
#: MathJax combined configurations the template loads; each must exist as ``config/<name>.js`` in the copy.
MATHJAX_CONFIG = ("TeX-AMS-MML_HTMLorMML-full", "Safe")
MATHJAX_URL = f"{MATHJAX_DIRNAME}/MathJax.js?config={','.join(MATHJAX_CONFIG)}"
_VERSION_FILE = "QUADLIB_SOURCE"

WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
WIDGET_STATE = "application/vnd.jupyter.widget-state+json"
_FONT_AWESOME_LINK = re.compile(r"<link[^>]*font-awesome[^>]*>\s*", re.IGNORECASE)


def mathjax_source() -> Path:
    """The MathJax 2 tree shipped by the pinned ``jupyter-server-mathjax`` package."""
    import jupyter_server_mathjax

    return Path(jupyter_server_mathjax.__file__).resolve().parent / "static"


def install_mathjax(reports_dir: str | Path) -> Path:
    """Copy MathJax into ``reports_dir/mathjax`` (files 0644, folders 0755) unless the same copy is there."""
    from importlib.metadata import version

    reports_dir = Path(reports_dir)
    target = reports_dir / MATHJAX_DIRNAME
    stamp = f"jupyter-server-mathjax {version('jupyter-server-mathjax')}\n"
    marker = target / _VERSION_FILE
    if marker.is_file() and marker.read_text(encoding="utf-8") == stamp:
        return target
    source = mathjax_source()
    missing = [name for name in MATHJAX_CONFIG if not (source / "config" / f"{name}.js").is_file()]
    if missing:
        raise RuntimeError(f"the MathJax copy in {source} lacks the configuration(s) {missing} the reports ask for")
    reports_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".mathjax-", dir=reports_dir))
    try:
        shutil.copytree(source, staging / MATHJAX_DIRNAME)
        atomic_write_text(staging / MATHJAX_DIRNAME / _VERSION_FILE, stamp)
        make_world_readable(staging / MATHJAX_DIRNAME)
        if target.exists():
            old = staging / "old"
            target.rename(old)
        (staging / MATHJAX_DIRNAME).rename(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


# --- widgets saved with the notebook, as static HTML -----------------------------------------------------

def _widget_html(model_id: str, models: dict, depth: int = 0) -> str | None:
    """Static HTML for a saved widget tree made only of containers, text and progress bars (what tqdm shows),
    else None: controls keep the output's text form, which says what they are."""
    model = models.get(model_id)
    if model is None or depth > 20:
        return None
    name, state = model.get("model_name", ""), model.get("state", {})
    if name in ("HBoxModel", "VBoxModel", "BoxModel"):
        parts = [_widget_html(str(child).removeprefix("IPY_MODEL_"), models, depth + 1)
                 for child in state.get("children", [])]
        if not parts or any(part is None for part in parts):
            return None
        css = "quadlib-widget-vbox" if name == "VBoxModel" else "quadlib-widget-box"
        return f'<div class="{css}">{"".join(parts)}</div>'
    if name in ("HTMLModel", "HTMLMathModel"):
        return f"<span>{state.get('value', '')}</span>"  # the widget's value is HTML by definition
    if name == "LabelModel":
        return f"<span>{html.escape(str(state.get('value', '')))}</span>"
    if name in ("FloatProgressModel", "IntProgressModel"):
        lo, hi, value = state.get("min", 0), state.get("max", 100), state.get("value", 0)
        return (f"<span>{html.escape(str(state.get('description', '')))}</span><progress "
                f"max='{float(hi) - float(lo)}' value='{float(value) - float(lo)}'></progress>")
    return None


def render_widgets_static(nb) -> int:
    """Replace every widget output by static HTML built from the notebook's saved widget state (progress
    bars), or else by the output's own text form.

    The widget state is removed from the notebook's metadata afterwards (it would otherwise make the
    template load a widget manager from a CDN).  Returns the number of outputs rendered as HTML.
    """
    models = nb.metadata.get("widgets", {}).get(WIDGET_STATE, {}).get("state", {})
    rendered = 0
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            data = output.get("data", {})
            if WIDGET_VIEW not in data:
                continue
            static = _widget_html(data[WIDGET_VIEW].get("model_id", ""), models)
            del data[WIDGET_VIEW]
            if static is not None:
                data["text/html"] = f'<div class="quadlib-widget">{static}</div>'
                rendered += 1
    nb.metadata.pop("widgets", None)
    return rendered


def drop_font_awesome(nb) -> None:
    """Remove the Font Awesome CDN link matplotlib's animations put in their HTML (the template has icons)."""
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            data = output.get("data", {})
            if "text/html" in data:
                text = data["text/html"]
                text = "".join(text) if isinstance(text, list) else text
                data["text/html"] = _FONT_AWESOME_LINK.sub("", text)


# --- what a page would fetch from outside ----------------------------------------------------------------

#: Tags whose attribute makes the browser fetch something (an <a href> is a link a person may follow: no fetch).
_LOADING_ATTRIBUTES = {"script": ("src",), "link": ("href",), "img": ("src", "srcset"), "iframe": ("src",),
                       "source": ("src", "srcset"), "video": ("src", "poster"), "audio": ("src",),
                       "embed": ("src",), "object": ("data",), "input": ("src",)}
_REMOTE = re.compile(r"^\s*(?:[a-z][a-z0-9+.-]*:)?//", re.IGNORECASE)
_CSS_REMOTE = re.compile(r"""(?:url\(\s*['"]?|@import\s+['"])\s*((?:https?:)?//[^'")\s]+)""", re.IGNORECASE)
_JS_IMPORT_REMOTE = re.compile(r"""import\(\s*['"]((?:https?:)?//[^'"]+)""", re.IGNORECASE)


class _LoadCollector(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.loads: list[str] = []
        self._in = None

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if value and name in _LOADING_ATTRIBUTES.get(tag, ()) and _REMOTE.match(value):
                if not value.lower().lstrip().startswith(("file:", "data:")):
                    self.loads.append(f"<{tag} {name}={value[:120]}>")
            if value and name == "style":
                self.loads += [f"style url {m}" for m in _CSS_REMOTE.findall(value)]
        self._in = tag if tag in ("style", "script") else None

    def handle_endtag(self, tag):
        self._in = None

    def handle_data(self, data):
        if self._in == "style":
            self.loads += [f"<style> {m}" for m in _CSS_REMOTE.findall(data)]
        elif self._in == "script":
            self.loads += [f"<script> import {m}" for m in _JS_IMPORT_REMOTE.findall(data)]


def external_loads(page: str) -> list[str]:
    """Everything ``page`` would fetch from another machine (script/link/img/... sources, CSS urls, imports)."""
    collector = _LoadCollector()
    collector.feed(page)
    collector.close()
    return collector.loads


# --- the export ------------------------------------------------------------------------------------------

def notebook_to_html(nb) -> str:
    """The offline HTML of an executed notebook node (modified in place: widgets rendered, CDN links dropped)."""
    from nbconvert import HTMLExporter

    render_widgets_static(nb)
    drop_font_awesome(nb)
    exporter = HTMLExporter(template_name=TEMPLATE_NAME, extra_template_basedirs=[str(TEMPLATES_DIR)],
                            embed_images=True)
    body, _ = exporter.from_notebook_node(nb, resources={"quadlib_mathjax_url": MATHJAX_URL})
    return body


def to_html(executed: str | Path) -> Path:
    """Write ``<executed>.html`` (offline, self-contained but for ``mathjax/`` beside it, installed here).

    Raises ``RuntimeError`` naming what a report would still load from the network.
    """
    import nbformat

    executed = Path(executed)
    nb = nbformat.read(str(executed), as_version=4)
    body = notebook_to_html(nb)
    remote = external_loads(body)
    if remote:
        raise RuntimeError(f"report {executed.with_suffix('.html').name} would load from the network: {remote[:5]}")
    install_mathjax(executed.parent)
    return atomic_write_text(executed.with_suffix(".html"), body)


def mathjax_configs_requested(page: str) -> list[str]:
    """The MathJax configuration names a page's ``MathJax.js?config=...`` script asks for."""
    match = re.search(r"MathJax\.js\?config=([^\"'&]+)", page)
    return match.group(1).split(",") if match else []

