"""The typed record of one run, from the worker that ran it to the report that shows it.

A :class:`RunRecord` holds what a run produced, grouped by kind: the recipe
(:class:`~compare.core.specs.RunSpec`), its status, the environment it ran in, a
summary of the dataset (:class:`DatasetSummary`), the timings
(:class:`Timings`), memory (:class:`Memory`), the estimated trajectory
(:class:`TrajectoryRecord`), the final map (:class:`hybrid.contract.LandmarkEstimates`),
the checkpoint series (:class:`CheckpointSeries`), the method's diagnostics
(:class:`Diagnostics`) and the scalar metrics that :mod:`compare.core.evaluate`
computed from them.

Saving is lossless: :func:`save_record` writes one ``.npz`` per run whose
arrays keep their dtypes and NaNs, plus a JSON document (NaN allowed) for the
scalars and strings; :func:`load_record` rebuilds the same typed record. A file
of another schema is refused with :class:`RecordSchemaError`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from compare.core.specs import RunSpec
from compare.data.io import atomic_write_bytes
from hybrid.contract import CellDistribution, LandmarkEstimates
from hybrid.data import Grid

__all__ = [
    "SCHEMA_VERSION", "CLOCKS", "THREADED_EXCESS", "STATUS_OK", "STATUS_FAILED",
    "STATUS_SKIPPED", "STATUS_TIMEOUT",
    "STATUSES", "RecordSchemaError", "DatasetSummary", "Timings", "Memory",
    "TrajectoryRecord", "CheckpointSeries", "Diagnostics", "RunRecord", "save_record",
    "load_record", "record_to_bytes", "record_from_bytes",
]

#: Version of the run-record file layout; files of another version are refused.
SCHEMA_VERSION = 3

STATUS_OK, STATUS_FAILED, STATUS_SKIPPED, STATUS_TIMEOUT = "ok", "failed", "skipped", "timeout"
#: Every status a run can end with.
STATUSES = (STATUS_OK, STATUS_FAILED, STATUS_SKIPPED, STATUS_TIMEOUT)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


class RecordSchemaError(ValueError):
    """A run-record file of another schema version (or not a run record at all)."""


@dataclass
class DatasetSummary:
    """What the report needs to know about the dataset a run used (no per-step data).

    Attributes
    ----------
    name, label : str
        The dataset's own name and the recipe's label.
    n_steps : int
    sensor : str
        ``"range_bearing"`` or ``"range_only"``.
    grid : Grid
        The dataset's domain and pose grid.
    has_truth : bool
        Ground-truth poses and landmarks are known.
    n_landmarks, n_mapped_truth, n_measurements : int
        Landmarks in the dataset, of them non-anchor landmarks with a true position, and
        measurements.
    anchor_ids : ndarray of int64, shape (K,)
    anchors_known : bool
        The anchors' positions are given a priori (no anchor error to report then).
    truth_ids, truth_xy : ndarray, shapes (L,) and (L, 2), or None
        True landmark positions (m), kept for maps of at most ``CURVE_CAP`` landmarks.
    true_poses : ndarray, shape (T + 1, 3), or None
        ``(x, y, phi)`` (m, m, rad).
    times : ndarray, shape (T + 1,), or None
        Time stamps (s).
    n_in_map, n_seen : ndarray of int64, shape (T,)
        After each step: distinct landmarks seen so far (the map's size) and landmarks
        measured in that step.
    """

    name: str
    label: str
    n_steps: int
    sensor: str
    grid: Grid
    has_truth: bool
    n_landmarks: int
    n_mapped_truth: int
    n_measurements: int
    anchor_ids: IntArray
    anchors_known: bool = False
    truth_ids: IntArray | None = None
    truth_xy: Array | None = None
    true_poses: Array | None = None
    times: Array | None = None
    n_in_map: IntArray | None = None
    n_seen: IntArray | None = None


#: Process CPU time above thread CPU time by more than this fraction (and 1 ms) means the
#: method ran threads of its own (BLAS, TBB): its CPU clock is then the process's.
THREADED_EXCESS = 0.02
#: Clocks a per-step time can be read on.
CLOCKS = ("cpu", "wall")


@dataclass
class Timings:
    """Where a run's time went (seconds unless the name says ns).

    Three clocks are read around every ``Mapper.step`` call: wall time
    (``time.perf_counter_ns``), the calling thread's CPU time (``time.thread_time_ns``)
    and the worker process's CPU time (``time.process_time_ns``, every thread). The
    run's CPU clock (:attr:`cpu_clock`) is the thread's unless the process used
    measurably more (:data:`THREADED_EXCESS`): then the method ran threads of its own and
    the process clock counts them. CPU time is what ratios and slopes use by default: on
    a shared machine wall time also measures the other processes.

    Attributes
    ----------
    step_ns : ndarray of int64, shape (steps done,)
        Wall time of each ``Mapper.step`` call: the method's cost.
    step_thread_ns, step_process_ns : ndarray of int64, shape (steps done,) or None
        Thread and process CPU time of each call (None in records without them).
    startup_s : float
        Before the run: the worker process's start-up (its age when the run began,
        first run of a process only), importing the method's module and the
        environment query.
    dataset_s : float
        Building (and validating) the dataset.
    construct_s, warmup_s, finish_s : float
        Constructing the mapper, :meth:`~hybrid.contract.Mapper.warm_up` (compiling or
        loading its kernels, outside the steps), ``Mapper.finish`` (the batch smoother's
        optimisation happens there).
    construct_cpu_s, finish_cpu_s : float
        The same two on the process's CPU clock.
    query_s : float
        The method answering the harness's queries during the run: the pose mean after
        every step, the pose covariance and the landmark means at checkpoints.
    final_query_s : float
        The method's final answer: ``landmarks()`` with covariances, ``anchors()`` and the
        smoothed trajectory (its own column: a smoother's marginals are costly).
    eval_s : float
        The harness's evaluation of the record (metrics).
    wall_s : float
        The whole run in the worker from the dataset build on, evaluation included.
    load_start, load_end : tuple of 3 floats
        ``os.getloadavg()`` (1, 5, 15 min) when the run started and ended (NaN where the
        platform has none).
    cpu_count : int
        Cores of the machine (``os.cpu_count()``).
    """

    step_ns: IntArray
    step_thread_ns: IntArray | None = None
    step_process_ns: IntArray | None = None
    startup_s: float = 0.0
    dataset_s: float = 0.0
    construct_s: float = 0.0
    warmup_s: float = 0.0
    finish_s: float = 0.0
    construct_cpu_s: float = math.nan
    finish_cpu_s: float = math.nan
    query_s: float = 0.0
    final_query_s: float = 0.0
    eval_s: float = 0.0
    wall_s: float = 0.0
    load_start: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    load_end: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    cpu_count: int = 0

    @property
    def cpu_clock(self) -> str:
        """``"thread"`` or ``"process"``: which CPU clock the run's CPU times are read on
        (``"none"`` in a record without CPU times)."""
        if self.step_thread_ns is None or self.step_process_ns is None:
            return "none"
        th = float(np.sum(self.step_thread_ns))
        pr = float(np.sum(self.step_process_ns))
        return "process" if pr > th * (1.0 + THREADED_EXCESS) + 1e6 else "thread"

    @property
    def step_cpu_ns(self) -> IntArray | None:
        """CPU time of each step call on :attr:`cpu_clock` (None without CPU times)."""
        clock = self.cpu_clock
        if clock == "none":
            return None
        return self.step_process_ns if clock == "process" else self.step_thread_ns

    def step_times_ns(self, clock: str = "cpu") -> IntArray:
        """Per-step times on ``clock`` (``"cpu"``, falling back to wall time in a record
        without CPU times, or ``"wall"``), shape (steps done,)."""
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        cpu = self.step_cpu_ns if clock == "cpu" else None
        return self.step_ns if cpu is None else cpu

    @property
    def step_total_s(self) -> float:
        """Sum of the step calls, wall time (s)."""
        return float(np.sum(self.step_ns)) * 1e-9

    @property
    def step_cpu_total_s(self) -> float:
        """Sum of the step calls on the CPU clock (s; NaN without CPU times)."""
        cpu = self.step_cpu_ns
        return math.nan if cpu is None else float(np.sum(cpu)) * 1e-9

    @property
    def method_s(self) -> float:
        """The method's own work, wall time: construction, steps and ``finish`` (s)."""
        return self.construct_s + self.step_total_s + self.finish_s

    @property
    def method_cpu_s(self) -> float:
        """The method's own work on the CPU clock (s; NaN without CPU times). A run's
        budget counts construction and steps on the process clock."""
        return self.construct_cpu_s + self.step_cpu_total_s + self.finish_cpu_s

    @property
    def budgeted_s(self) -> float:
        """What a run's budget counts (s): the process CPU time of the construction and the
        steps (wall time in a record without CPU times)."""
        if self.step_process_ns is None:
            return self.construct_s + self.step_total_s
        return self.construct_cpu_s + float(np.sum(self.step_process_ns)) * 1e-9

    @property
    def harness_s(self) -> float:
        """Wall time of the run that is the harness's own: not the dataset build, the
        warm-up, the method's work, its queries or its final answer (s). That is the
        bookkeeping around the steps and the evaluation."""
        return max(self.wall_s - self.dataset_s - self.warmup_s - self.method_s
                   - self.query_s - self.final_query_s, 0.0)

    @property
    def max_load(self) -> float:
        """The larger 1-minute load average of the run's start and end."""
        vals = [v for v in (self.load_start[0], self.load_end[0]) if math.isfinite(v)]
        return max(vals) if vals else math.nan


@dataclass
class Memory:
    """Peak resident memory of the worker (MB) and how it was measured."""

    peak_rss_mb: float = math.nan
    baseline_rss_mb: float = math.nan
    mapper_rss_mb: float = math.nan
    method: str = ""


@dataclass
class TrajectoryRecord:
    """The run's pose estimates.

    Attributes
    ----------
    online : ndarray, shape (steps done + 1, 3)
        The pose mean after each step (pose 0 is the prior); NaN rows where the method
        has no online estimate.
    smoothed : ndarray, shape (steps done + 1, 3), or None
        ``Mapper.trajectory()`` after ``finish`` (smoothers).
    cov_steps : ndarray of int64, shape (C,)
        Steps at which the pose covariance was queried (the checkpoints).
    cov : ndarray, shape (C, 3, 3), or None
        Pose covariances there (NaN where the method gave none).
    online_valid : bool
        False for offline smoothers, whose estimates before ``finish`` are only initial
        values (per-step errors and consistency are then not applicable).
    """

    online: Array
    smoothed: Array | None = None
    cov_steps: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cov: Array | None = None
    online_valid: bool = True

    @property
    def final(self) -> Array:
        """The trajectory to evaluate: smoothed when there is one, else the online poses."""
        return self.online if self.smoothed is None else self.smoothed


@dataclass
class CheckpointSeries:
    """Landmark accuracy at checkpoints during the run (simulation: against the truth).

    Attributes
    ----------
    steps : ndarray of int64, shape (C,)
        Steps after which the estimates were read; the last is after ``finish``.
    resolution : int
        Spacing of the checkpoints (steps): a convergence step ``s`` means "between
        ``s - resolution`` and ``s``" (1: exact).
    rmse, coverage : ndarray, shape (C,)
        Landmark RMSE (m) of the landmarks seen so far, fraction seen.
    p_mean : ndarray, shape (C,), or None
        Discrete methods: mean probability on the true cell.
    ids : ndarray of int64, shape (L,)
        The tracked (non-anchor) landmarks.
    conv_step, conv_p_step : ndarray of int64, shape (L,)
        First checkpoint step after which the error stays below ``error_threshold``
        (P(true cell) above ``p_threshold``), -1 if never; ``conv_p_step`` None for
        continuous methods.
    error, p_true : ndarray, shape (C, L), or None
        Per-landmark curves, kept for at most ``CURVE_CAP`` landmarks.
    error_threshold, p_threshold : float
    """

    steps: IntArray
    resolution: int
    rmse: Array
    coverage: Array
    ids: IntArray
    conv_step: IntArray
    error_threshold: float
    p_threshold: float
    p_mean: Array | None = None
    conv_p_step: IntArray | None = None
    error: Array | None = None
    p_true: Array | None = None


@dataclass
class Diagnostics:
    """What the method and the harness reported besides estimates.

    Attributes
    ----------
    warnings : list of str
        Distinct warnings raised during the run (``Category: message``), at most 20.
    stats : dict of str to float
        ``Mapper.stats()`` at the end.
    steps_done : int
        Steps consumed (fewer than the dataset's when the run timed out or failed).
    failed_step : int or None
    error, traceback, reason : str or None
        Why the run failed, timed out or was skipped.
    """

    warnings: list[str] = field(default_factory=list)
    stats: dict[str, float] = field(default_factory=dict)
    steps_done: int = 0
    failed_step: int | None = None
    error: str | None = None
    traceback: str | None = None
    reason: str | None = None


@dataclass
class RunRecord:
    """Everything one run produced (see the module notes).

    Attributes
    ----------
    spec : RunSpec
    status : {"ok", "failed", "skipped", "timeout"}
    environment : dict
        Host, process id, library versions.
    config : dict
        The configuration the method ran with (its defaults, the comparison defaults and
        the spec's overrides applied; ``dataclasses.asdict`` of the mapper's config).
    dataset : DatasetSummary or None
    timings : Timings or None
    memory : Memory
    trajectory : TrajectoryRecord or None
    final : LandmarkEstimates or None
        The map at the end (covariances and cell distributions where the method has them).
    anchors : LandmarkEstimates or None
        The anchors at the end (:meth:`hybrid.contract.Mapper.anchors`).
    checkpoints : CheckpointSeries or None
    diagnostics : Diagnostics
    metrics : dict of str to float
        Scalar metrics from :func:`compare.core.evaluate.evaluate` (NaN where not applicable).
    """

    spec: RunSpec
    status: str = STATUS_OK
    environment: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    dataset: DatasetSummary | None = None
    timings: Timings | None = None
    memory: Memory = field(default_factory=Memory)
    trajectory: TrajectoryRecord | None = None
    final: LandmarkEstimates | None = None
    anchors: LandmarkEstimates | None = None
    checkpoints: CheckpointSeries | None = None
    diagnostics: Diagnostics = field(default_factory=Diagnostics)
    metrics: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")

    @property
    def run_id(self) -> str:
        """The spec's run id."""
        return self.spec.run_id

    @property
    def ok(self) -> bool:
        """The run finished."""
        return self.status == STATUS_OK

    @property
    def stats(self) -> dict[str, float]:
        """The mapper's counters (``diagnostics.stats``)."""
        return self.diagnostics.stats

    @property
    def error(self) -> str | None:
        """The failure's one-line error, if any."""
        return self.diagnostics.error

    @property
    def reason(self) -> str | None:
        """Why the run was skipped or stopped, if it was."""
        return self.diagnostics.reason

    @property
    def traceback(self) -> str | None:
        """The failure's traceback, if any."""
        return self.diagnostics.traceback


# ============================================================================ save / load
_NESTED = {"dataset": DatasetSummary, "timings": Timings, "memory": Memory,
           "trajectory": TrajectoryRecord, "checkpoints": CheckpointSeries,
           "diagnostics": Diagnostics}


def _split(obj: Any, prefix: str, arrays: dict[str, np.ndarray]) -> Any:
    """Plain-JSON form of ``obj`` with every ndarray moved to ``arrays`` under a path."""
    if isinstance(obj, np.ndarray):
        arrays[prefix] = obj
        return {"__array__": prefix}
    if isinstance(obj, Grid):
        return {"__grid__": obj.as_array().tolist()}
    if isinstance(obj, LandmarkEstimates | CellDistribution):
        kind = type(obj).__name__
        return {"__" + kind + "__": {f.name: _split(getattr(obj, f.name), f"{prefix}/{f.name}",
                                                    arrays)
                                     for f in dataclasses.fields(obj)}}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _split(getattr(obj, f.name), f"{prefix}/{f.name}", arrays)
                for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _split(v, f"{prefix}/{k}", arrays) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_split(v, f"{prefix}/{i}", arrays) for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _join(obj: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__array__"}:
            return arrays[obj["__array__"]]
        if set(obj) == {"__grid__"}:
            return Grid.from_array(obj["__grid__"])
        if set(obj) == {"__LandmarkEstimates__"}:
            return LandmarkEstimates(**_join(obj["__LandmarkEstimates__"], arrays))
        if set(obj) == {"__CellDistribution__"}:
            return CellDistribution(**_join(obj["__CellDistribution__"], arrays))
        return {k: _join(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, arrays) for v in obj]
    return obj


def record_to_bytes(record: RunRecord) -> bytes:
    """The ``.npz`` bytes of a record (arrays with their dtypes, a JSON document)."""
    arrays: dict[str, np.ndarray] = {}
    doc = {"schema_version": SCHEMA_VERSION, "run_id": record.run_id,
           "spec": record.spec.to_dict(), "status": record.status,
           "environment": _split(record.environment, "environment", arrays),
           "config": _split(record.config, "config", arrays),
           "metrics": {k: _split(v, f"metrics/{k}", arrays) for k, v in record.metrics.items()}}
    for name in _NESTED:
        doc[name] = _split(getattr(record, name), name, arrays)
    doc["final"] = _split(record.final, "final", arrays)
    doc["anchors"] = _split(record.anchors, "anchors", arrays)
    buf = io.BytesIO()
    keys = {f"a{i}": k for i, k in enumerate(arrays)}
    doc["array_keys"] = keys
    payload = {f"a{i}": np.asarray(v) for i, v in enumerate(arrays.values())}
    payload["record_json"] = np.frombuffer(json.dumps(doc, allow_nan=True).encode(),
                                           dtype=np.uint8)
    np.savez_compressed(buf, **payload)  # type: ignore[arg-type]  # numpy stub: **kwds meet allow_pickle: bool
    return buf.getvalue()


def record_from_bytes(data: bytes, *, where: str = "run record") -> RunRecord:
    """Inverse of :func:`record_to_bytes`.

    Raises
    ------
    RecordSchemaError
        Not a run record, or one of another schema version (naming ``where``).
    """
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            doc = json.loads(bytes(z["record_json"]).decode())
            version = doc.get("schema_version")
            if version != SCHEMA_VERSION:
                raise RecordSchemaError(f"{where}: run-record schema {version!r}, this version "
                                        f"of splam reads schema {SCHEMA_VERSION}")
            arrays = {path: z[key] for key, path in doc["array_keys"].items()}
    except RecordSchemaError:
        raise
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise RecordSchemaError(f"{where}: not a readable run record ({exc})") from exc
    kw: dict[str, Any] = {}
    for name, cls in _NESTED.items():
        v = _join(doc.get(name), arrays)
        kw[name] = None if v is None else cls(**v)
    kw["final"] = _join(doc.get("final"), arrays)
    kw["anchors"] = _join(doc.get("anchors"), arrays)
    return RunRecord(spec=RunSpec.from_dict(doc["spec"]), status=doc["status"],
                     environment=_join(doc.get("environment") or {}, arrays),
                     config=_join(doc.get("config") or {}, arrays),
                     metrics={k: _join(v, arrays) for k, v in (doc.get("metrics") or {}).items()},
                     **kw)


def save_record(path: str | Path, record: RunRecord) -> Path:
    """Write a record atomically to ``path`` (``.npz``); returns the path."""
    p = Path(path)
    atomic_write_bytes(p, record_to_bytes(record))
    return p


def load_record(path: str | Path) -> RunRecord:
    """Read a record written by :func:`save_record` (errors name the file)."""
    p = Path(path)
    return record_from_bytes(p.read_bytes(), where=str(p))
