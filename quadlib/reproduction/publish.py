"""Where a reproduce run writes, and how its results reach ``figures/`` and ``results/`` whole or not at all.

* One run at a time per output folder: :func:`exclusive` holds an advisory lock (``flock``) on the output root
  and on the reports folder for the whole run; a second run fails at once with :class:`OutputBusyError`. The
  kernel releases the lock when a run ends in any way (killed included), so a lock is never left stale.
* Before anything runs, :func:`check_writable` proves every real destination folder can take a new file;
  a read-only ``figures/`` is reported by its own path, not by a staging path.
* The notebooks write into a private staging copy (:func:`start_staging`, ``<reports>/.staging-XXXX``).
  Each job (a notebook under a profile) works in its own copy of it (:func:`start_job_staging`), so that what
  a job wrote is exactly what changed in its copy, whatever ran beside it; a finished job's files are moved
  into the run's staging (:func:`merge_job_staging`).
  :func:`publish` moves the staged files into place (one atomic rename per file) only when every notebook
  succeeded.  It first marks the staging folder as publishing: a run killed half way through publishing is
  completed by the next run (roll forward); any other leftover staging folder is deleted by the next run.
* Everything published is world-readable (files 0644, folders 0755) like the rest of the repository.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

from quadlib.core.io import atomic_write_text

logger = logging.getLogger(__name__)

#: The folders under the output root that notebooks write (and that are staged).
OUTPUT_FOLDERS = ("figures", "results")
STAGING_PREFIX = ".staging-"
_PUBLISHING_MARKER = "PUBLISHING"
#: Folder of the run's staging holding one private staging folder per job.
JOBS_FOLDER = ".jobs"


class OutputBusyError(RuntimeError):
    """Another reproduce run holds the output folder."""


def make_world_readable(root: str | Path) -> None:
    """``root`` and everything under it: files 0644, folders 0755 (symlinks left alone)."""
    root = Path(root)
    paths = [root] if not root.is_dir() else [root, *root.rglob("*")]
    for path in paths:
        if not path.is_symlink() and path.exists():
            os.chmod(path, 0o755 if path.is_dir() else 0o644)


@contextlib.contextmanager
def exclusive(*folders: Path):
    """Hold an exclusive lock on each folder (created if missing) for the ``with`` block.

    Raises :class:`OutputBusyError` naming the folder when another run holds it.
    """
    fds = []
    try:
        for folder in sorted({Path(f).resolve() for f in folders}):
            folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
            fds.append(fd)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise OutputBusyError(
                    f"another `quadlib reproduce` is writing to {folder}; wait until it has finished, or give "
                    f"this run its own --output-root and --reports-dir") from None
        yield
    finally:
        for fd in fds:
            os.close(fd)


def check_writable(folder: Path, role: str) -> None:
    """``ValueError`` naming ``folder`` unless a new file can be created in it (the folder is created if missing)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{role} {folder} is not writable ({exc.strerror or exc}); nothing was run and "
                         f"figures/ and results/ are unchanged") from None


def _staged_files(staging: Path) -> list[Path]:
    return [p for folder in OUTPUT_FOLDERS for p in sorted((staging / folder).rglob("*")) if p.is_file()]


def snapshot(staging: Path) -> dict[str, tuple[int, int]]:
    """``{relative path: (mtime_ns, size)}`` of every staged file, to tell what a notebook wrote."""
    out = {}
    for path in _staged_files(staging):
        stat = path.stat()
        out[path.relative_to(staging).as_posix()] = (stat.st_mtime_ns, stat.st_size)
    return out


def written_between(before: dict, after: dict) -> list[str]:
    """Relative paths created or rewritten between two :func:`snapshot` calls."""
    return sorted(p for p, sig in after.items() if before.get(p) != sig)


def start_staging(output_root: Path, reports_dir: Path) -> Path:
    """A fresh private copy of ``output_root``'s figures/ and results/ for the notebooks to write into.

    Leftovers of earlier runs are dealt with first (the caller holds :func:`exclusive`, so none is in use).
    """
    for old in sorted(reports_dir.glob(STAGING_PREFIX + "*")):
        marker = old / _PUBLISHING_MARKER
        if marker.is_file() and json.loads(marker.read_text(encoding="utf-8")).get("output_root") == str(output_root):
            logger.warning("completing the publication a killed run left in %s", old)
            publish(old, output_root)
        else:
            shutil.rmtree(old, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=reports_dir))
    for folder in OUTPUT_FOLDERS:
        src = output_root / folder
        if src.is_dir():
            shutil.copytree(src, staging / folder, symlinks=True)
        else:
            (staging / folder).mkdir(parents=True)
    return staging


def start_job_staging(staging: Path, key: str) -> Path:
    """A private copy of the run's staged figures/ and results/ for the job ``key`` (what the jobs it waits
    for have merged so far included), under ``staging/.jobs/<key>``."""
    job = staging / JOBS_FOLDER / key
    if job.exists():
        raise ValueError(f"job {key!r} already has a staging folder {job}: job keys must be unique in a run")
    for folder in OUTPUT_FOLDERS:
        shutil.copytree(staging / folder, job / folder, symlinks=True)
    return job


def merge_job_staging(staging: Path, key: str, written: list[str]) -> None:
    """Move the files the job ``key`` wrote (paths relative to its staging folder) into the run's staging,
    then delete the job's folder."""
    job = staging / JOBS_FOLDER / key
    for rel in written:
        dst = staging / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(job / rel, dst)
    shutil.rmtree(job)


def discard_staging(staging: Path) -> None:
    """Delete a staging folder unless it is being published (then the next run completes it)."""
    if staging.exists() and not (staging / _PUBLISHING_MARKER).exists():
        shutil.rmtree(staging, ignore_errors=True)


def _move_into_place(src: Path, dst: Path) -> None:
    try:
        os.replace(src, dst)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
        # staging on another file system: copy beside the target, then rename (still atomic per file)
        tmp = dst.with_name(f".{dst.name}.publishing")
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
        src.unlink()


def publish(staging: Path, output_root: Path) -> list[Path]:
    """Move every staged file into ``output_root`` (atomic rename per file); return the published paths.

    Raises ``OSError`` naming the real destination folder if a move fails; the staging folder then stays
    marked as publishing and the next run completes the publication.
    """
    atomic_write_text(staging / _PUBLISHING_MARKER, json.dumps({"output_root": str(output_root)}) + "\n")
    published = []
    for src in _staged_files(staging):
        dst = output_root / src.relative_to(staging)
        try:
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.chmod(src, 0o644)
            _move_into_place(src, dst)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot write {dst.parent} ({exc.strerror or exc}); the finished results "
                                     f"wait in {staging} and the next run moves them into place") from None
        published.append(dst)
    for folder in OUTPUT_FOLDERS:
        make_world_readable(output_root / folder)
    shutil.rmtree(staging)
    return published
