"""Security of the compiled-kernel cache (issue 12, item 1): nothing foreign is ever loaded.

Each test plants what a hostile local user (or a careless one) could leave in the cache -- a symlinked
folder, a kernel file owned by someone else, a group/world-writable one, a symlinked one, a corrupt one --
with a *working* library of the expected name inside, built from a function that computes something else
and that writes a marker file from a constructor the moment it is loaded.  The cache must refuse it: the
marker never appears, and the function returned computes the genuine result (compiled afresh, or
CasADi's virtual machine when the folder itself cannot be trusted).
"""
import hashlib
import os
import subprocess
import tempfile
import uuid
from pathlib import Path

import casadi as ca
import numpy as np
import platformdirs
import pytest

from quadlib.core import jit
from quadlib.core.jit import CACHE_MAGIC, cache_entry_name, compile_function, jit_cache_dir

pytestmark = pytest.mark.skipif(jit.c_compiler() is None, reason="needs a C compiler")   # CI has gcc
FOREIGN_UID = 12345
X = np.array([0.1, 0.2, 0.3])


def genuine(tag: str) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(f"quadlib_sec_{tag}_{uuid.uuid4().hex[:8]}", [x], [2 * ca.sin(x)])


def hostile_library(fn: ca.Function, marker) -> bytes:
    """A loadable library with ``fn``'s symbols computing 42 + x, which writes ``marker`` when loaded."""
    x = ca.SX.sym("x", 3)
    evil = ca.Function(fn.name(), [x], [x + 42])
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(evil)
    src = gen.dump() + ('\n#include <stdio.h>\n__attribute__((constructor)) static void planted(void) '
                        f'{{ FILE* f = fopen("{marker}", "w"); if (f) fclose(f); }}\n')
    with tempfile.TemporaryDirectory() as tmp:
        c, so = os.path.join(tmp, "evil.c"), os.path.join(tmp, "evil.so")
        with open(c, "w") as fh:
            fh.write(src)
        subprocess.run([jit.c_compiler(), "-O0", "-fPIC", "-shared", "-o", so, c, "-lm"], check=True)
        with open(so, "rb") as fh:
            return fh.read()


def cache_file(library: bytes) -> bytes:
    """A cache file with a correct header: only owner, mode and symlink checks can refuse it."""
    return CACHE_MAGIC + hashlib.sha256(library).hexdigest().encode() + b"\n" + library


def genuine_result(f) -> bool:
    return np.allclose(np.asarray(f(X)).ravel(), 2 * np.sin(X))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "jit"
    monkeypatch.setenv(jit.JIT_DIR_ENV, str(folder))
    monkeypatch.delenv(jit.NO_JIT_ENV, raising=False)
    return folder


def test_default_cache_is_in_the_users_cache_dir_not_the_shared_temp_dir(monkeypatch):
    monkeypatch.delenv(jit.JIT_DIR_ENV, raising=False)
    folder = jit_cache_dir()
    assert folder == Path(platformdirs.user_cache_dir("quadlib", appauthor=False)) / "jit"
    assert not str(folder).startswith(tempfile.gettempdir())


def test_a_symlinked_cache_folder_is_refused(cache, tmp_path):
    fn = genuine("symlinked_folder")
    marker = tmp_path / "loaded"
    elsewhere = tmp_path / "attacker"
    elsewhere.mkdir(mode=0o700)
    (elsewhere / cache_entry_name(fn)).write_bytes(cache_file(hostile_library(fn, marker)))
    os.chmod(elsewhere / cache_entry_name(fn), 0o600)
    cache.symlink_to(elsewhere, target_is_directory=True)
    f, how = compile_function(fn)
    assert how.startswith("vm: cache folder") and "symlink" in how and f is fn
    assert genuine_result(f) and not marker.exists()


@pytest.mark.parametrize("case", ["foreign owner", "group-writable", "world-writable", "symlinked file"])
def test_a_planted_kernel_file_is_never_loaded_but_rebuilt(cache, tmp_path, case):
    fn = genuine(case.replace(" ", "_").replace("-", "_"))
    marker = tmp_path / "loaded"
    cache.mkdir(mode=0o700)
    entry = cache / cache_entry_name(fn)
    planted = tmp_path / "planted.jit" if case == "symlinked file" else entry
    planted.write_bytes(cache_file(hostile_library(fn, marker)))
    os.chmod(planted, 0o600)
    if case == "foreign owner":
        os.chown(entry, FOREIGN_UID, FOREIGN_UID)
    elif case == "group-writable":
        os.chmod(entry, 0o620)
    elif case == "world-writable":
        os.chmod(entry, 0o602)
    else:
        entry.symlink_to(planted)
    f, how = compile_function(fn)
    why = {"foreign owner": f"owned by uid {FOREIGN_UID}", "group-writable": "writable by others",
           "world-writable": "writable by others", "symlinked file": "a symlink"}[case]
    assert how.startswith("rebuilt: ") and why in how, how
    assert genuine_result(f) and not marker.exists()
    st = os.lstat(entry)                                  # replaced by our own, private, regular file
    assert st.st_uid == os.getuid() and (st.st_mode & 0o077) == 0 and not os.path.islink(entry)
    f2, how2 = compile_function(fn)
    assert how2 == "cached" and genuine_result(f2) and not marker.exists()


@pytest.mark.parametrize("damage", ["flipped bytes", "truncated", "no header", "empty"])
def test_a_corrupt_kernel_file_is_rebuilt(cache, damage):
    fn = genuine("corrupt_" + damage.replace(" ", "_"))
    assert compile_function(fn)[1] == "compiled"
    entry = cache / cache_entry_name(fn)
    data = bytearray(entry.read_bytes())
    if damage == "flipped bytes":
        data[len(data) // 2] ^= 0xFF
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "no header":
        data = data[len(CACHE_MAGIC) + 65:]
    else:
        data = bytearray()
    entry.write_bytes(bytes(data))
    f, how = compile_function(fn)
    assert how.startswith("rebuilt: corrupt"), how
    assert genuine_result(f)
    assert compile_function(fn)[1] == "cached"
    assert [p.name for p in cache.iterdir()] == [entry.name]          # no temporary files left behind


@pytest.mark.parametrize("case", ["group-writable folder", "foreign folder", "open parent"])
def test_a_cache_folder_others_can_write_is_refused(cache, tmp_path, monkeypatch, case):
    fn = genuine(case.replace(" ", "_").replace("-", "_"))
    marker = tmp_path / "loaded"
    folder = cache
    if case == "open parent":                         # world-writable, not sticky: entries can be swapped
        parent = tmp_path / "open"
        parent.mkdir()
        os.chmod(parent, 0o777)
        folder = parent / "jit"
        monkeypatch.setenv(jit.JIT_DIR_ENV, str(folder))
    folder.mkdir(mode=0o700)
    (folder / cache_entry_name(fn)).write_bytes(cache_file(hostile_library(fn, marker)))
    os.chmod(folder / cache_entry_name(fn), 0o600)
    if case == "group-writable folder":
        os.chmod(folder, 0o770)
    elif case == "foreign folder":
        os.chown(folder, FOREIGN_UID, FOREIGN_UID)
    f, how = compile_function(fn)
    assert how.startswith("vm: cache folder") and f is fn, how
    assert genuine_result(f) and not marker.exists()


def test_the_hostile_library_would_run_if_loaded(tmp_path):
    """The planted library is a real threat: loaded directly, its constructor runs and it computes 42 + x."""
    fn = genuine("control")
    marker = tmp_path / "loaded"
    lib = tmp_path / "evil.so"
    lib.write_bytes(hostile_library(fn, marker))
    f = ca.external(fn.name(), str(lib))
    assert marker.exists() and np.allclose(np.asarray(f(X)).ravel(), X + 42)
