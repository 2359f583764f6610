"""Real-browser test: headless Chromium (Debian's ``chromium``) opens ``index.html`` and every report from
``file://`` with name resolution blocked and every non-local request aborted, and checks what a reader sees:
no request leaves the machine, no console error, every figure the notebook saved is shown as an image of
non-zero size in a cell output, every equation is typeset (no raw ``$...$`` left), the formation
animation advances when its play button is clicked.  Screenshots for a person: ``reports/screenshots/``.

The reports are those of the quick-mode pipeline run the notebook smoke tests share (``quick_run``); a tiny
notebook made here checks the same machinery independently of the thesis notebooks, and doctored copies of
a report prove that the checks fail when a figure or an equation goes missing.
"""
from __future__ import annotations

import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from quadlib.core.paths import REPORTS_DIR
from quadlib.reproduction.index_page import read_manifest
from quadlib.reproduction.offline_html import MATHJAX_DIRNAME, install_mathjax, to_html
from quadlib.reproduction.pipeline import available_notebooks, run_notebook

NOTEBOOKS = available_notebooks()
SCREENSHOTS = REPORTS_DIR / "screenshots"
LOCAL_SCHEMES = ("file:", "data:", "about:", "blob:")
#: How long MathJax may take to typeset a page (a 4 MB report on a loaded 2-core machine), in ms.
TYPESET_TIMEOUT_MS = 120_000

#: Text nodes a reader sees in rendered markdown and outputs, outside code and outside typeset math.
_VISIBLE_TEXT_JS = """() => {
  const skip = el => el.closest('pre, code, script, style, textarea, .MathJax, .MathJax_Display, .MathJax_Preview,'
                                + ' .jp-Editor, .highlight');
  const roots = document.querySelectorAll('.jp-RenderedMarkdown, .jp-RenderedHTMLCommon, .jp-OutputArea-output');
  const out = [];
  roots.forEach(root => {
    const walker = document.createTreeWalker(root, NodeFilter.SHOW_TEXT);
    for (let n = walker.nextNode(); n; n = walker.nextNode()) {
      if (!skip(n.parentElement)) out.push(n.textContent);
    }
  });
  return out.join('\\n');
}"""
_OUTPUT_IMAGES_JS = """() => Array.from(document.querySelectorAll('.jp-OutputArea-output img')).map(img => {
  const r = img.getBoundingClientRect();
  return {w: r.width, h: r.height, nw: img.naturalWidth, nh: img.naturalHeight, complete: img.complete};
})"""
_MATHJAX_IDLE_JS = """() => !window.MathJax || (MathJax.isReady === true && MathJax.Hub.queue.pending === 0
                                               && !MathJax.Hub.queue.running)"""
_RAW_MATH = re.compile(r"\$\$.+?\$\$|\$[^$\s][^$]*?\$|\\\(.+?\\\)|\\\[.+?\\\]", re.S)


@dataclass
class PageCheck:
    """What a headless browser saw on one page."""

    url: str
    outside_requests: list[str] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    failed_requests: list[str] = field(default_factory=list)
    output_images: list[dict] = field(default_factory=list)
    typeset: int = 0
    raw_math: list[str] = field(default_factory=list)
    animations: list[tuple[int, int]] = field(default_factory=list)  # slider value before, after play

    @property
    def rendered_images(self) -> int:
        return sum(1 for i in self.output_images if i["complete"] and i["nw"] > 0 and i["w"] > 0 and i["h"] > 0)

    def problems(self, expected_figures: int = 0, expect_math: bool = False, expect_animation: bool = False):
        found = []
        if self.outside_requests:
            found.append(f"requests leaving the machine: {self.outside_requests[:5]}")
        if self.console_errors:
            found.append(f"console errors: {self.console_errors[:5]}")
        if self.failed_requests:
            found.append(f"failed requests: {self.failed_requests[:5]}")
        if self.rendered_images < expected_figures:
            found.append(f"{self.rendered_images} images of non-zero size in cell outputs, "
                         f"the notebook saved {expected_figures} figures")
        if self.raw_math:
            found.append(f"untypeset math: {self.raw_math[:5]}")
        if expect_math and not self.typeset:
            found.append("no typeset equation on the page")
        if expect_animation and not self.animations:
            found.append("no animation found")
        found += [f"animation did not advance after Play (frame {a} -> {b})" for a, b in self.animations if b <= a]
        return found


def check_page(browser, path: Path, screenshot: Path | None = None) -> PageCheck:
    """Open ``path`` from file:// in a fresh context; every request not to a local scheme is aborted."""
    result = PageCheck(url=path.as_uri())
    context = browser.new_context(viewport={"width": 1280, "height": 1000})

    def route(route_, request):
        if request.url.startswith(LOCAL_SCHEMES):
            route_.continue_()
        else:
            result.outside_requests.append(request.url)
            route_.abort()

    context.route("**/*", route)
    page = context.new_page()
    page.on("console", lambda msg: result.console_errors.append(msg.text) if msg.type == "error" else None)
    page.on("pageerror", lambda exc: result.console_errors.append(f"uncaught: {exc}"))
    page.on("request", lambda req: None if req.url.startswith(LOCAL_SCHEMES)
            or req.url in result.outside_requests else result.outside_requests.append(req.url))
    page.on("requestfailed", lambda req: result.failed_requests.append(f"{req.url[:150]}: {req.failure}")
            if req.url.startswith("file:") else None)
    try:
        page.goto(result.url, wait_until="load")
        page.wait_for_function(_MATHJAX_IDLE_JS, timeout=TYPESET_TIMEOUT_MS)
        result.typeset = page.evaluate("() => document.querySelectorAll('.MathJax, .MathJax_Display').length")
        result.raw_math = [m[:80] for m in _RAW_MATH.findall(page.evaluate(_VISIBLE_TEXT_JS))]
        result.output_images = page.evaluate(_OUTPUT_IMAGES_JS)
        for animation in page.locator(".animation").all():
            slider = animation.locator("input.anim-slider")
            page.wait_for_function("el => typeof el.max !== 'undefined' && +el.max > 0", arg=slider.element_handle())
            before = int(slider.input_value())
            animation.scroll_into_view_if_needed()
            animation.locator("button[title='Play']").click()
            page.wait_for_function("([el, v]) => +el.value > v", arg=[slider.element_handle(), before], timeout=10_000)
            after = int(slider.input_value())
            animation.locator("button[title='Pause']").click()
            result.animations.append((before, after))
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.evaluate("() => window.scrollTo(0, 0)")
            page.screenshot(path=str(screenshot), full_page=screenshot.stem == "index")
    except Exception as exc:  # a timeout is a finding about the page, reported with the others
        result.console_errors.append(f"{type(exc).__name__}: {str(exc).splitlines()[0]}")
    finally:
        context.close()
    return result


@pytest.fixture(scope="session")
def browser():
    """Headless Debian chromium driven by Playwright (Playwright's own browser download is never used)."""
    executable = shutil.which("chromium")
    if executable is None:
        pytest.fail("the browser test needs Debian's chromium: `apt-get install chromium` (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=executable, headless=True,
                                        args=["--host-resolver-rules=MAP * ~NOTFOUND", "--no-first-run"])
        except Exception as exc:  # noqa: BLE001 (the reason is in the message)
            pytest.fail(f"{executable} could not start headless: {str(exc).splitlines()[0]}")
        yield browser
        browser.close()


def _saved_pngs(reports_dir: Path, name: str) -> list[str]:
    return [f for f in read_manifest(reports_dir).get(name, {}).get("figures", []) if f.endswith(".png")]


def _markdown_has_math(executed: Path) -> bool:
    import nbformat
    nb = nbformat.read(str(executed), as_version=4)
    return any(_RAW_MATH.search(c.source) for c in nb.cells if c.cell_type == "markdown")


# --- the machinery, on a tiny notebook made here ---------------------------------------------------------

TINY_CELLS = [
    ("markdown", "# Tiny\nThe model $\\dot{x} = f(x, u)$ and\n$$\\ddot z = \\frac{T}{m}\\cos\\phi\\cos\\theta - g$$"),
    ("code", "import matplotlib.pyplot as plt\nfig, ax = plt.subplots()\nax.plot([0, 1], [0, 1])\n"
             "fig.savefig('tiny.png')"),
    ("code", "from matplotlib import animation\nfrom IPython.display import HTML\nfig, ax = plt.subplots()\n"
             "line, = ax.plot([], [])\nax.set_xlim(0, 10); ax.set_ylim(0, 10)\n"
             "anim = animation.FuncAnimation(fig, lambda i: line.set_data(range(i + 1), range(i + 1)), "
             "frames=10, interval=50)\nplt.close(fig)\nHTML(anim.to_jshtml())"),
    ("code", "from tqdm.auto import tqdm\nfor _ in tqdm(range(3), desc='work'):\n    pass"),
]


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory):
    """A notebook that shows one figure inline, one equation of each kind, an animation and a progress bar,
    executed on the quadlib kernel (this pytest process has MPLBACKEND=Agg: the kernel must not inherit it)."""
    import nbformat
    folder = tmp_path_factory.mktemp("tiny")
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell(src) if kind == "markdown" else nbformat.v4.new_code_cell(src)
                for kind, src in TINY_CELLS]
    source = folder / "tiny.ipynb"
    nbformat.write(nb, str(source))
    executed = run_notebook(source, folder / "reports" / "tiny.ipynb", {}, timeout=120,
                            log=folder / "reports" / "tiny.kernel.log")
    return to_html(executed)


def test_tiny_notebook_report_works_offline(browser, tiny_report):
    check = check_page(browser, tiny_report)
    assert check.problems(expected_figures=1, expect_math=True, expect_animation=True) == []
    assert check.typeset >= 2 and check.rendered_images >= 2  # the figure and the animation's frame
    assert "<progress" in tiny_report.read_text()  # the tqdm bar, rendered from its saved widget state


def test_checks_fail_when_a_figure_or_an_equation_goes_missing(browser, tiny_report, tmp_path):
    """Doctored copies of a good report: the same checks must report each loss."""
    install_mathjax(tmp_path)
    text = tiny_report.read_text()
    shown = check_page(browser, tiny_report).rendered_images  # the figure and the animation's frame
    no_figure = tmp_path / "no_figure.html"
    no_figure.write_text(re.sub(r'(<img[^>]*? src=")data:image/png;base64,[^"]*"', r'\1"', text, count=1))
    problems = check_page(browser, no_figure).problems(expected_figures=shown)
    assert any("images of non-zero size" in p for p in problems), problems
    no_mathjax = tmp_path / "no_mathjax.html"
    no_mathjax.write_text(re.sub(r'<script src="mathjax/MathJax\.js[^"]*"></script>', "", text))
    problems = check_page(browser, no_mathjax).problems(expect_math=True)
    assert any("untypeset math" in p for p in problems), problems
    remote = tmp_path / "remote.html"
    remote.write_text(text.replace("</head>", '<script src="https://cdn.example.org/x.js"></script></head>'))
    problems = check_page(browser, remote).problems()
    assert any("leaving the machine" in p for p in problems), problems
    broken_mathjax = tmp_path / "broken" / "report.html"
    broken_mathjax.parent.mkdir()
    broken_mathjax.write_text(text)  # no mathjax/ beside it
    problems = check_page(browser, broken_mathjax).problems(expect_math=True)
    assert any("failed requests" in p for p in problems), problems


# --- the thesis notebooks' reports -------------------------------------------------------------------------

@pytest.mark.notebook
def test_index_lists_every_report_with_thumbnails(browser, quick_run):
    root, index = quick_run
    check = check_page(browser, index, screenshot=SCREENSHOTS / "index.png")
    assert check.problems() == []
    text = index.read_text()
    for spec in NOTEBOOKS:
        assert f'href="{spec.name}.html"' in text
    from quadlib.reproduction.pipeline import report_entries

    thumbnails = len(re.findall(r'<img[^>]*? src="data:image/png;base64,', text))
    reports = [entry.name for entry in report_entries(NOTEBOOKS)]           # every notebook under every profile
    assert any(name.endswith(".as_run") for name in reports)
    assert thumbnails == sum(len(_saved_pngs(index.parent, name)) for name in reports) > 0


@pytest.mark.notebook
@pytest.mark.parametrize("spec", NOTEBOOKS, ids=[nb.name for nb in NOTEBOOKS])
def test_report_in_a_real_browser(browser, quick_run, spec):
    root, index = quick_run
    reports = index.parent
    assert (reports / MATHJAX_DIRNAME / "MathJax.js").is_file()
    saved = _saved_pngs(reports, spec.name)
    assert len(saved) >= len([f for f in spec.figures if f.endswith(".png")])
    shot = SCREENSHOTS / f"{spec.name}.png" if spec.name.startswith("03") else None
    check = check_page(browser, reports / f"{spec.name}.html", screenshot=shot)
    problems = check.problems(expected_figures=len(saved),
                              expect_math=_markdown_has_math(reports / f"{spec.name}.ipynb"),
                              expect_animation=spec.name.startswith("05"))
    assert problems == [], f"{spec.name}: {problems}"


# --- what the report writer refuses, without a browser -----------------------------------------------------

def test_external_loads_finds_every_kind_of_remote_fetch_and_ignores_links():
    from quadlib.reproduction.offline_html import external_loads
    page = """<html><head><script src="https://cdn.x/a.js"></script><link rel="stylesheet" href="//cdn.x/b.css">
    <style>@import "https://fonts.x/c.css"; .a { background: url(http://x/d.png) }</style>
    <script type="module">const m = await import("https://cdn.x/e.mjs");</script></head>
    <body><img src="https://x/f.png"><a href="https://thesis.example/">a link is not a fetch</a>
    <img src="data:image/png;base64,AAAA"><script src="mathjax/MathJax.js"></script></body></html>"""
    found = " ".join(external_loads(page))
    for fetched in ("a.js", "b.css", "c.css", "d.png", "e.mjs", "f.png"):
        assert fetched in found, fetched
    assert "thesis.example" not in found and "MathJax" not in found and "data:" not in found


def test_a_report_that_would_load_from_the_network_is_not_written(tmp_path):
    import nbformat
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("x", outputs=[nbformat.v4.new_output(
        "display_data", data={"text/html": '<script src="https://cdn.example.org/x.js"></script>'})])]
    executed = tmp_path / "remote.ipynb"
    nbformat.write(nb, str(executed))
    with pytest.raises(RuntimeError, match="remote.html would load from the network.*cdn.example.org"):
        to_html(executed)
    assert not (tmp_path / "remote.html").exists()


def test_saved_widgets_are_rendered_without_javascript():
    import nbformat
    from quadlib.reproduction.offline_html import WIDGET_STATE, WIDGET_VIEW, render_widgets_static
    models = {"box": {"model_name": "HBoxModel", "state": {"children": ["IPY_MODEL_label", "IPY_MODEL_bar"]}},
              "label": {"model_name": "HTMLModel", "state": {"value": "GA: 100%"}},
              "bar": {"model_name": "FloatProgressModel", "state": {"value": 3.0, "max": 3.0, "min": 0.0}}}
    nb = nbformat.v4.new_notebook(metadata={"widgets": {WIDGET_STATE: {"state": models}}})
    nb.cells = [nbformat.v4.new_code_cell("x", outputs=[nbformat.v4.new_output(
        "display_data", data={WIDGET_VIEW: {"model_id": "box"}, "text/plain": "0%"})])]
    assert render_widgets_static(nb) == 1
    data = nb.cells[0].outputs[0].data
    assert WIDGET_VIEW not in data and "widgets" not in nb.metadata
    assert "GA: 100%" in data["text/html"] and "<progress max='3.0' value='3.0'>" in data["text/html"]


def test_saved_controls_keep_their_text_form():
    import nbformat
    from quadlib.reproduction.offline_html import WIDGET_STATE, WIDGET_VIEW, render_widgets_static
    models = {"panel": {"model_name": "VBoxModel", "state": {"children": ["IPY_MODEL_n"]}},
              "n": {"model_name": "IntSliderModel", "state": {"value": 20, "description": "N"}}}
    nb = nbformat.v4.new_notebook(metadata={"widgets": {WIDGET_STATE: {"state": models}}})
    nb.cells = [nbformat.v4.new_code_cell("x", outputs=[nbformat.v4.new_output(
        "display_data", data={WIDGET_VIEW: {"model_id": "panel"}, "text/plain": "[NMPC explorer: interactive]"})])]
    assert render_widgets_static(nb) == 0
    assert nb.cells[0].outputs[0].data == {"text/plain": "[NMPC explorer: interactive]"}
