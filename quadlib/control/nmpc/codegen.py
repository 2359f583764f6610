"""C code generation for the small NMPC kernels, a private compile cache, and buffer-based calls.

Code generation is used only for the small kernels (Riccati solve, merit function), never for the whole
NLP (JIT-compiling the N = 100 NLP with ``gcc -O1`` ran for more than 11 minutes); without a C compiler
the kernels run in CasADi's virtual machine with the same numbers.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

#: Environment variables: ``QUADLIB_JIT_DIR`` (compile cache folder, see :func:`jit_cache_dir`) and
#: ``QUADLIB_NO_JIT=1`` (never compile).
JIT_DIR_ENV, NO_JIT_ENV = "QUADLIB_JIT_DIR", "QUADLIB_NO_JIT"
JIT_FLAGS = ("-O2", "-fPIC", "-shared")


def check_size(name: str, got: tuple, expected: tuple) -> None:
    """Raise ``AssertionError`` naming ``name`` unless the sizes agree (no blind slicing)."""
    if tuple(got) != tuple(expected):
        raise AssertionError(f"NMPC: {name} has size {tuple(got)}, expected {tuple(expected)}")


def jit_cache_dir() -> Path:
    """Folder of the compiled kernels: ``$QUADLIB_JIT_DIR``, else ``<system temp>/quadlib-jit-<uid>``.

    Outside the repository on purpose (nothing to commit, nothing for the pipeline's staging copy of
    ``results/`` to carry around); a reboot only costs a recompilation (a few seconds per configuration).
    """
    env = os.environ.get(JIT_DIR_ENV)
    if env:
        return Path(env)
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return Path(tempfile.gettempdir()) / f"quadlib-jit-{uid}"


def _private_folder(folder: Path) -> bool:
    """Create ``folder`` (mode 700) if needed; ``True`` if it is ours and nobody else can write to it."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return False
    return not (st.st_mode & 0o022)


def compile_function(fn: ca.Function) -> tuple[ca.Function, str]:
    """C-compile a CasADi function once (cached by a hash of its generated source) and load it.

    Returns ``(function, how)`` with ``how`` one of ``'compiled'``, ``'cached'`` or ``'vm: <reason>'``
    (the CasADi virtual machine, i.e. ``fn`` itself, when compilation is disabled via
    ``QUADLIB_NO_JIT=1``, no C compiler is found, or compilation fails).  The compiled function evaluates
    the same operations in the same order (no fast-math flags), so both give the same numbers.
    """
    if os.environ.get(NO_JIT_ENV, "") not in ("", "0"):
        return fn, f"vm: {NO_JIT_ENV} is set"
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return fn, "vm: no C compiler (gcc/cc) found"
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    src = gen.dump()
    key = hashlib.sha256("\n".join([src, ca.__version__, cc, *JIT_FLAGS]).encode()).hexdigest()[:20]
    folder = jit_cache_dir()
    lib = folder / f"{fn.name()}_{key}.so"
    how = "cached"
    try:
        if not _private_folder(folder):                   # never load code others could have planted
            return fn, f"vm: cache folder {folder} is not private to this user"
        if not lib.exists():
            with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
                c_file, so_tmp = Path(tmp) / f"{fn.name()}.c", Path(tmp) / "lib.so"
                c_file.write_text(src)
                proc = subprocess.run([cc, *JIT_FLAGS, "-o", str(so_tmp), str(c_file), "-lm"],
                                      capture_output=True, text=True, timeout=300)
                if proc.returncode != 0:
                    return fn, f"vm: compilation failed ({proc.stderr.strip()[:200]})"
                os.replace(so_tmp, lib)                     # atomic: concurrent builders agree
            how = "compiled"
        return ca.external(fn.name(), str(lib)), how
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        return fn, f"vm: {type(exc).__name__}: {str(exc)[:200]}"


class BufferedCall:
    """Evaluate a CasADi function on fixed NumPy arrays in place (CasADi's buffer interface).

    ``inputs``/``outputs`` are C-contiguous float arrays with the functions's numbers of nonzeros; the
    function reads and writes them directly (no conversion per call).  Falls back to ordinary calls when
    the buffer interface is not available.
    """

    def __init__(self, fn: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        for i, a in enumerate(inputs):
            check_size(f"{fn.name()} input {i}", (a.size,), (fn.nnz_in(i),))
        for i, a in enumerate(outputs):
            check_size(f"{fn.name()} output {i}", (a.size,), (fn.nnz_out(i),))
        self.fn, self._ins, self._outs = fn, inputs, outputs
        try:
            buf, self._trigger = fn.buffer()
            for i, a in enumerate(inputs):
                buf.set_arg(i, memoryview(a.reshape(-1)))
            for i, a in enumerate(outputs):
                buf.set_res(i, memoryview(a.reshape(-1)))
            self._buffer = buf
        except (AttributeError, RuntimeError, TypeError, NotImplementedError):
            self._buffer = None

    def __call__(self) -> bool:
        """Evaluate; ``False`` if the function reported an error."""
        if self._buffer is not None:
            self._trigger()
            return self._buffer.ret() == 0
        res = self.fn(*[a.reshape(-1) for a in self._ins])
        res = res if isinstance(res, (list, tuple)) else [res]
        for out, r in zip(self._outs, res):
            out.reshape(-1)[:] = np.asarray(r).ravel()
        return True


