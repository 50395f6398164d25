"""Running one method on one dataset and measuring it: :func:`run_method` and the worker
entry points :func:`execute` / :func:`execute_subprocess`.

What is measured
----------------
* Time: three clocks around the contract's ``step`` call only, the method's cost: wall
  time (``time.perf_counter_ns``), the thread's and the process's CPU time
  (:class:`~compare.core.record.Timings`, whose ``cpu_clock`` picks the process clock where
  the method ran threads of its own). The steps come from a validated ``Dataset`` and are
  passed with ``checked=True`` (the input checks ran once, at the data build), and the
  mapper's :meth:`~hybrid.contract.Mapper.warm_up` compiles or loads its kernels before
  the first step. Everything else is timed apart: start-up (process age at the first run,
  imports), the data build, the warm-up, the method's answers to the harness's queries
  during the run (the pose mean after every step, the pose covariance and the landmark
  *means* at checkpoints: :meth:`~hybrid.contract.Mapper.landmark_means`, no marginal
  covariances), the final answer (``landmarks()`` with covariances, ``anchors()``, the
  smoothed trajectory), the evaluation, and the harness's own bookkeeping. The load
  average is read when the run starts and ends.
* Budget: with ``budget_s`` the run stops after the first step that ends past the
  budget of the method's CPU time (construction and steps: not the data build, the
  warm-up or the harness's work; other processes do not inflate it); it is recorded as
  ``timeout`` with its partial timings and estimates (``finish`` is not called).
* Memory: the resident-set high-water mark of the worker process. On Linux it
  is reset (``/proc/self/clear_refs``) after the dataset is built, so
  ``peak_rss_mb`` is the peak while the mapper ran (it includes the
  interpreter, the imported libraries and the dataset, reported as
  ``baseline_rss_mb``; ``mapper_rss_mb`` is the difference). Elsewhere
  ``resource.getrusage(...).ru_maxrss``. Each run gets a fresh process so that
  one method's memory cannot hide another's.
* Accuracy: :func:`compare.core.evaluate.evaluate` on the typed record.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from compare.core import evaluate as E
from compare.core.methods import COMPARISON_DEFAULTS, build_config, mapper_rng, resolve_method
from compare.core.record import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_TIMEOUT,
    DatasetSummary,
    Diagnostics,
    Memory,
    RunRecord,
    Timings,
    TrajectoryRecord,
    record_from_bytes,
    record_to_bytes,
)
from compare.core.specs import DatasetSpec, RunSpec
from compare.data.io import atomic_write_bytes, atomic_write_text
from compare.data.scenarios import build_dataset
from compare.data.simulate import map_growth  # one home: any dataset, anchors excluded
from compare.run.machine import environment
from hybrid.data import Dataset

__all__ = ["run_method", "execute", "execute_subprocess", "worker_init",
           "WORKER_THREADS", "worker_environment", "single_threaded_workers",
           "ProgressFile", "decode"]

#: Thread settings of numpy's BLAS (and OpenMP) that worker processes start with unless
#: the environment sets them: one thread, so that a method's CPU time is its own work (a
#: multi-threaded BLAS spins idle threads, and other processes on the machine make that
#: spinning cost CPU time) and every method runs on one core, as the others do.
WORKER_THREADS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def worker_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default ``os.environ``) with :data:`WORKER_THREADS` where it sets none."""
    out = dict(os.environ if env is None else env)
    for k, v in WORKER_THREADS.items():
        out.setdefault(k, v)
    return out


def single_threaded_workers() -> None:
    """Make the worker processes this process starts from now on single-threaded
    (:data:`WORKER_THREADS`, where the environment sets none). Numpy in this process keeps
    the threads it started with."""
    for k, v in WORKER_THREADS.items():
        os.environ.setdefault(k, v)


#: Seconds between progress-file updates inside a run.
PROGRESS_EVERY_S = 1.0


# ============================================================================ memory
def _status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's resident-set high-water mark (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_kb("VmHWM") is not None
    except OSError:
        return False


def _ru_maxrss_mb() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


# ============================================================================ progress
class ProgressFile:
    """A run's progress (``steps_done total``) in a small file the sweep polls.

    Works wherever the worker and the sweep share a file system (local processes, a Dask
    cluster on one machine or with a shared folder); writes at most once per
    :data:`PROGRESS_EVERY_S`.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self._last = 0.0

    def update(self, done: int, total: int, *, force: bool = False) -> None:
        """Record ``done`` of ``total`` steps."""
        if self.path is None:
            return
        now = time.monotonic()
        if force or now - self._last >= PROGRESS_EVERY_S:
            self._last = now
            try:
                atomic_write_text(self.path, f"{done} {total}\n")
            except OSError:
                self.path = None  # progress is a convenience; never fail a run for it

    @staticmethod
    def read(path: str | Path) -> tuple[int, int] | None:
        """``(done, total)`` from a progress file, or None."""
        try:
            a, b = Path(path).read_text().split()
            return int(a), int(b)
        except (OSError, ValueError):
            return None


# ============================================================================ one run
def _mapped_truth(ds: Dataset) -> tuple[np.ndarray, np.ndarray] | None:
    """Ids and true positions of the mapped (non-anchor) landmarks with a true position."""
    if ds.true_landmarks is None:
        return None
    mask = ~np.isin(ds.landmark_ids, ds.anchor_ids) & np.isfinite(ds.true_landmarks).all(1)
    return ds.landmark_ids[mask], ds.true_landmarks[mask]


def _summary(ds: Dataset, spec_ds: DatasetSpec, mapped: tuple | None) -> DatasetSummary:
    n_in_map, n_seen = map_growth(ds)
    anchors = np.asarray(ds.anchor_ids, dtype=np.int64)
    truth_ids = truth_xy = None
    if ds.true_landmarks is not None:
        truth_ids = np.asarray(ds.landmark_ids, dtype=np.int64)
        truth_xy = np.asarray(ds.true_landmarks, dtype=float)
    return DatasetSummary(
        name=str(ds.name), label=spec_ds.label(), n_steps=int(ds.n_steps),
        sensor=ds.sensor.value, grid=ds.domain, has_truth=bool(ds.has_ground_truth),
        n_landmarks=int(len(ds.landmark_ids)),
        n_mapped_truth=0 if mapped is None else int(len(mapped[0])),
        n_measurements=int(ds.n_measurements), anchor_ids=anchors,
        anchors_known=ds.anchor_positions is not None, truth_ids=truth_ids,
        truth_xy=truth_xy,
        true_poses=None if ds.true_poses is None else np.asarray(ds.true_poses, dtype=float),
        times=None if ds.times is None else np.asarray(ds.times, dtype=float),
        n_in_map=n_in_map, n_seen=n_seen)


def _load() -> tuple[float, float, float]:
    """``os.getloadavg()``, NaN where the platform has none."""
    try:
        a, b, c = os.getloadavg()
        return float(a), float(b), float(c)
    except (OSError, AttributeError):
        return math.nan, math.nan, math.nan


def _process_age_s() -> float:
    """Seconds since this process started (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError):
        return math.nan


def _harness_imports() -> None:
    """Import what the harness imports lazily (dataset analysis, metrics), so that the first
    run of a worker counts it in its start-up, not in its harness time."""
    import scipy.special  # noqa: F401  (compare.core.metrics' chi-square quantiles)


#: The first run in a process pays for the process's start-up (reported as ``startup_s``).
_first_run_in_process = True


def _drive(cls, cfg, ds: Dataset, seed: int, tracker: E.CheckpointTracker | None, every: int,
           budget_s: float | None, progress: ProgressFile, bar: Any) -> dict[str, Any]:
    """Construct the mapper, warm it up, feed the steps (timing only ``step``), finish,
    final query.

    The steps come from a validated :class:`~hybrid.data.Dataset` (its construction runs
    every check of :meth:`~hybrid.data.DatasetInfo.check_step` on all steps at once), so
    they are handed on with ``checked=True``: the timed call is the method's work only.
    The budget counts the method's time: the CPU time (process clock) of its construction
    and steps, which another process on the machine does not inflate.
    """
    T = ds.n_steps
    clock, th_clock, pr_clock = time.perf_counter_ns, time.thread_time_ns, time.process_time_ns
    t0, p0 = time.perf_counter(), pr_clock()
    mapper = cls(ds.info, cfg, rng=mapper_rng(seed))
    construct_s, construct_cpu_ns = time.perf_counter() - t0, pr_clock() - p0
    t0 = time.perf_counter()
    mapper.warm_up()
    warmup_s = time.perf_counter() - t0
    online = bool(getattr(cls, "online", True))
    poses = np.full((T + 1, 3), np.nan)
    n_ck = T // every + 2
    cov_steps = np.zeros(n_ck, dtype=np.int64)
    covs = np.full((n_ck, 3, 3), np.nan)
    any_cov = False
    step_ns = np.zeros(T, dtype=np.int64)
    thread_ns = np.zeros(T, dtype=np.int64)
    process_ns = np.zeros(T, dtype=np.int64)
    budget_ns = None if budget_s is None else float(budget_s) * 1e9
    used_ns = construct_cpu_ns
    q_ns = 0
    c = 0

    def checkpoint(t_done: int) -> None:
        nonlocal c, any_cov, q_ns
        a = clock()
        pe = mapper.pose()
        poses[t_done] = pe.mean
        if pe.cov is not None:
            covs[c] = pe.cov
            any_cov = True
        cov_steps[c] = t_done
        c += 1
        if tracker is None:
            q_ns += clock() - a
        else:
            means = mapper.landmark_means()
            q_ns += clock() - a
            tracker.record(t_done, means)

    if online:
        checkpoint(0)
    else:
        poses[0] = mapper.pose_mean()
    done = 0
    timed_out = False
    for t in range(T):
        step = ds.step(t)
        a, a_t, a_p = clock(), th_clock(), pr_clock()
        try:
            mapper.step(step, checked=True)
        except Exception as exc:
            exc.splam_step = t  # type: ignore[attr-defined]
            exc.add_note(f"(splam harness: raised by {cls.__name__}.step at step {t})")
            raise
        b_p, b_t, b = pr_clock(), th_clock(), clock()
        step_ns[t] = b - a
        thread_ns[t] = b_t - a_t
        process_ns[t] = b_p - a_p
        used_ns += b_p - a_p
        done = t + 1
        if online and (done % every == 0 or done == T):
            checkpoint(done)
        else:
            b = clock()
            poses[done] = mapper.pose_mean() if online else np.nan
            q_ns += clock() - b
        progress.update(done, T)
        if bar is not None:
            bar.update(1)
        if budget_ns is not None and used_ns > budget_ns and done < T:
            timed_out = True
            break
    finish_s = 0.0
    finish_cpu_ns = 0
    if not timed_out:
        t0, p0 = time.perf_counter(), pr_clock()
        mapper.finish()
        finish_s, finish_cpu_ns = time.perf_counter() - t0, pr_clock() - p0
    t0 = time.perf_counter()
    final = mapper.landmarks() if not timed_out else mapper.landmark_means()
    if not online or not timed_out:
        poses[done] = mapper.pose_mean()
    anchors = mapper.anchors()
    smoothed = None
    if not timed_out:
        s = mapper.trajectory()
        smoothed = None if s is None else np.asarray(s, dtype=float)
    final_query_s = time.perf_counter() - t0
    if tracker is not None and T > 0 and (online or not timed_out):
        # the state after finish() replaces the last checkpoint (smoothers move at finish)
        tracker.record(done, final, replace_last=bool(tracker.steps)
                       and tracker.steps[-1] == done)
    progress.update(done, T, force=True)
    return {"mapper": mapper, "construct_s": construct_s, "warmup_s": warmup_s,
            "finish_s": finish_s, "construct_cpu_s": construct_cpu_ns * 1e-9,
            "finish_cpu_s": finish_cpu_ns * 1e-9,
            "poses": poses[: done + 1], "cov_steps": cov_steps[:c],
            "covs": covs[:c] if any_cov else None, "step_ns": step_ns[:done],
            "thread_ns": thread_ns[:done], "process_ns": process_ns[:done],
            "final": final, "anchors": anchors, "smoothed": smoothed, "query_s": q_ns * 1e-9,
            "final_query_s": final_query_s,
            "done": done, "timed_out": timed_out, "online": online}


def run_method(method: str, dataset: Dataset | DatasetSpec, *, seed: int = 0,
               config: Any = None, record_every: int | None = None, label: str | None = None,
               error_threshold: float | None = None, p_threshold: float = 0.5,
               progress: bool = False, budget_s: float | None = None,
               progress_path: str | Path | None = None) -> RunRecord:
    """Run one method over a whole dataset in this process and measure it.

    Parameters
    ----------
    method : str
        Registry name or ``"package.module:Class"``.
    dataset : Dataset or DatasetSpec
        The data, or the recipe that builds it.
    seed : int
        Seed of the mapper's generator.
    config : dataclass instance, dict of fields, or None
        Overrides; dicts are merged over :data:`compare.core.methods.COMPARISON_DEFAULTS`.
    record_every : int or None
        Checkpoint interval (None: :func:`compare.core.evaluate.checkpoint_interval`).
    label : str, optional
        Display name.
    error_threshold, p_threshold : float
        Convergence thresholds (see :class:`~compare.core.specs.RunSpec`).
    progress : bool
        Show a tqdm bar over the steps.
    budget_s : float, optional
        Budget of the method's time (s; CPU time, process clock, of the construction and
        the steps): the run stops as ``timeout`` after the first step that ends past it.
        The data build, the warm-up (compilation), the harness's queries and bookkeeping
        are not counted, and a loaded machine stops a run where an idle one does.
    progress_path : path, optional
        File to which the run's progress is written (see :class:`ProgressFile`).

    Returns
    -------
    RunRecord
        Status ``ok`` or ``timeout``; exceptions propagate (:func:`execute` turns them
        into a failed record).
    """
    global _first_run_in_process
    t_enter = time.perf_counter()
    age = _process_age_s() if _first_run_in_process else 0.0
    _first_run_in_process = False
    env = {"host": platform.node(), "pid": os.getpid(), **environment()}  # before the clock
    cls = resolve_method(method)  # importing the method's code is not part of the run
    _harness_imports()
    gc.collect()
    load_start = _load()
    t_wall = time.perf_counter()
    startup_s = (age if math.isfinite(age) else 0.0) + (t_wall - t_enter)
    if isinstance(dataset, DatasetSpec):
        spec_ds = dataset
        ds = build_dataset(dataset.source, dataset.seed, dataset.param_dict, dataset.steps)
    else:
        spec_ds, ds = DatasetSpec(source=f"<in-memory {dataset.name}>"), dataset
    dataset_s = time.perf_counter() - t_wall
    if config is None or isinstance(config, Mapping | tuple):
        config = {**COMPARISON_DEFAULTS.get(method, {}), **dict(config or {})}
    if isinstance(config, Mapping | tuple):
        cfg_items = dict(config)
    elif dataclasses.is_dataclass(config) and not isinstance(config, type):
        cfg_items = dataclasses.asdict(config)  # recorded so that run ids tell configs apart
    else:
        cfg_items = {}
    spec = RunSpec(method=method, dataset=spec_ds, seed=seed, config=tuple(cfg_items.items()),
                   label=label,
                   record_every=record_every, error_threshold=error_threshold,
                   p_threshold=p_threshold)
    cfg = build_config(cls, config)
    mapped = _mapped_truth(ds)
    summary = _summary(ds, spec_ds, mapped)
    T = ds.n_steps
    thr = float(error_threshold) if error_threshold is not None else \
        0.5 * min(ds.domain.cell_size)
    tracked = summary.n_mapped_truth
    every = int(record_every) if record_every else E.checkpoint_interval(T, tracked)
    tracker = None if mapped is None else E.CheckpointTracker(
        *mapped, thr, p_threshold, every, keep_curves=tracked <= E.CURVE_CAP)
    reset = _reset_peak_rss()
    baseline_mb = (_status_kb("VmRSS") or 0) / 1024.0 if reset else _ru_maxrss_mb()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=T, desc=spec.display, unit="step", leave=False)
    try:
        with warnings.catch_warnings(record=True) as caught:  # diagnostics go to the record
            warnings.simplefilter("always")
            d = _drive(cls, cfg, ds, seed, tracker, every, budget_s,
                       ProgressFile(progress_path), bar)
    finally:
        if bar is not None:
            bar.close()
    seen_w: dict[str, None] = {}
    for w in caught:
        seen_w.setdefault(f"{w.category.__name__}: {w.message}", None)
    if reset:
        mem = Memory(peak_rss_mb=(_status_kb("VmHWM") or 0) / 1024.0,
                     baseline_rss_mb=baseline_mb,
                     method="VmHWM since reset via /proc/self/clear_refs (Linux), worker "
                            "process")
        mem.mapper_rss_mb = max(mem.peak_rss_mb - baseline_mb, 0.0)
    else:
        mem = Memory(peak_rss_mb=_ru_maxrss_mb(), baseline_rss_mb=baseline_mb,
                     method="resource.getrusage ru_maxrss (lifetime peak of the worker "
                            "process)")
    mapper = d["mapper"]
    smoothed = d["smoothed"]
    stats = {str(k): (float(v) if isinstance(v, int | float | np.number) else v)
             for k, v in (mapper.stats() or {}).items()}
    status, reason = STATUS_OK, None
    if d["timed_out"]:
        status = STATUS_TIMEOUT
        reason = (f"timeout: stopped after step {d['done']} of {T}: the method's CPU time "
                  f"(construction and steps) passed the budget {budget_s:g} s (run wall "
                  f"time {time.perf_counter() - t_wall:.3g} s)")
    used = getattr(mapper, "config", None)
    used_cfg = dataclasses.asdict(used) if dataclasses.is_dataclass(used) and \
        not isinstance(used, type) else dict(cfg_items)
    timings = Timings(step_ns=d["step_ns"], step_thread_ns=d["thread_ns"],
                      step_process_ns=d["process_ns"], startup_s=startup_s,
                      dataset_s=dataset_s, construct_s=d["construct_s"],
                      warmup_s=d["warmup_s"], finish_s=d["finish_s"],
                      construct_cpu_s=d["construct_cpu_s"], finish_cpu_s=d["finish_cpu_s"],
                      query_s=d["query_s"], final_query_s=d["final_query_s"],
                      load_start=load_start, load_end=_load(),
                    cpu_count=int(os.cpu_count() or 0))
    rec = RunRecord(
        spec=spec, status=status, config=used_cfg,
        environment=env, dataset=summary,
        timings=timings,
        memory=mem,
        trajectory=TrajectoryRecord(online=d["poses"], smoothed=smoothed,
                                    cov_steps=d["cov_steps"], cov=d["covs"],
                                    online_valid=d["online"]),
        final=d["final"], anchors=d["anchors"],
        checkpoints=None if tracker is None else tracker.series(),
        diagnostics=Diagnostics(warnings=list(seen_w)[:20], stats=stats,
                                steps_done=d["done"], reason=reason))
    t_eval = time.perf_counter()
    timings.wall_s = t_eval - t_wall
    rec.metrics = E.evaluate(rec)
    done_s = time.perf_counter()
    timings.eval_s = done_s - t_eval
    timings.wall_s = done_s - t_wall  # evaluation included
    rec.metrics.update(E.time_split(timings))  # with the evaluation's time
    return rec


def execute(spec: RunSpec | Mapping[str, Any], budget_s: float | None = None,
            progress_path: str | None = None) -> bytes:
    """Run a spec and return its record as bytes (:func:`~compare.core.record.record_to_bytes`);
    never raises (a failure is a ``failed`` record with the error and its traceback).

    This is the worker entry point (it runs in a fresh process).
    """
    if not isinstance(spec, RunSpec):
        spec = RunSpec.from_dict(spec)
    try:
        rec = run_method(spec.method, spec.dataset, seed=spec.seed, config=dict(spec.config),
                         record_every=spec.record_every, label=spec.label,
                         error_threshold=spec.error_threshold, p_threshold=spec.p_threshold,
                         budget_s=budget_s, progress_path=progress_path)
        rec.spec = spec
    except BaseException as exc:  # noqa: BLE001 - a failed run is a result, not a crash
        if isinstance(exc, KeyboardInterrupt | SystemExit):
            raise
        step = getattr(exc, "splam_step", getattr(exc, "step", None))
        rec = RunRecord(spec=spec, status=STATUS_FAILED,
                        environment={"host": platform.node(), "pid": os.getpid()},
                        diagnostics=Diagnostics(error=f"{type(exc).__name__}: {exc}",
                                                traceback=traceback.format_exc(),
                                                failed_step=step))
    return record_to_bytes(rec)


def _watch_parent(ppid: int, interval: float = 0.5) -> None:
    """Exit this worker when the process that started it is gone (killed with -9).

    Checks at once and then every ``interval`` seconds: a parent killed before this
    worker started is noticed on the first check (the worker was re-parented, so
    ``os.getppid()`` no longer gives ``ppid``).
    """
    while True:
        if os.getppid() != ppid:
            os._exit(70)
        time.sleep(interval)


def worker_init(parent_pid: int | None = None) -> None:
    """Initialiser of every worker process: Ctrl-C is the sweep's to handle (workers
    ignore SIGINT and are terminated by it), and a worker whose parent dies exits.

    Parameters
    ----------
    parent_pid : int, optional
        Process id of the sweep that starts the worker, read by the sweep (``os.getpid()``
        there) and passed in the pool's ``initargs``. Reading ``os.getppid()`` here instead
        races a parent killed while the worker starts: the worker would then record its
        new parent (init) and never notice. The subprocess worker of a Dask worker
        (:func:`execute_subprocess`) gets the Dask worker's pid in its job file. None:
        ``os.getppid()``.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    ppid = os.getppid() if parent_pid is None else int(parent_pid)
    threading.Thread(target=_watch_parent, args=(ppid,), daemon=True,
                     name="splam-watch-parent").start()


def execute_subprocess(spec: RunSpec | Mapping[str, Any], budget_s: float | None = None,
                       progress_path: str | None = None) -> bytes:
    """Run a spec in a fresh Python subprocess (used on Dask workers).

    Dask workers are long-lived (and may run tasks in threads), so each run gets
    its own interpreter for clean timings and memory. ``sys.path`` is passed on
    through ``PYTHONPATH``.
    """
    d = spec.to_dict() if isinstance(spec, RunSpec) else dict(spec)
    import json

    with tempfile.TemporaryDirectory(prefix="splam-run-") as tmp:
        spec_path, out_path = Path(tmp) / "spec.json", Path(tmp) / "result.npz"
        spec_path.write_text(json.dumps({"spec": d, "budget_s": budget_s,
                                         "progress_path": progress_path,
                                         "parent_pid": os.getpid()}))
        env = worker_environment()
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        proc = subprocess.run([sys.executable, "-m", "compare.run.runner", str(spec_path),
                               str(out_path)], env=env, capture_output=True, text=True,
                              check=False)
        if proc.returncode == 0 and out_path.exists():
            return out_path.read_bytes()
        rec = RunRecord(spec=RunSpec.from_dict(d), status=STATUS_FAILED,
                        environment={"host": platform.node()},
                        diagnostics=Diagnostics(
                            error=f"worker process died with exit code {proc.returncode}",
                            traceback=proc.stderr[-4000:]))
        return record_to_bytes(rec)


def _main(argv: list[str]) -> int:
    """``python -m compare.run.runner SPEC.json RESULT.npz``: run one spec (subprocess worker)."""
    import json

    if len(argv) != 2:
        print("usage: python -m compare.run.runner SPEC.json RESULT.npz", file=sys.stderr)
        return 2
    job = json.loads(Path(argv[0]).read_text())
    worker_init(job.get("parent_pid"))  # the pid of the process that started this one
    atomic_write_bytes(Path(argv[1]), execute(job["spec"], job.get("budget_s"),
                                              job.get("progress_path")))
    return 0


def decode(data: bytes, where: str = "worker result") -> RunRecord:
    """A worker's bytes back to a record."""
    return record_from_bytes(data, where=where)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
