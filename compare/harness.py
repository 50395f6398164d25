"""The comparison harness: the public names of its modules in one place.

The harness is split by concern:

* :mod:`compare.specs`: what a run is (:class:`DatasetSpec`, :class:`RunSpec`) and how
  its method and configuration are resolved;
* :mod:`compare.runner`: running and measuring one run (:func:`run_method`, the worker
  entry points);
* :mod:`compare.record`: the typed, lossless run record (:class:`RunRecord`);
* :mod:`compare.evaluate`: every metric of a run, the reference on data without ground
  truth, aggregates over seeds and sizes;
* :mod:`compare.sweep`: many runs in worker processes or on Dask, budgets, resume,
  interrupts (:func:`run_sweep`);
* :mod:`compare.report`: rendering (tables, figures, files).
"""

from __future__ import annotations

from compare.evaluate import CURVE_CAP, REFERENCE_METHOD
from compare.io import to_tum
from compare.record import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_SKIPPED,
    STATUS_TIMEOUT,
    RecordSchemaError,
    RunRecord,
)
from compare.runner import environment, execute, execute_subprocess, run_method
from compare.specs import DatasetSpec, RunSpec, build_config, config_type, resolve_method
from compare.sweep import (
    SchedulerUnreachable,
    SweepFailed,
    SweepInterrupted,
    SweepWriteError,
    check_scheduler,
    load_results,
    project_time,
    run_sweep,
    scaling_specs,
    write_result,
)

#: The former name of :class:`RunRecord`.
RunResult = RunRecord

__all__ = [
    "CURVE_CAP", "REFERENCE_METHOD", "STATUS_OK", "STATUS_FAILED", "STATUS_SKIPPED",
    "STATUS_TIMEOUT", "DatasetSpec", "RunSpec", "RunRecord", "RunResult", "RecordSchemaError",
    "resolve_method", "build_config", "config_type", "run_method", "execute",
    "execute_subprocess", "run_sweep", "project_time", "load_results", "write_result",
    "scaling_specs", "to_tum", "environment", "SweepInterrupted", "SweepWriteError",
    "SweepFailed", "SchedulerUnreachable", "check_scheduler",
]
