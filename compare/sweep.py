"""Sweeps of runs in worker processes: :func:`run_sweep`, budgets and backends.

Results are written atomically to ``<out>/runs/<run_id>.npz`` (typed, lossless
records, :mod:`compare.record`) as each run finishes, and the aggregate files
are rewritten after each, so an interrupted sweep keeps everything it finished
and ``resume=True`` skips runs already recorded. A run that raises is recorded
as ``failed`` with the error and its traceback; a worker process that dies
(e.g. killed for memory) breaks the process pool, and every run that was in it
is retried once in a pool of its own so that only the culprit is recorded as
failed.

Budget. With ``budget`` every run gets that many seconds of wall time
(``method_budgets`` gives some methods their own); a run past it stops after its
current step and is recorded as ``timeout`` with its partial timings
(:func:`compare.runner.run_method`). Scaling sweeps run each method's sizes in
increasing order; a size is skipped (status ``skipped``, with the reason) when a
smaller size of the same method and family timed out or was skipped, or when the run
time projected from at least two measured sizes (log-log slope of the last two)
exceeds the budget. Nothing is skipped on an assumed slope.

Interrupts. Ctrl-C terminates the workers, writes the aggregates of the
finished runs and raises :class:`SweepInterrupted` (a ``KeyboardInterrupt``)
carrying them. Workers ignore SIGINT and exit when their parent process dies.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compare.record import (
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
from compare.runner import ProgressFile, decode, execute, execute_subprocess, worker_init
from compare.specs import DatasetSpec, RunSpec, short_hash

__all__ = ["run_sweep", "project_time", "load_results", "scaling_specs", "SweepInterrupted",
           "SweepWriteError", "write_result"]


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep, after the finished runs were saved.

    Attributes
    ----------
    results : list of RunRecord
        The runs that finished (in the order of the sweep's specs).
    out_dir : Path
    """

    def __init__(self, results: list[RunRecord], out_dir: Path) -> None:
        super().__init__(f"interrupted: {len(results)} run(s) finished and saved in {out_dir}")
        self.results = results
        self.out_dir = out_dir


class SweepWriteError(OSError):
    """A result could not be written (full disk, unwritable folder); says what is saved."""


# ============================================================================ files
def write_result(out_dir: str | Path, record: RunRecord) -> Path:
    """Write one run atomically to ``<out_dir>/runs/<run_id>.npz``."""
    return save_record(Path(out_dir) / "runs" / f"{record.run_id}.npz", record)


def load_results(out_dir: str | Path) -> dict[str, RunRecord]:
    """Every run record under ``<out_dir>/runs``, by run id.

    Raises
    ------
    RecordSchemaError
        The folder holds results of another schema (e.g. ``runs/*.json`` of an older
        splam), naming the file.
    """
    runs = Path(out_dir) / "runs"
    old = sorted(runs.glob("*.json"))
    if old:
        raise RecordSchemaError(f"{old[0]}: results of an older splam (JSON run files); "
                                f"start a new --out folder")
    out: dict[str, RunRecord] = {}
    for p in sorted(runs.glob("*.npz")):
        rec = load_record(p)
        out[rec.run_id] = rec
    return out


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


# ============================================================================ backends
class _LocalBackend:
    """A spawn-context process pool with a fresh process per task."""

    def __init__(self, jobs: int) -> None:
        self.capacity = jobs
        self.pool = self._make(jobs)
        self._owner: dict[Any, Any] = {}

    @staticmethod
    def _make(n: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),
                                   max_tasks_per_child=1, initializer=worker_init)

    def submit(self, spec: RunSpec, budget: float | None, progress: str | None):
        try:
            fut = self.pool.submit(execute, spec.to_dict(), budget, progress)
        except RuntimeError:  # BrokenProcessPool (a RuntimeError) or shut down: renew
            self.pool = self._make(self.capacity)
            fut = self.pool.submit(execute, spec.to_dict(), budget, progress)
        self._owner[fut] = self.pool
        return fut

    def isolate(self, spec: RunSpec, budget: float | None, progress: str | None):
        """Run alone in a pool of its own (after a worker death broke the shared pool)."""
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


class _DaskBackend:
    """A Dask distributed cluster; each run in a subprocess of a worker."""

    def __init__(self, address: str) -> None:
        from distributed import Client

        self.client = Client(address, set_as_default=False)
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


# ============================================================================ the sweep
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
        (rewritten after every run).
    jobs : int
        Local worker processes (``0``: run in this process, for debugging).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://HOST:PORT``); overrides ``jobs``.
    resume : bool
        Keep runs already recorded in ``runs/`` (``ok``, ``failed`` or ``timeout``; runs
        skipped by the budget are decided again).
    retry_failed : bool
        With ``resume``, run the recorded failures and timeouts again.
    quiet : bool
        No progress bar.
    budget : float, optional
        Seconds of wall time per run (module notes).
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
        On Ctrl-C, after saving what finished.
    SweepWriteError
        When a result cannot be written, naming the file and the runs already saved.
    RecordSchemaError
        ``resume`` on a folder written by another schema.
    """
    from compare import report

    budgets = {str(k): v for k, v in (method_budgets or {}).items()}
    for what, b in [("budget", budget), *((f"budget of {k}", v) for k, v in budgets.items())]:
        if b is not None and not (b > 0 and math.isfinite(b)):
            raise ValueError(f"{what} must be a positive number of seconds, got {b}")

    def budget_of(s: RunSpec) -> float | None:
        return budgets.get(s.method, budget)

    out = Path(out_dir)
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"duplicate runs in the sweep: {dup[:3]}")
    done: dict[str, RunRecord] = {}
    if resume:
        keep = (STATUS_OK,) if retry_failed else (STATUS_OK, STATUS_FAILED, STATUS_TIMEOUT)
        for rid, res in load_results(out).items():
            if rid in ids and res.status in keep:
                done[rid] = res
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        (out / ".progress").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SweepWriteError(exc.errno, f"cannot create the results folder {out}: "
                                         f"{exc.strerror or exc}") from exc
    cfg = dict(sweep_config or {})
    cfg.update(jobs=jobs, scheduler=scheduler, budget=budget, method_budgets=budgets or None,
               resume=resume,
               retry_failed=retry_failed)

    from tqdm.auto import tqdm

    bar = tqdm(total=len(specs), initial=len(done), desc="runs", unit="run", disable=quiet)

    def saved_text() -> str:
        return (f"{len(done)} run(s) already saved in {out / 'runs'}"
                + (f" ({', '.join(list(done)[:5])}{', ...' if len(done) > 5 else ''})"
                   if done else ""))

    def finish(res: RunRecord) -> None:
        try:
            write_result(out, res)
        except OSError as exc:
            raise SweepWriteError(exc.errno, f"{exc}; {saved_text()}") from exc
        done[res.run_id] = res
        try:
            report.write_aggregates(out, [done[i] for i in ids if i in done], cfg)
        except OSError as exc:
            raise SweepWriteError(exc.errno, f"{exc}; {saved_text()}") from exc
        bar.update(1)
        if on_result is not None:
            on_result(res)

    pending = [s for s in specs if s.run_id not in done]
    chains: dict[tuple, list[RunSpec]] = {}
    for s in specs:
        k = _chain_key(s)
        if k is not None:
            chains.setdefault(k, []).append(s)

    def ready(s: RunSpec) -> bool:
        k = _chain_key(s)
        if k is None or budget_of(s) is None:
            return True
        return all(o.run_id in done for o in chains[k] if o.dataset.size < s.dataset.size)

    def skip_reason(s: RunSpec) -> str | None:
        k = _chain_key(s)
        budget = budget_of(s)
        if k is None or budget is None:
            return None
        smaller = [done[o.run_id] for o in chains[k] if o.dataset.size < s.dataset.size]
        stopped = sorted({r.spec.dataset.size for r in smaller
                          if r.status in (STATUS_SKIPPED, STATUS_TIMEOUT)})
        if stopped:
            return (f"skipped: size {stopped[0]} of this method already exceeded the budget "
                    f"of {budget:g} s")
        ok = [r for r in smaller if r.status == STATUS_OK]
        proj, slope, used = project_time([r.spec.dataset.size for r in ok],
                                         [r.metrics.get("wall_s", np.nan) for r in ok],
                                         s.dataset.size)
        if math.isfinite(proj) and proj > budget:
            return (f"skipped: projected run time {proj:.3g} s exceeds the budget of "
                    f"{budget:g} s (projected from sizes {used[0]:g}, {used[1]:g}, log-log "
                    f"slope {slope:.2f})")
        return None

    if scheduler:
        backend: Any = _DaskBackend(scheduler)
    elif jobs <= 0:
        backend = _InlineBackend()
    else:
        backend = _LocalBackend(jobs)
    running: dict[Any, tuple[RunSpec, bool]] = {}

    def progress_path(s: RunSpec) -> str:
        return str(out / ".progress" / s.run_id)

    def show_progress() -> None:
        if quiet:
            return
        parts = []
        for s, _ in running.values():
            p = ProgressFile.read(progress_path(s))
            step = f" step {p[0]}/{p[1]}" if p else ""
            parts.append(f"{s.display} on {s.dataset.label(with_seed=True)}{step}")
        bar.set_postfix_str("; ".join(parts), refresh=True)

    try:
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
                data, exc = backend.outcome(fut)
                if exc is not None and backend.is_broken(exc) and not isolated:
                    running[backend.isolate(s, budget_of(s), progress_path(s))] = (s, True)
                    continue  # retry alone to find the culprit
                if exc is not None:
                    msg = (f"worker process died ({type(exc).__name__}: {exc})"
                           if backend.is_broken(exc) else f"{type(exc).__name__}: {exc}")
                    res = RunRecord(spec=s, status=STATUS_FAILED, diagnostics=Diagnostics(
                        error=msg, traceback="".join(traceback.format_exception(exc))))
                else:
                    res = decode(data, where=f"result of {s.run_id}")
                finish(res)
                Path(progress_path(s)).unlink(missing_ok=True)
    except KeyboardInterrupt:
        backend.terminate()
        bar.close()
        results = [done[i] for i in ids if i in done]
        try:
            report.write_aggregates(out, results, cfg)
        except OSError:
            pass
        raise SweepInterrupted(results, out) from None
    finally:
        bar.close()
        backend.close()
    results = [done[i] for i in ids]
    report.write_aggregates(out, results, cfg)
    return results


def scaling_specs(methods: Sequence[str], family: str, sizes: Sequence[int],
                  seeds: Sequence[int], *, steps: int | None = None,
                  overrides: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Run specs of a scaling sweep: every method x size x seed (same data per size and seed)."""
    out = []
    for size in sorted(int(s) for s in sizes):
        for seed in seeds:
            p = dict(overrides or {})
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("scaling", seed=seed, family=family, size=size, **p)
            out.extend(RunSpec(method=m, dataset=ds, seed=seed) for m in methods)
    return out
