"""C compilation of small CasADi kernels into a private compile cache (they are called on fixed buffers by
:class:`~quadlib.core.casadi_buffer.BufferedCall`).

Compiled: the NMPC's small kernels (Riccati solve, merit function), whose code does not grow with N (the
stages are mapped), and the EKF's prediction and update steps (:mod:`quadlib.estimation.ekf`); never the whole
NLP (its straight-line code grows with N and gcc does not finish it in useful time).  Without a C compiler
the kernels run in CasADi's virtual machine with the same numbers.

Loading compiled code is safe by construction (issue 12, item 1):

* the cache lives in a folder only the user can write: ``$QUADLIB_JIT_DIR``, else ``jit/`` in the user's
  cache directory (``platformdirs``), never the shared temporary directory;
* the folder is opened without following a symlink (``O_NOFOLLOW | O_DIRECTORY``) after every directory
  above it has been opened the same way and found owned by root or the user and not writable by others
  (unless sticky, like ``/tmp``); the folder itself must be the user's and not group/world-writable;
  everything after that is relative to the folder's descriptor (``dir_fd``), so swapping a path
  component later changes nothing;
* a cached kernel is one file ``<name>_<key>.jit``: a header with the SHA-256 of the shared library
  recorded at build time, then the library.  Immediately before loading it, the file (opened without
  following a symlink) must be a regular file of the user's, not group/world-writable, and its content
  must match the recorded hash; the verified bytes are what gets loaded (copied into a fresh private
  folder, so nothing can change between the check and ``dlopen``);
* a file that fails any check is not loaded: the kernel is rebuilt and the file replaced (``how`` says
  ``'rebuilt: <reason>'``); writes go to a temporary file in the same folder, renamed into place.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import platformdirs

logger = logging.getLogger(__name__)

#: Environment variables: ``QUADLIB_JIT_DIR`` (compile cache folder, see :func:`jit_cache_dir`) and
#: ``QUADLIB_NO_JIT=1`` (never compile).
JIT_DIR_ENV, NO_JIT_ENV = "QUADLIB_JIT_DIR", "QUADLIB_NO_JIT"


def _cpu_has_avx2() -> bool:
    """Whether this (Linux, x86-64) CPU reports AVX2 in /proc/cpuinfo; ``False`` wherever that cannot be read."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            return any(line.startswith("flags") and "avx2" in line.split() for line in fh)
    except OSError:
        return False


#: -O3 without fast-math: IEEE semantics kept (no reassociation), so the compiled kernels give the numbers of
#: CasADi's VM; measured 10 % faster than -O2 on the Riccati kernel.  Where the CPU has AVX2, also -mavx2 with
#: -ffp-contract=off (wider vector instructions for the same operations in the same order, never fused into
#: FMA): the 3-agent formation loop 3 % faster, its trajectories bit-identical (tested: compiled = VM).
JIT_FLAGS = ("-O3", *(("-mavx2", "-ffp-contract=off") if _cpu_has_avx2() else ()), "-fPIC", "-shared")
#: First line of a cache file; the second holds the library's SHA-256 (hex), the library follows.
CACHE_MAGIC = b"QUADLIB-JIT 1\n"
CACHE_SUFFIX = ".jit"
#: Largest cache file read [bytes] (a kernel is ~0.1 MB).
MAX_CACHE_BYTES = 64 * 2**20
_NOFOLLOW, _CLOEXEC = getattr(os, "O_NOFOLLOW", 0), getattr(os, "O_CLOEXEC", 0)
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | _NOFOLLOW | _CLOEXEC
_FILE_FLAGS = os.O_RDONLY | _NOFOLLOW | _CLOEXEC
_NEW_FILE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC


class UnsafeCacheError(OSError):
    """The cache folder (or a folder above it) could be written by someone else."""


def jit_cache_dir() -> Path:
    """Folder of the compiled kernels: ``$QUADLIB_JIT_DIR``, else ``<user cache dir>/quadlib/jit``.

    Outside the repository on purpose (nothing to commit, nothing for the pipeline's staging copy of
    ``results/`` to carry around).
    """
    env = os.environ.get(JIT_DIR_ENV)
    if env:
        return Path(env)
    return Path(platformdirs.user_cache_dir("quadlib", appauthor=False)) / "jit"


def _uid() -> int:
    return os.getuid()


def _open_trusted_dir(path: Path) -> int:
    """Descriptor of the existing directory ``path``, every component opened with ``O_NOFOLLOW``.

    Symlinks above ``path`` are resolved first (a home directory may be one); each real directory on the
    way must belong to root or the user and be writable by nobody else unless it is sticky.
    """
    real = Path(os.path.realpath(path))
    fd = os.open("/", _DIR_FLAGS)
    try:
        for i, part in enumerate((None,) + real.parts[1:]):
            if part is not None:
                nxt = os.open(part, _DIR_FLAGS, dir_fd=fd)
                os.close(fd)
                fd = nxt
            st = os.fstat(fd)
            where = Path(*real.parts[:i + 1])
            if st.st_uid not in (0, _uid()):
                raise UnsafeCacheError(f"{where} belongs to uid {st.st_uid}")
            if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
                raise UnsafeCacheError(f"{where} is writable by others (mode {stat.filemode(st.st_mode)})")
        return fd
    except BaseException:
        os.close(fd)
        raise


def open_cache_folder(folder: Path) -> int:
    """Open (creating it with mode 700) the cache ``folder``; a descriptor, or :class:`UnsafeCacheError`."""
    folder = Path(os.path.abspath(folder))
    folder.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    parent = _open_trusted_dir(folder.parent)
    try:
        try:
            os.mkdir(folder.name, 0o700, dir_fd=parent)
        except FileExistsError:
            pass
        try:
            fd = os.open(folder.name, _DIR_FLAGS, dir_fd=parent)
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                raise UnsafeCacheError(f"{folder} is a symlink or not a directory") from exc
            raise
    finally:
        os.close(parent)
    st = os.fstat(fd)
    if st.st_uid != _uid() or st.st_mode & 0o022:
        os.close(fd)
        raise UnsafeCacheError(f"{folder} is not private to this user (uid {st.st_uid}, "
                               f"mode {stat.filemode(st.st_mode)})")
    return fd


def read_cached(folder_fd: int, name: str) -> tuple[bytes | None, str]:
    """The verified library stored as ``name`` in the folder, or ``(None, why it is not usable)``."""
    try:
        fd = os.open(name, _FILE_FLAGS, dir_fd=folder_fd)
    except FileNotFoundError:
        return None, "missing"
    except OSError as exc:
        return None, "a symlink" if exc.errno == errno.ELOOP else f"unreadable ({exc.strerror})"
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return None, "not a regular file"
        if st.st_uid != _uid():
            return None, f"owned by uid {st.st_uid}"
        if st.st_mode & 0o022:
            return None, f"writable by others (mode {stat.filemode(st.st_mode)})"
        if st.st_size > MAX_CACHE_BYTES:
            return None, f"too large ({st.st_size} bytes)"
        with os.fdopen(os.dup(fd), "rb") as fh:
            data = fh.read(MAX_CACHE_BYTES + 1)
    finally:
        os.close(fd)
    head, sep, rest = data[len(CACHE_MAGIC):].partition(b"\n")
    if not data.startswith(CACHE_MAGIC) or not sep:
        return None, "corrupt (no header)"
    if hashlib.sha256(rest).hexdigest().encode() != head:
        return None, "corrupt (content does not match its recorded SHA-256)"
    return rest, ""


def write_cached(folder_fd: int, name: str, library: bytes) -> None:
    """Store ``library`` (with its SHA-256) as ``name``: a temporary file in the folder, renamed (mode 600)."""
    tmp = f".{name}.{os.getpid()}.{os.urandom(6).hex()}.tmp"
    fd = os.open(tmp, _NEW_FILE_FLAGS, 0o600, dir_fd=folder_fd)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(CACHE_MAGIC + hashlib.sha256(library).hexdigest().encode() + b"\n" + library)
            fh.flush()
            os.fsync(fh.fileno())
        os.rename(tmp, name, src_dir_fd=folder_fd, dst_dir_fd=folder_fd)
    except BaseException:
        try:
            os.unlink(tmp, dir_fd=folder_fd)
        except OSError:
            pass
        raise


def load_library(name: str, library: bytes) -> ca.Function:
    """``ca.external`` of exactly these bytes: written to a fresh private folder, loaded, removed."""
    with tempfile.TemporaryDirectory(prefix="quadlib-jit-load-") as tmp:      # mode 700, unpredictable name
        path = Path(tmp) / f"{name}.so"
        fd = os.open(path, _NEW_FILE_FLAGS, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(library)
        return ca.external(name, str(path))


def _build(cc: str, fn_name: str, src: str) -> tuple[bytes | None, str]:
    """Compile ``src`` in a private temporary folder; the library's bytes, or ``(None, compiler message)``."""
    with tempfile.TemporaryDirectory(prefix="quadlib-jit-build-") as tmp:
        c_file, so_file = Path(tmp) / f"{fn_name}.c", Path(tmp) / "lib.so"
        c_file.write_text(src)
        proc = subprocess.run([cc, *JIT_FLAGS, "-o", str(so_file), str(c_file), "-lm"],
                              capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            return None, proc.stderr.strip()[:200]
        return so_file.read_bytes(), ""


def c_compiler() -> str | None:
    """The C compiler used: ``$CC``, else ``gcc``, else ``cc`` (``None`` if there is none)."""
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def jit_environment() -> tuple[str, str | None, str]:
    """What decides how a kernel is compiled and loaded here: ``$QUADLIB_NO_JIT``, the C compiler and the
    cache folder (part of :func:`quadlib.control.nmpc.core.build_key`: a change means a new build)."""
    return os.environ.get(NO_JIT_ENV, ""), c_compiler(), str(jit_cache_dir())


def _source_and_entry(fn: ca.Function, cc: str) -> tuple[str, str]:
    """The generated C source of ``fn`` and the name of its cache file (hash of source, CasADi, compiler)."""
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    src = gen.dump()
    key = hashlib.sha256("\n".join([src, ca.__version__, cc, *JIT_FLAGS]).encode()).hexdigest()[:20]
    return src, f"{fn.name()}_{key}{CACHE_SUFFIX}"


def cache_entry_name(fn: ca.Function) -> str:
    """The file name under which the compiled ``fn`` is cached (with the current compiler)."""
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (gcc/cc) found")
    return _source_and_entry(fn, cc)[1]


def compile_function(fn: ca.Function) -> tuple[ca.Function, str]:
    """C-compile a CasADi function once (cached by a hash of its generated source) and load it.

    Returns ``(function, how)`` with ``how`` one of ``'compiled'``, ``'cached'``, ``'rebuilt: <why the
    cached file was refused>'`` or ``'vm: <reason>'`` (the CasADi virtual machine, i.e. ``fn`` itself, when
    compilation is disabled via ``QUADLIB_NO_JIT=1``, no C compiler is found, compilation fails, or the
    cache folder is not private).  The compiled function evaluates the same operations in the same order
    (no fast-math flags), so both give the same numbers.
    """
    if os.environ.get(NO_JIT_ENV, "") not in ("", "0"):
        return fn, f"vm: {NO_JIT_ENV} is set"
    cc = c_compiler()
    if cc is None:
        return fn, "vm: no C compiler (gcc/cc) found"
    src, name = _source_and_entry(fn, cc)
    folder = jit_cache_dir()
    try:
        folder_fd = open_cache_folder(folder)
    except OSError as exc:                                 # never load code others could have planted
        logger.warning("JIT cache %s refused, kernels run in CasADi's VM: %s", folder, exc)
        return fn, f"vm: cache folder {folder} refused ({exc})"
    try:
        library, why = read_cached(folder_fd, name)
        if library is not None:
            try:
                return load_library(fn.name(), library), "cached"
            except RuntimeError as exc:                    # verified but not loadable: rebuild
                why = f"not loadable ({str(exc).strip().splitlines()[0][:120]})"
        if why != "missing":
            logger.warning("JIT cache file %s/%s not loaded (%s); rebuilding it", folder, name, why)
        library, message = _build(cc, fn.name(), src)
        if library is None:
            return fn, f"vm: compilation failed ({message})"
        write_cached(folder_fd, name, library)
        return load_library(fn.name(), library), "compiled" if why == "missing" else f"rebuilt: {why}"
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        return fn, f"vm: {type(exc).__name__}: {str(exc)[:200]}"
    finally:
        os.close(folder_fd)
