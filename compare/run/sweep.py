"""Sweeps of runs in worker processes: :func:`run_sweep`, budgets and backends.

Results are written atomically to ``<out>/runs/<run_id>.npz`` (typed, lossless
records, :mod:`compare.core.record`) as each run finishes, and the aggregate files
are rewritten after each, so an interrupted sweep keeps everything it finished
and ``resume=True`` skips runs already recorded. A run that raises is recorded
as ``failed`` with the error and its traceback; a worker process that dies
(e.g. killed for memory) breaks the process pool, and every run that was in it
is retried once in a pool of its own so that only the culprit is recorded as
failed.

Budget. With ``budget`` every run gets that many seconds of the method's CPU time
(construction and steps; ``method_budgets`` gives some methods their own); a run past it
stops after its current step and is recorded as ``timeout`` with its partial timings
(:func:`compare.run.runner.run_method`). Scaling sweeps run each method's sizes in
increasing order; a size is skipped (status ``skipped``, with the reason) when a
smaller size of the same method and family timed out or was skipped, or when the method
time the budget counts (``budgeted_s``), projected from at least two measured sizes
(log-log slope of the last two), exceeds the budget. Nothing is skipped on an assumed
slope, and another process on the machine changes neither the stops nor the
projections.

Interrupts and errors. Ctrl-C (and SIGTERM, inside
:func:`compare.run.interrupts.catch_signals`) terminates the workers, writes the
aggregates of the finished runs and raises :class:`SweepInterrupted` (a
``KeyboardInterrupt``) carrying them. Workers ignore SIGINT and exit when the sweep's
process dies (its pid is passed to them; :func:`compare.run.runner.worker_init`). An
error once runs have started (a result that cannot be written, anything else) also
terminates the workers and raises :class:`SweepWriteError` or :class:`SweepFailed`
naming the runs saved; ``results.json`` is written before the first run, so
``resume=True`` can always continue. A Dask scheduler is connected to before anything
is written (:class:`SchedulerUnreachable`).

Resume. Runs recorded in ``runs/`` are kept (see :func:`run_sweep`); a file there that
is not a readable run record is moved to ``runs/corrupt/`` and its run runs again, and a
``timeout`` is run again when its budget (``environment["budget_s"]`` of the record) is
smaller than the budget now.

Progress (:class:`_Progress`): a tqdm bar on a terminal; elsewhere one line per
finished run and a line at most every :data:`HEARTBEAT_S` seconds while runs are in
flight.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compare.core.record import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_SKIPPED,
    STATUS_TIMEOUT,
    Diagnostics,
    RecordSchemaError,
    RunRecord,
    load_record,
    save_record,
)
from compare.core.specs import RunSpec, short_hash
from compare.run.interrupts import deferred
from compare.run.results import write_aggregates
from compare.run.runner import (
    ProgressFile,
    decode,
    execute,
    execute_subprocess,
    single_threaded_workers,
    worker_init,
)

__all__ = ["run_sweep", "project_time", "load_results", "SweepInterrupted",
           "SweepWriteError", "SweepFailed", "SchedulerUnreachable", "check_scheduler",
           "write_result", "set_aside", "SCHEDULER_TIMEOUT_S", "HEARTBEAT_S"]


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM during a sweep, after the finished runs were saved.

    Attributes
    ----------
    results : list of RunRecord
        The runs that finished (in the order of the sweep's specs).
    out_dir : Path
    signum : int
        The signal (``signal.SIGINT`` for Ctrl-C or a plain ``KeyboardInterrupt``).
    """

    def __init__(self, results: list[RunRecord], out_dir: Path,
                 signum: int = signal.SIGINT) -> None:
        super().__init__(f"interrupted: {len(results)} run(s) finished and saved in {out_dir}")
        self.results = results
        self.out_dir = out_dir
        self.signum = int(signum)


class SweepWriteError(OSError):
    """A result or an aggregate file could not be written (full disk, unwritable folder);
    the message says what is saved.

    Attributes
    ----------
    results : list of RunRecord
        The runs saved before the error (in the order of the sweep's specs).
    started : bool
        Whether runs had started (False: the folder could not be set up, nothing ran).
    """

    def __init__(self, errno: int | None, message: str, *,
                 results: Sequence[RunRecord] = (), started: bool = False) -> None:
        super().__init__(errno, message)
        self.results = list(results)
        self.started = bool(started)


class SweepFailed(RuntimeError):
    """Any other error after the sweep's runs had started; the finished runs are saved.

    Attributes
    ----------
    results : list of RunRecord
        The runs saved before the error.
    """

    def __init__(self, message: str, results: Sequence[RunRecord]) -> None:
        super().__init__(message)
        self.results = list(results)
        self.started = True


class SchedulerUnreachable(ConnectionError):
    """The Dask scheduler could not be reached (nothing was run or written)."""


#: seconds to wait for a Dask scheduler to answer before giving up
SCHEDULER_TIMEOUT_S = 10.0
#: seconds between progress lines while runs are in flight, when stderr is not a terminal
HEARTBEAT_S = 30.0


# ============================================================================ files
def write_result(out_dir: str | Path, record: RunRecord) -> Path:
    """Write one run atomically to ``<out_dir>/runs/<run_id>.npz``."""
    return save_record(Path(out_dir) / "runs" / f"{record.run_id}.npz", record)


def load_results(out_dir: str | Path, *,
                 on_corrupt: Callable[[Path, Exception], None] | None = None
                 ) -> dict[str, RunRecord]:
    """Every run record under ``<out_dir>/runs``, by run id.

    Parameters
    ----------
    out_dir : path
    on_corrupt : callable, optional
        Called with the path and the error of each file that is not a readable run
        record (truncated, damaged, of another record schema), which is then left out;
        without it such a file raises.

    Raises
    ------
    RecordSchemaError
        The folder holds results of another schema (e.g. ``runs/*.json`` of an older
        splam), or (without ``on_corrupt``) a file that is not a readable run record,
        naming the file.
    """
    runs = Path(out_dir) / "runs"
    old = sorted(runs.glob("*.json"))
    if old:
        raise RecordSchemaError(f"{old[0]}: results of an older splam (JSON run files); "
                                f"start a new --out folder")
    out: dict[str, RunRecord] = {}
    for p in sorted(runs.glob("*.npz")):
        try:
            rec = load_record(p)
        except OSError:
            raise  # the disk, not the file: never set a record aside for that
        except Exception as exc:  # noqa: BLE001 - zlib, zipfile, numpy and schema errors
            if on_corrupt is None:
                if isinstance(exc, RecordSchemaError):
                    raise
                raise RecordSchemaError(f"{p}: not a readable run record "
                                        f"({type(exc).__name__}: {exc})") from exc
            on_corrupt(p, exc)
            continue
        out[rec.run_id] = rec
    return out


def set_aside(path: Path) -> Path:
    """Move a run file that cannot be read to ``runs/corrupt/`` (never over another file);
    returns its new path."""
    dest_dir = path.parent / "corrupt"
    dest_dir.mkdir(exist_ok=True)
    dest = dest_dir / path.name
    i = 1
    while dest.exists():
        dest = dest_dir / f"{path.stem}.{i}{path.suffix}"
        i += 1
    os.replace(path, dest)
    return dest


def _first_line(text: str | None, limit: int = 160) -> str:
    line = (text or "").strip().splitlines()[0] if (text or "").strip() else ""
    return line if len(line) <= limit else line[: limit - 3] + "..."


# ============================================================================ budget
def project_time(sizes: Sequence[float], times: Sequence[float], size: float
                 ) -> tuple[float, float, list[float]]:
    """Run time at ``size`` projected from measured ``(sizes, times)`` of smaller sizes.

    Parameters
    ----------
    sizes, times : sequence of float
        Measured sizes and run times (s); several seeds per size are reduced to their
        median.
    size : float
        Size to project to.

    Returns
    -------
    projected : float
        ``t_last * (size / s_last) ** slope`` (s); NaN with fewer than two measured sizes
        (no projection without a measured slope).
    slope : float
        Log-log slope over the last two measured sizes (never below 0), or NaN.
    used : list of float
        The two sizes the slope came from (empty without a projection).
    """
    s = np.asarray(sizes, dtype=float)
    t = np.asarray(times, dtype=float)
    ok = np.isfinite(s) & np.isfinite(t) & (s > 0) & (t > 0)
    s, t = s[ok], t[ok]
    us = np.unique(s)
    if len(us) < 2:
        return math.nan, math.nan, []
    med = np.array([np.median(t[s == u]) for u in us])
    slope = max(0.0, float(np.log(med[-1] / med[-2]) / np.log(us[-1] / us[-2])))
    return float(med[-1] * (size / us[-1]) ** slope), slope, [float(us[-2]), float(us[-1])]


def _chain_key(spec: RunSpec) -> tuple | None:
    """Runs of one method on one scaling family (all sizes and seeds) share a chain."""
    if spec.dataset.size is None:
        return None
    ds = spec.dataset.to_dict()
    ds["params"] = {k: v for k, v in ds["params"].items() if k != "size"}
    ds.pop("seed")
    d = spec.to_dict()
    d.pop("seed")
    d["dataset"] = ds
    return (spec.display, short_hash(d))


def _chain_size(spec: RunSpec) -> int:
    """The size of a chained run (only runs with a size are chained: :func:`_chain_key`)."""
    size = spec.dataset.size
    assert size is not None, "a chained run has a size"
    return size


# ============================================================================ backends
class _LocalBackend:
    """A spawn-context process pool with a fresh process per task."""

    def __init__(self, jobs: int) -> None:
        self.capacity = jobs
        single_threaded_workers()  # BLAS threads of the workers (runner.WORKER_THREADS)
        self.pool = self._make(jobs)
        self._owner: dict[Any, Any] = {}

    @staticmethod
    def _make(n: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # the parent's pid is read here, in the parent: a worker reading os.getppid() itself
        # races a parent killed while the worker starts (compare.run.runner.worker_init)
        return ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),
                                   max_tasks_per_child=1, initializer=worker_init,
                                   initargs=(os.getpid(),))

    def submit(self, spec: RunSpec, budget: float | None, progress: str | None):
        # submitting starts a worker process: a signal is held back until it has its
        # instructions (cut in between, the worker dies with a traceback on stderr)
        with deferred():
            try:
                fut = self.pool.submit(execute, spec.to_dict(), budget, progress)
            except RuntimeError:  # BrokenProcessPool (a RuntimeError) or shut down: renew
                self.pool = self._make(self.capacity)
                fut = self.pool.submit(execute, spec.to_dict(), budget, progress)
            self._owner[fut] = self.pool
        return fut

    def isolate(self, spec: RunSpec, budget: float | None, progress: str | None):
        """Run alone in a pool of its own (after a worker death broke the shared pool)."""
        with deferred():
            pool = self._make(1)
            fut = pool.submit(execute, spec.to_dict(), budget, progress)
            self._owner[fut] = pool
        return fut

    def wait(self, futures, timeout: float):
        from concurrent.futures import FIRST_COMPLETED, wait

        return wait(futures, timeout=timeout, return_when=FIRST_COMPLETED)[0]

    def outcome(self, fut) -> tuple[bytes | None, BaseException | None]:
        pool = self._owner.pop(fut, None)
        try:
            return fut.result(), None
        except BaseException as exc:  # noqa: BLE001
            if self.is_broken(exc) and pool is self.pool:
                self.pool = self._make(self.capacity)  # the shared pool is unusable now
            if pool is not None and pool is not self.pool:
                pool.shutdown(wait=True)
            return None, exc

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        return isinstance(exc, BrokenProcessPool)

    def _pools(self) -> list:
        return list({id(p): p for p in [self.pool, *self._owner.values()]}.values())

    def terminate(self) -> None:
        """Kill every worker now (Ctrl-C)."""
        for pool in self._pools():
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
            # after the kill: shutdown(wait=False) would race the pool's manager thread
            pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        # wait=True: with max_tasks_per_child, shutdown(wait=False) races the pool's manager
        # thread (CPython 3.11 raises in _adjust_process_count and can hang at exit)
        for pool in self._pools():
            pool.shutdown(wait=True, cancel_futures=True)


class _InlineBackend:
    """Runs in this process (``jobs=0``): for debugging; memory figures are not isolated."""

    capacity = 1

    def submit(self, spec: RunSpec, budget: float | None, progress: str | None):
        from concurrent.futures import Future

        fut: Future = Future()
        fut.set_result(execute(spec, budget, progress))
        return fut

    isolate = submit

    def wait(self, futures, timeout: float):
        return set(futures)

    @staticmethod
    def outcome(fut) -> tuple[bytes | None, BaseException | None]:
        return fut.result(), None

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        return False

    def terminate(self) -> None:
        pass

    def close(self) -> None:
        pass


def _probe(address: str, timeout: float) -> None:
    """Open and close a TCP connection to a ``tcp://HOST:PORT`` address: a port nobody
    listens on is refused at once, where the Dask client would retry until its timeout."""
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(address)
    if url.scheme != "tcp" or not url.hostname:
        return  # tls://, inproc://, ...: the client's own connection decides
    try:
        port = url.port or 8786
    except ValueError as exc:
        raise SchedulerUnreachable(f"--scheduler {address}: {exc}") from None
    try:
        socket.create_connection((url.hostname, port), timeout=timeout).close()
    except OSError as exc:
        raise SchedulerUnreachable(f"cannot reach the Dask scheduler at {address}: "
                                   f"{exc.strerror or exc}") from None


def _connect(address: str, timeout: float):
    """A ``distributed.Client`` of the scheduler at ``address``.

    Raises
    ------
    SchedulerUnreachable
        Naming the address and the time waited (distributed missing, nothing listening,
        no answer within ``timeout`` seconds).
    """
    try:
        from distributed import Client
    except ImportError as exc:
        raise SchedulerUnreachable(f"--scheduler {address}: the Dask client is not installed "
                                   f"({exc}); install the 'dask' extra") from None
    _probe(address, timeout)
    try:
        return Client(address, timeout=timeout, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, CommClosedError, ...
        detail = _first_line(str(exc)) or type(exc).__name__
        raise SchedulerUnreachable(f"cannot reach the Dask scheduler at {address} within "
                                   f"{timeout:g} s: {detail}") from None


def check_scheduler(address: str, timeout: float | None = None) -> None:
    """Connect to the Dask scheduler at ``address`` and disconnect: a sweep checks this
    before it writes anything.

    Raises
    ------
    SchedulerUnreachable
        The scheduler did not answer within ``timeout`` seconds (default
        :data:`SCHEDULER_TIMEOUT_S`).
    """
    _connect(address, SCHEDULER_TIMEOUT_S if timeout is None else timeout).close()


class _DaskBackend:
    """A Dask distributed cluster; each run in a subprocess of a worker."""

    def __init__(self, address: str) -> None:
        self.client = _connect(address, SCHEDULER_TIMEOUT_S)
        n = sum(w.get("nthreads", 1) for w in
                self.client.scheduler_info().get("workers", {}).values())
        self.capacity = max(1, n)
        self._futures: list = []

    def submit(self, spec: RunSpec, budget: float | None, progress: str | None):
        fut = self.client.submit(execute_subprocess, spec.to_dict(), budget, progress,
                                 pure=False, key=f"splam-{spec.run_id}-{time.time_ns()}")
        self._futures.append(fut)
        return fut

    isolate = submit

    def wait(self, futures, timeout: float):
        end = time.monotonic() + timeout
        while True:  # poll: distributed.wait would need this client to be the default one
            done = {f for f in futures if f.done()}
            if done or time.monotonic() > end:
                return done
            time.sleep(0.05)

    @staticmethod
    def outcome(fut) -> tuple[bytes | None, BaseException | None]:
        try:
            return fut.result(), None
        except BaseException as exc:  # noqa: BLE001
            return None, exc

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        return False

    def terminate(self) -> None:
        self.client.cancel([f for f in self._futures if not f.done()])

    def close(self) -> None:
        self.client.close()


# ============================================================================ progress
def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


def _run_label(spec: RunSpec) -> str:
    return f"{spec.display} on {spec.dataset.label(with_seed=True)}"


class _Progress:
    """What the sweep shows on stderr.

    On a terminal a tqdm bar naming the runs in flight and their steps; elsewhere (a log
    file, a pipe, a batch job) one line per finished run and, while runs are in flight, a
    line at most every :data:`HEARTBEAT_S` seconds (a bar's carriage-return updates would
    pile up on one line of the log). ``quiet`` shows neither; :meth:`note` lines (files set
    aside, runs to run again) are always written.
    """

    def __init__(self, total: int, initial: int, *, quiet: bool, stream: Any = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.n = total, initial
        self.mode = "off" if quiet else ("bar" if _is_terminal(self.stream) else "lines")
        self.bar = None
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, desc="runs", unit="run",
                            file=self.stream)
        self._t0 = self._last = time.monotonic()

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)
        self._last = time.monotonic()

    def note(self, text: str) -> None:
        """A message that is shown whatever the mode."""
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            self._line(text)

    def finished(self, res: RunRecord) -> None:
        """One run ended (ok, failed, timeout or skipped)."""
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
        elif self.mode == "lines":
            wall = res.timings.wall_s if res.timings is not None else 0.0
            why = _first_line(res.error or res.reason) if not res.ok else ""
            self._line(f"[{self.n}/{self.total}] {res.status}: {_run_label(res.spec)}"
                       + (f" in {wall:.3g} s" if wall > 0 else "") + (f" ({why})" if why
                                                                       else ""))

    def running(self, parts: Sequence[str]) -> None:
        """The runs in flight (called about twice a second)."""
        if self.bar is not None:
            self.bar.set_postfix_str("; ".join(parts), refresh=True)
        elif self.mode == "lines" and parts and time.monotonic() - self._last >= HEARTBEAT_S:
            self._line(f"[{self.n}/{self.total}] running ({time.monotonic() - self._t0:.0f} s "
                       f"into the sweep): {'; '.join(parts)}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ============================================================================ the sweep
def _sweep_budgets(out: Path) -> tuple[float | None, dict[str, float]] | None:
    """``(budget, method budgets)`` recorded in ``<out>/results.json`` (None: not readable):
    the budgets of run records that do not carry their own (written by an older splam)."""
    try:
        cfg = json.loads((out / "results.json").read_text()).get("config") or {}
    except (OSError, ValueError, AttributeError):
        return None
    per = cfg.get("method_budgets") or cfg.get("method_budget") or {}
    per = per if isinstance(per, dict) else {}
    budget = cfg.get("budget")
    return (float(budget) if isinstance(budget, int | float) else None,
            {str(k): float(v) for k, v in per.items() if isinstance(v, int | float)})


def _budget_ran_with(rec: RunRecord, fallback: tuple[float | None, dict[str, float]] | None
                     ) -> float | None:
    """The budget (s) a recorded run had: its own record (``environment["budget_s"]``,
    written by :func:`run_sweep`), else the recorded sweep's; None when unknown."""
    if "budget_s" in rec.environment:
        b = rec.environment["budget_s"]
        return float(b) if isinstance(b, int | float) else None
    if fallback is None:
        return None
    budget, per = fallback
    return per.get(rec.spec.method, budget)


def _remove_empty(dirs: Sequence[Path]) -> None:
    for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
        try:
            d.rmdir()
        except OSError:
            pass


def run_sweep(specs: Sequence[RunSpec], out_dir: str | Path, *, jobs: int = 1,
              scheduler: str | None = None, resume: bool = False, retry_failed: bool = False,
              quiet: bool = False, budget: float | None = None,
              method_budgets: Mapping[str, float] | None = None,
              sweep_config: Mapping[str, Any] | None = None,
              on_result: Callable[[RunRecord], None] | None = None) -> list[RunRecord]:
    """Execute runs in worker processes, writing each result as it finishes.

    Parameters
    ----------
    specs : sequence of RunSpec
        Unique runs (duplicated run ids are an error).
    out_dir : path
        Results folder: ``runs/<run_id>.npz`` plus ``runs.csv`` and ``results.json``
        (written before the first run and rewritten after every run).
    jobs : int
        Local worker processes (``0``: run in this process, for debugging).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://HOST:PORT``); overrides ``jobs``. It is
        connected to before anything is written.
    resume : bool
        Keep runs already recorded in ``runs/`` (``ok``, ``failed`` or ``timeout``; runs
        skipped by the budget are decided again, and a ``timeout`` is run again when its
        budget is larger now). A file there that is not a readable run record is moved to
        ``runs/corrupt/`` (a line on stderr names it) and its run runs again.
    retry_failed : bool
        With ``resume``, run the recorded failures and timeouts again.
    quiet : bool
        No progress display (:class:`_Progress`: a bar on a terminal, one line per run
        elsewhere).
    budget : float, optional
        Seconds of wall time per run (module notes); recorded in each run's
        ``environment["budget_s"]``.
    method_budgets : mapping of method name to float, optional
        Per-run budgets of some methods (by :attr:`RunSpec.method`), in place of
        ``budget`` for their runs.
    sweep_config : dict, optional
        Recorded in ``results.json``.
    on_result : callable, optional
        Called with each finished (or skipped) record.

    Returns
    -------
    list of RunRecord
        In the order of ``specs``.

    Raises
    ------
    SweepInterrupted
        On Ctrl-C or SIGTERM (inside :func:`compare.run.interrupts.catch_signals`), after
        saving what finished.
    SweepWriteError
        When a result cannot be written, naming the file and the runs already saved
        (``started`` False: the folder could not be set up and nothing ran).
    SweepFailed
        Any other error once runs have started, naming the runs saved.
    SchedulerUnreachable
        ``scheduler`` did not answer (nothing is written then).
    RecordSchemaError
        ``resume`` on a folder written by another schema.
    """
    budgets = {str(k): v for k, v in (method_budgets or {}).items()}
    for what, b in [("budget", budget), *((f"budget of {k}", v) for k, v in budgets.items())]:
        if b is not None and not (b > 0 and math.isfinite(b)):
            raise ValueError(f"{what} must be a positive number of seconds, got {b}")

    def budget_of(s: RunSpec) -> float | None:
        return budgets.get(s.method, budget)

    out = Path(out_dir)
    ids = [s.run_id for s in specs]
    by_id = {s.run_id: s for s in specs}
    if len(by_id) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"duplicate runs in the sweep: {dup[:3]}")
    cfg = dict(sweep_config or {})
    cfg.update(jobs=jobs, scheduler=scheduler, budget=budget, method_budgets=budgets or None,
               resume=resume, retry_failed=retry_failed)
    done: dict[str, RunRecord] = {}
    notes: list[str] = []
    started = False
    backend: Any = None
    progress: _Progress | None = None
    running: dict[Any, tuple[RunSpec, bool]] = {}

    def saved() -> list[RunRecord]:
        return [done[i] for i in ids if i in done]

    def saved_text() -> str:
        return (f"{len(done)} run(s) already saved in {out / 'runs'}"
                + (f" ({', '.join(list(done)[:5])}{', ...' if len(done) > 5 else ''})"
                   if done else ""))

    def write_error(exc: OSError) -> SweepWriteError:
        return SweepWriteError(exc.errno, f"{exc.strerror or exc}; {saved_text()}",
                               results=saved(), started=started)

    def finish(res: RunRecord) -> None:
        if res.status != STATUS_SKIPPED:  # the budget it ran with decides a later resume
            res.environment = {**res.environment, "budget_s": budget_of(res.spec)}
        try:
            write_result(out, res)
        except OSError as exc:
            raise write_error(exc) from exc
        done[res.run_id] = res
        try:
            write_aggregates(out, saved(), cfg)
        except OSError as exc:
            raise write_error(exc) from exc
        assert progress is not None
        progress.finished(res)
        if on_result is not None:
            on_result(res)

    chains: dict[tuple, list[RunSpec]] = {}
    for s in specs:
        k = _chain_key(s)
        if k is not None:
            chains.setdefault(k, []).append(s)

    def ready(s: RunSpec) -> bool:
        k = _chain_key(s)
        if k is None or budget_of(s) is None:
            return True
        return all(o.run_id in done for o in chains[k] if _chain_size(o) < _chain_size(s))

    def skip_reason(s: RunSpec) -> str | None:
        k = _chain_key(s)
        budget = budget_of(s)
        if k is None or budget is None:
            return None
        smaller = [done[o.run_id] for o in chains[k] if _chain_size(o) < _chain_size(s)]
        stopped = sorted({_chain_size(r.spec) for r in smaller
                          if r.status in (STATUS_SKIPPED, STATUS_TIMEOUT)})
        if stopped:
            return (f"skipped: size {stopped[0]} of this method already exceeded the budget "
                    f"of {budget:g} s")
        ok = [r for r in smaller if r.status == STATUS_OK]
        proj, slope, used = project_time([_chain_size(r.spec) for r in ok],
                                         [r.metrics.get("budgeted_s", np.nan) for r in ok],
                                         _chain_size(s))
        if math.isfinite(proj) and proj > budget:
            return (f"skipped: projected method time {proj:.3g} s exceeds the budget of "
                    f"{budget:g} s (projected from sizes {used[0]:g}, {used[1]:g}, log-log "
                    f"slope {slope:.2f})")
        return None

    def progress_path(s: RunSpec) -> str:
        return str(out / ".progress" / s.run_id)

    def show_progress() -> None:
        assert progress is not None
        if progress.mode == "off":
            return
        parts = []
        for s, _ in running.values():
            p = ProgressFile.read(progress_path(s))
            step = f" step {p[0]}/{p[1]}" if p else ""
            parts.append(f"{_run_label(s)}{step}")
        progress.running(parts)

    def resume_from_folder() -> None:
        def corrupt(path: Path, exc: Exception) -> None:
            dest = set_aside(path)
            why = (_first_line(str(exc), 300) if isinstance(exc, RecordSchemaError) else
                   f"{path}: not a readable run record ({type(exc).__name__}: "
                   f"{_first_line(str(exc))})")
            notes.append(f"{why}; moved to {dest}; its run will run again")

        keep = (STATUS_OK,) if retry_failed else (STATUS_OK, STATUS_FAILED, STATUS_TIMEOUT)
        fallback = _sweep_budgets(out)
        again: list[str] = []
        for rid, res in load_results(out, on_corrupt=corrupt).items():
            if rid not in by_id or res.status not in keep:
                continue
            if res.status == STATUS_TIMEOUT:
                old, new = _budget_ran_with(res, fallback), budget_of(by_id[rid])
                if new is None or old is None or new > old:
                    was = "not recorded" if old is None else f"{old:g} s"
                    now = "none" if new is None else f"{new:g} s"
                    again.append(f"{_run_label(res.spec)} (budget {was}, now {now})")
                    continue
            done[rid] = res
        if again:
            notes.append(f"--resume: {len(again)} run(s) that timed out under a smaller "
                         f"budget will run again: " + "; ".join(again))

    created = [d for d in (*reversed(out.parents), out, out / "runs", out / ".progress")
               if not d.exists()]
    try:
        # the scheduler first: one that cannot be reached is found before anything is written
        if scheduler:
            backend = _DaskBackend(scheduler)
        elif jobs <= 0:
            backend = _InlineBackend()
        else:
            backend = _LocalBackend(jobs)
        if resume:
            resume_from_folder()
        try:
            (out / "runs").mkdir(parents=True, exist_ok=True)
            (out / ".progress").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SweepWriteError(exc.errno, f"cannot create the results folder {out}: "
                                             f"{exc.strerror or exc}") from exc
        try:  # the sweep's record exists before its first run (so --resume always can)
            write_aggregates(out, saved(), cfg)
        except OSError as exc:
            raise SweepWriteError(exc.errno, f"{exc.strerror or exc}; nothing was run") \
                from exc
        progress = _Progress(len(specs), len(done), quiet=quiet)
        for text in notes:
            progress.note(text)
        started = True
        pending = [s for s in specs if s.run_id not in done]
        while pending or running:
            # launch what is ready, up to the backend's capacity (nothing queued beyond it, so
            # a worker death affects at most the runs in flight)
            for s in list(pending):
                if len(running) >= backend.capacity:
                    break
                if not ready(s):
                    continue
                pending.remove(s)
                reason = skip_reason(s)
                if reason is not None:
                    finish(RunRecord(spec=s, status=STATUS_SKIPPED,
                                     diagnostics=Diagnostics(reason=reason)))
                    continue
                running[backend.submit(s, budget_of(s), progress_path(s))] = (s, False)
            show_progress()
            if not running:
                if any(ready(s) for s in pending):
                    continue  # skipped runs made room; launch the next ones
                if pending:
                    raise RuntimeError("sweep scheduling stalled")  # chains are size-ordered
                break
            for fut in backend.wait(list(running), 0.5):
                s, isolated = running.pop(fut)
                data, err = backend.outcome(fut)
                if err is not None and backend.is_broken(err) and not isolated:
                    running[backend.isolate(s, budget_of(s), progress_path(s))] = (s, True)
                    continue  # retry alone to find the culprit
                res: RunRecord | None = None
                if err is None:
                    try:
                        res = decode(data, where=f"result of {s.run_id}")
                    except Exception as bad:  # noqa: BLE001 - a damaged result is a failure
                        err = bad
                if res is None:
                    assert err is not None
                    msg = (f"worker process died ({type(err).__name__}: {err})"
                           if backend.is_broken(err) else f"{type(err).__name__}: {err}")
                    res = RunRecord(spec=s, status=STATUS_FAILED, diagnostics=Diagnostics(
                        error=msg, traceback="".join(traceback.format_exception(err))))
                finish(res)
                Path(progress_path(s)).unlink(missing_ok=True)
        results = [done[i] for i in ids]
        try:
            write_aggregates(out, results, cfg)
        except OSError as exc:
            raise write_error(exc) from exc
        return results
    except KeyboardInterrupt as exc:
        if backend is not None:
            backend.terminate()
        if progress is not None:
            progress.close()
        if started:
            try:
                write_aggregates(out, saved(), cfg)
            except OSError:
                pass
        else:
            _remove_empty(created)
        raise SweepInterrupted(saved(), out, getattr(exc, "signum", signal.SIGINT)) from None
    except BaseException as exc:
        if backend is not None:
            backend.terminate()  # never wait for runs whose results cannot be kept
        if not started:
            _remove_empty(created)  # nothing ran: leave the folder as it was
            raise
        if isinstance(exc, SweepWriteError | SystemExit) or not isinstance(exc, Exception):
            raise
        raise SweepFailed(f"{type(exc).__name__}: {exc}; {saved_text()}", saved()) from exc
    finally:
        if progress is not None:
            progress.close()
        if backend is not None:
            backend.close()
