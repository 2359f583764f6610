"""pyproject.toml (ranges for users) agrees with requirements.txt (the exact lock the Makefile installs)."""
import ast
import platform
import sys
import tomllib

from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

from quadlib.core.paths import PACKAGE_DIR, REPO_ROOT

#: Import names whose distribution is named differently.
DISTRIBUTION_OF = {"IPython": "ipython", "yaml": "pyyaml", "PIL": "pillow"}


def _pyproject():
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def _lock() -> dict[str, str]:
    """requirements.txt as {name: version} for THIS interpreter (lines whose marker does not apply are left out)."""
    pins = {}
    for line in (REPO_ROOT / "requirements.txt").read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        specs = list(req.specifier)
        assert len(specs) == 1 and specs[0].operator == "==", f"requirements.txt line is not an exact pin: {line!r}"
        if req.marker is None or req.marker.evaluate():
            pins[canonicalize_name(req.name)] = specs[0].version
    return pins


def _declared():
    project = _pyproject()["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project.get("optional-dependencies", {}).values():
        reqs += [Requirement(r) for r in extra]
    return reqs


def test_every_declared_range_admits_the_locked_version():
    lock = _lock()
    for req in _declared():
        name = canonicalize_name(req.name)
        assert name in lock, f"{req.name} is declared in pyproject.toml but not pinned in requirements.txt"
        assert req.specifier.contains(lock[name], prereleases=True), (
            f"{req.name}: the locked {lock[name]} is outside the declared range {req.specifier}")


def test_requires_python_admits_this_interpreter():
    spec = SpecifierSet(_pyproject()["project"]["requires-python"])
    assert spec.contains(platform.python_version()), f"Python {platform.python_version()} is outside {spec}"


def test_every_third_party_import_of_the_library_is_a_runtime_or_extra_dependency():
    declared = {canonicalize_name(r.name) for r in _declared()}
    stdlib = set(sys.stdlib_module_names)
    missing = set()
    for path in PACKAGE_DIR.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in stdlib or top in ("quadlib", "__future__"):
                    continue
                dist = canonicalize_name(DISTRIBUTION_OF.get(top, top))
                if dist not in declared:
                    missing.add(f"{top} ({path.relative_to(PACKAGE_DIR)})")
    assert not missing, f"imported but not declared in pyproject.toml: {sorted(missing)}"


def test_the_lock_is_complete_for_this_interpreter():
    """Every installed distribution (but quadlib itself and pip) is pinned: nothing came in unpinned."""
    from importlib.metadata import distributions

    lock = _lock()
    installed = {canonicalize_name(d.metadata["Name"]): d.version for d in distributions()}
    unpinned = sorted(f"{n}=={v}" for n, v in installed.items() if n not in lock and n not in ("quadlib", "pip"))
    assert not unpinned, f"installed but not pinned in requirements.txt: {unpinned}"
    wrong = sorted(f"{n}: {installed[n]} installed, {v} pinned" for n, v in lock.items()
                   if installed.get(n) not in (None, v))
    assert not wrong, f"installed versions differ from the lock: {wrong}"
