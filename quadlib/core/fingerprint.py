"""A fingerprint of the code that computes the results: the package's source files and the versions of the
numerical libraries, so that stored results computed by other code are recognised (a study store refuses to
resume across it, :mod:`quadlib.simulation.studies.store`)."""
from __future__ import annotations

import hashlib
from functools import lru_cache
from importlib import metadata

from quadlib.core.paths import PACKAGE_DIR

#: What the fingerprint reads: these files of the package (its code and its data) ...
SOURCE_SUFFIXES = (".py", ".json")
#: ... and the installed versions of the libraries its numbers depend on.
NUMERICAL_LIBRARIES = ("casadi", "numpy", "scipy")


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of every source file of the package (relative path and content, in path order)
    and of the versions of :data:`NUMERICAL_LIBRARIES`; computed once per process."""
    digest = hashlib.sha256()
    files = sorted(p for p in PACKAGE_DIR.rglob("*")
                   if p.suffix in SOURCE_SUFFIXES and p.is_file() and "__pycache__" not in p.parts)
    for path in files:
        digest.update(path.relative_to(PACKAGE_DIR).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    for name in NUMERICAL_LIBRARIES:
        digest.update(f"{name}=={metadata.version(name)}\0".encode())
    return digest.hexdigest()[:16]
