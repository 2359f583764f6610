"""The package's layers: imports only run downwards, and no module imports the notebooks' machinery."""
import ast

import pytest

from quadlib.core.paths import PACKAGE_DIR

#: Layers from the bottom up; a module may import from its own layer and the layers below it.
LAYERS = ("core", "vehicle", "estimation", "control", "formation", "simulation", "tuning", "reproduction")
#: Layers that are independent of each other although one is listed above the other.
SIBLINGS = {("control", "estimation")}


def _layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "quadlib" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in LAYERS else "top"


def _quadlib_imports(path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno


def _modules():
    return sorted(p for p in PACKAGE_DIR.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_lives_in_a_layer():
    loose = [p.name for p in PACKAGE_DIR.glob("*.py") if p.name not in ("__init__.py", "__main__.py", "cli.py")]
    assert not loose, f"modules outside the layers: {loose}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE_DIR)))
def test_imports_only_run_downwards(path):
    own = path.relative_to(PACKAGE_DIR).parts[0]
    if own not in LAYERS:
        return  # the command line and the package's face may import anything
    upward = []
    for module, line in _quadlib_imports(path):
        target = _layer_of(module)
        if target is None:
            continue
        if target == "top":
            upward.append(f"line {line}: {module} (the package's top level)")
        elif LAYERS.index(target) > LAYERS.index(own) or (own, target) in SIBLINGS or (target, own) in SIBLINGS:
            if target != own:
                upward.append(f"line {line}: {module} ({target} is not below {own})")
    assert not upward, f"{path.relative_to(PACKAGE_DIR)} imports upwards:\n" + "\n".join(upward)


#: A module longer than this holds more than one idea: split it (the largest today is about 500 lines).
MAX_MODULE_LINES = 550


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE_DIR)))
def test_no_module_holds_too_much(path):
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_MODULE_LINES, f"{path.relative_to(PACKAGE_DIR)} has {lines} lines (> {MAX_MODULE_LINES})"


def test_backend_names_are_compared_only_in_the_registry():
    """Adding an NMPC backend is one module and one registration: no code outside the registry asks for a name."""
    import re

    from quadlib.control.nmpc import BACKENDS

    names = "|".join(BACKENDS)
    pattern = re.compile(r"""(==|!=)\s*["'](%s)["']|["'](%s)["']\s*(==|!=)""" % (names, names))
    offenders = [f"{p.relative_to(PACKAGE_DIR)}:{i}" for p in _modules()
                 for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if pattern.search(line)]
    assert not offenders, f"backend names compared outside the registry: {offenders}"
