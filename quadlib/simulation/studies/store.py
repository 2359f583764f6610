"""A study's rows as a Parquet dataset: one folder per study, written partition by partition, atomically.

Layout of a store folder::

    _study.json              the definition (JSON) and its hash; written once, when the store is created
    rows/part-00001-<id>.parquet    tidy rows, one per run (factors as columns, then status and metrics)
    series/part-00001-<id>.parquet  time series of the same runs (long format: run_id + the kind's series
                                    columns), only when the study keeps series

Every partition file is written by quadlib.core.io.atomic_write (a temporary file in its own folder moved into
place with ``os.replace``, mode 0644), the series partition before the rows partition of the same name: a partition
exists whole or not at all, and a rows partition is the commit of its runs.  Opening a store removes what an
interrupted writer can leave behind (temporary files, series partitions without their rows partition), so
an interrupted study leaves a consistent store and a rerun continues with the runs not stored yet.

A store belongs to ONE study definition computed by ONE version of the code: the definition's hash and the
code's fingerprint (:func:`quadlib.core.fingerprint.code_fingerprint`: the package's source files and the versions of
its numerical libraries) are in ``_study.json`` and in the schema metadata of every partition, and a store written
by another definition or by other code is refused (:class:`StoreMismatchError`), never mixed or resumed: rows that
other code computed are not this code's results.
While a study writes, it holds an exclusive lock on ``<store>/.lock``; a second writer is refused.
"""
from __future__ import annotations

import fcntl
import json
import logging
import uuid
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from quadlib.core.fingerprint import code_fingerprint
from quadlib.core.io import atomic_write
from quadlib.simulation.studies.design import StudyDefinition
from quadlib.simulation.studies.kinds import RunRecord

log = logging.getLogger(__name__)

SIDECAR = "_study.json"
ROWS = "rows"
SERIES = "series"
LOCK = ".lock"
#: Format tag of ``_study.json``.
STORE_FORMAT = "quadlib-study/1"
#: Schema-metadata keys of every partition: the definition hash and the code fingerprint.
HASH_KEY = b"quadlib.study.definition_hash"
CODE_KEY = b"quadlib.study.code_fingerprint"


class StoreMismatchError(ValueError):
    """The folder holds a store of another study definition or of other code (or is no study store at all)."""


def _arrow_type(name: str) -> pa.DataType:
    return {"string": pa.string(), "bool": pa.bool_(), "float64": pa.float64(), "int64": pa.int64()}[name]


def _parts(folder: Path) -> list[Path]:
    return sorted(folder.glob("part-*.parquet"))


class StudyStore:
    """The Parquet store of one study definition; use :meth:`open` (a context manager holding the lock)."""

    def __init__(self, path: Path, definition: StudyDefinition, lock_fh) -> None:
        self.path = path
        self.definition = definition
        self._lock_fh = lock_fh
        kind = definition.kind
        meta = {HASH_KEY: definition.definition_hash.encode(), CODE_KEY: code_fingerprint().encode(),
                b"quadlib.study.name": definition.name.encode()}
        self.schema = pa.schema([pa.field(n, _arrow_type(t)) for n, t in kind.columns()], metadata=meta)
        self.series_schema = pa.schema([pa.field("run_id", pa.string())]
                                       + [pa.field(c, pa.float64()) for c in kind.series], metadata=meta)

    # --- opening ----------------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, definition: StudyDefinition) -> "StudyStore":
        """Create the store of ``definition`` at ``path``, or open it if it is that definition's store.

        Refuses (:class:`StoreMismatchError`) a store of another definition and a non-empty folder that is no
        study store (:func:`check_store`), and a store whose lock another process holds.  Cleans what an
        interrupted writer left.
        """
        path = Path(path)
        exists = check_store(path, definition)
        path.mkdir(parents=True, exist_ok=True)
        lock_fh = open(path / LOCK, "a+")                                  # noqa: SIM115 - held while writing
        try:
            fcntl.flock(lock_fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock_fh.close()
            raise ValueError(f"study store {str(path)!r} is being written by another process (lock "
                             f"{LOCK} held)") from None
        try:
            store = cls(path, definition, lock_fh)
            if not exists:
                d = definition
                text = json.dumps({"format": STORE_FORMAT, "definition_hash": d.definition_hash,
                                   "code_fingerprint": code_fingerprint(), "definition": d.describe(),
                                   "columns": d.kind.columns()}, indent=2) + "\n"
                atomic_write(path / SIDECAR, lambda fh: fh.write(text.encode()))
            for sub in (ROWS, SERIES):
                (path / sub).mkdir(exist_ok=True)
            store._clean()
        except BaseException:
            lock_fh.close()
            raise
        return store

    def _clean(self) -> None:
        """Remove temporary files and series partitions whose rows partition is missing."""
        for sub in (ROWS, SERIES):
            for tmp in (self.path / sub).glob(".*.tmp"):
                log.info("removing %s (left by an interrupted writer)", tmp)
                tmp.unlink()
        committed = {p.name for p in _parts(self.path / ROWS)}
        for part in _parts(self.path / SERIES):
            if part.name not in committed:
                log.info("removing %s (its rows partition was never written)", part)
                part.unlink()

    def close(self) -> None:
        if self._lock_fh is not None and not self._lock_fh.closed:
            self._lock_fh.close()                                         # releases the flock

    def __enter__(self) -> "StudyStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- reading and writing -------------------------------------------------------------------------
    def stored_run_ids(self) -> set[str]:
        """Run ids of every stored row."""
        return stored_run_ids(self.path)

    def write_partition(self, records: Iterable[RunRecord]) -> Path | None:
        """Write the rows (and series) of ``records`` as one new partition; returns the rows file."""
        records = list(records)
        if not records:
            return None
        name = f"part-{len(_parts(self.path / ROWS)) + 1:05d}-{uuid.uuid4().hex[:8]}.parquet"
        series = [r for r in records if r.series is not None]
        if series:
            names = self.definition.kind.series
            lengths = [len(r.series[names[0]]) for r in series]
            columns = {"run_id": [r.row["run_id"] for r, n in zip(series, lengths) for _ in range(n)]}
            for c in names:
                columns[c] = pa.concat_arrays([pa.array(r.series[c], type=pa.float64()) for r in series])
            table = pa.table(columns, schema=self.series_schema)
            atomic_write(self.path / SERIES / name, lambda fh: pq.write_table(table, fh))
        rows = pa.Table.from_pylist([r.row for r in records], schema=self.schema)
        return atomic_write(self.path / ROWS / name, lambda fh: pq.write_table(rows, fh))


def check_store(path: str | Path, definition: StudyDefinition) -> bool:
    """Whether ``path`` holds the store of ``definition`` (``False``: no store there yet); creates nothing.

    Raises :class:`StoreMismatchError` when the folder holds the store of another definition or of other code
    (in its ``_study.json`` or in any partition's metadata) or is a non-empty folder without ``_study.json``.
    """
    if not isinstance(definition, StudyDefinition):
        raise ValueError(f"definition must be a StudyDefinition, got {type(definition).__name__}")
    path, d = Path(path), definition
    if path.exists() and not path.is_dir():
        raise ValueError(f"study store {str(path)!r} is a file, not a folder")
    sidecar = path / SIDECAR
    if not sidecar.exists():
        if path.is_dir() and any(p.name != LOCK for p in path.iterdir()):
            raise StoreMismatchError(f"{str(path)!r} is not empty and holds no {SIDECAR}: it is no quadlib study "
                                     f"store; choose another output folder")
        return False
    info = json.loads(sidecar.read_text(encoding="utf-8"))
    if info.get("format") != STORE_FORMAT or info.get("definition_hash") != d.definition_hash:
        other = info.get("definition", {})
        raise StoreMismatchError(
            f"the store at {str(path)!r} was written by another study definition (study {other.get('name')!r}, "
            f"hash {info.get('definition_hash')}), not by study {d.name!r} (hash {d.definition_hash}); rows of "
            f"different definitions are never mixed: use another output folder or delete that one")
    code = code_fingerprint()
    if info.get("code_fingerprint") != code:
        raise StoreMismatchError(
            f"the store at {str(path)!r} holds rows computed by other code (code fingerprint "
            f"{info.get('code_fingerprint')}, this code {code}: quadlib's source files or the versions of "
            f"CasADi/NumPy/SciPy differ); they are not this code's results and are not resumed: use another output "
            f"folder or delete that one")
    for part in _parts(path / ROWS) + _parts(path / SERIES):
        meta = pq.read_schema(part).metadata or {}
        found, found_code = meta.get(HASH_KEY, b"").decode(), meta.get(CODE_KEY, b"").decode()
        if found != d.definition_hash or found_code != code:
            raise StoreMismatchError(f"partition {str(part)!r} was written by study definition {found!r} with code "
                                     f"{found_code!r}, not {d.definition_hash!r} with {code!r}: the store is mixed; "
                                     f"refusing it")
    return True


def stored_run_ids(path: str | Path) -> set[str]:
    """Run ids of every row stored at ``path`` (empty when there is no store)."""
    ids: set[str] = set()
    for part in _parts(Path(path) / ROWS):
        ids.update(pq.read_table(part, columns=["run_id"]).column("run_id").to_pylist())
    return ids


def _read(folder: Path) -> pa.Table:
    parts = _parts(folder)
    if not parts:
        raise ValueError(f"no partitions in {str(folder)!r}")
    return pa.concat_tables([pq.read_table(p) for p in parts])


def read_definition(path: str | Path) -> dict:
    """The ``_study.json`` of a store (definition, hash, columns)."""
    sidecar = Path(path) / SIDECAR
    if not sidecar.exists():
        raise ValueError(f"{str(path)!r} is no quadlib study store (no {SIDECAR})")
    return json.loads(sidecar.read_text(encoding="utf-8"))


def read_rows(path: str | Path) -> pa.Table:
    """Every stored row of the study store at ``path`` (a ``pyarrow.Table``; ``.to_pylist()`` for dicts)."""
    read_definition(path)
    return _read(Path(path) / ROWS)


def read_series(path: str | Path) -> pa.Table:
    """Every stored time series of the study store at ``path`` (long format, keyed by ``run_id``)."""
    read_definition(path)
    return _read(Path(path) / SERIES)
