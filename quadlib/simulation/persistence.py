"""ONE persistence for the results of both engines: a dataclass of arrays saved to and loaded from one ``.npz``.

:class:`SavedArrays` is a mixin for the result dataclasses (:class:`quadlib.simulation.closed_loop.Result`,
:class:`quadlib.simulation.formation.FormationResult`).  A subclass declares which of its fields are

* ``ARRAY_DICTS``: dicts of arrays, stored one array per entry under ``<prefix><key>``;
* ``JSON_FIELDS``: JSON-able values (counters, metadata), stored together as one JSON string under ``_json``;

every other field is an array (``None`` is left out of the file and loads back as ``None``).  The file is
written with the package's atomic writer (:func:`quadlib.core.io.atomic_write`, mode 0644) and read without
pickles.  Attributes that are not fields (e.g. ``wall_time_s``) are not saved.
"""
from __future__ import annotations

import json
from dataclasses import MISSING, fields
from pathlib import Path
from typing import ClassVar

import numpy as np

from quadlib.core.io import atomic_write

#: Key of the JSON part of a saved result.
JSON_KEY = "_json"


class SavedArrays:
    """Mixin: ``save(path)`` / ``load(path)`` of a dataclass of arrays (module docstring)."""

    #: field name -> key prefix of its entries, for fields that are dicts of arrays
    ARRAY_DICTS: ClassVar[dict[str, str]] = {}
    #: fields stored as JSON
    JSON_FIELDS: ClassVar[tuple[str, ...]] = ("counters", "meta")
    #: JSON fields a file may lack (added later: older files load with the field's default)
    OPTIONAL_JSON_FIELDS: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def _array_fields(cls) -> list:
        return [f for f in fields(cls) if f.name not in cls.ARRAY_DICTS and f.name not in cls.JSON_FIELDS]

    def save(self, path: str | Path) -> Path:
        """Write the result to ONE compressed ``.npz`` file at ``path``, atomically; returns the path."""
        arrays: dict[str, np.ndarray] = {}
        for f in self._array_fields():
            value = getattr(self, f.name)
            if value is not None:
                arrays[f.name] = value
        for name, prefix in self.ARRAY_DICTS.items():
            arrays.update({f"{prefix}{key}": value for key, value in getattr(self, name).items()})
        extra = {name: getattr(self, name) for name in self.JSON_FIELDS}
        arrays[JSON_KEY] = np.array(json.dumps(extra, sort_keys=True))
        return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))

    @classmethod
    def load(cls, path: str | Path):
        """Read a result written by :meth:`save` (no pickles); a file that is not one raises ``ValueError``."""
        path = Path(path)
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            if JSON_KEY not in names:
                raise ValueError(f"{path} is not a saved {cls.__name__} (no {JSON_KEY!r} entry)")
            kw = json.loads(str(data[JSON_KEY]))
            missing = [k for k in cls.JSON_FIELDS if k not in kw and k not in cls.OPTIONAL_JSON_FIELDS]
            for f in cls._array_fields():
                if f.name in names:
                    kw[f.name] = data[f.name]
                elif f.default is MISSING:
                    missing.append(f.name)
            if missing:
                raise ValueError(f"{path} is not a saved {cls.__name__}: missing {missing}")
            for name, prefix in cls.ARRAY_DICTS.items():
                kw[name] = {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}
        return cls(**kw)
