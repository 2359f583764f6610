"""Parameter studies: factors x seeds, each run a pure function -> one tidy row, on Dask, stored in Parquet.

* :mod:`~quadlib.simulation.studies.kinds` -- run kinds registered by name (:data:`RUN_KINDS`,
  :func:`register_run_kind`): factors, metric columns, the pure run function; :func:`execute_run`.
* :mod:`~quadlib.simulation.studies.design` -- :class:`StudyDefinition` (grid or seeded random sample x seeds).
* :mod:`~quadlib.simulation.studies.store` -- the Parquet store (atomic partitions, resumable, one definition).
* :mod:`~quadlib.simulation.studies.engine` -- :func:`run_study` on a LocalCluster or an existing cluster.
* :mod:`~quadlib.simulation.studies.formation_kind` -- the ``'formation'`` run kind (chapter 5).
* :mod:`~quadlib.simulation.studies.catalog` -- the named studies (:data:`STUDIES`, full and quick sizes).
"""
from quadlib.simulation.studies.catalog import STUDIES, get_study
from quadlib.simulation.studies.design import Levels, Range, RunPoint, StudyDefinition
from quadlib.simulation.studies.engine import (SCHEDULER_ENV, SchedulerUnreachableError, StudyReport, dask_client,
                                               run_study)
from quadlib.simulation.studies.kinds import (RUN_KINDS, FactorSpec, MetricSpec, RunKind, RunOutput, RunRecord,
                                              execute_run, get_run_kind, register_run_kind)
from quadlib.simulation.studies.store import StoreMismatchError, StudyStore, read_definition, read_rows, read_series

__all__ = ["STUDIES", "get_study", "Levels", "Range", "RunPoint", "StudyDefinition", "SCHEDULER_ENV",
           "SchedulerUnreachableError", "StudyReport", "dask_client", "run_study", "RUN_KINDS", "FactorSpec",
           "MetricSpec", "RunKind", "RunOutput", "RunRecord", "execute_run", "get_run_kind", "register_run_kind",
           "StoreMismatchError", "StudyStore", "read_definition", "read_rows", "read_series"]
