"""Faults of a sweep end in the right state: signals, worker processes, full disks, an
unreachable scheduler, bad scenario files, absurd sizes, corrupt run files, budgets.

Each test reproduces a fault as users met it: a real ``python -m compare.cli.main compare
--jobs 2`` killed with SIGTERM or SIGKILL (the surviving processes found by scanning
``/proc`` for a marker in their environment, which every worker and the resource tracker
inherit), a disk that fills up (the writer raising ``ENOSPC`` after N writes, half of the
bytes written), Ctrl-C while figures are drawn, a scheduler address nobody listens on, a
truncated ``.npz``, a damaged file in ``runs/``.
"""

from __future__ import annotations

import errno
import io
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from compare.cli import harness as cli_harness
from compare.cli.main import main
from compare.core.record import RunRecord, load_record
from compare.core.specs import DatasetSpec, RunSpec
from compare.run import sweep
from compare.run.sweep import SchedulerUnreachable, SweepWriteError, run_sweep

ROOT = Path(__file__).parents[1]
TINY = "tests.harness_fixtures:tiny_dataset"
SLOW = "tests.failing_mapper:SlowMapper"
MARK = "SPLAM_TEST_MARK"

linux_only = pytest.mark.skipif(not Path("/proc/self/environ").exists(),
                                reason="scans /proc for the sweep's processes")


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _tiny(out: Path, *extra) -> list[str]:
    return ["compare", "--scenario", TINY, "--param", "n_steps=12", "--param", "n_landmarks=4",
            "--jobs", "0", "--quiet", "--out", str(out), *map(str, extra)]


# ============================================================================ processes
def _marked(mark: str) -> list[int]:
    """Live processes (not zombies) whose environment holds ``MARK=mark``."""
    needle = f"{MARK}={mark}".encode()
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if needle not in (d / "environ").read_bytes().split(b"\0"):
                continue
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:  # gone, or not ours
            continue
        if state != "Z":
            found.append(int(d.name))
    return found


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _survivors(mark: str, within: float) -> list[tuple[int, str]]:
    """The marked processes still alive after waiting up to ``within`` seconds."""
    end = time.monotonic() + within
    while True:
        left = _marked(mark)
        if not left or time.monotonic() > end:
            return [(p, _cmdline(p)) for p in left]
        time.sleep(0.1)


def _kill_all(pids) -> None:
    for pid, _ in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


class _Sweep:
    """A real ``splam compare --jobs 2`` (this working copy's code) in a subprocess; its
    output goes to files (a pipe would stay open as long as any worker lives)."""

    def __init__(self, tmp: Path, mark: str, *, sleep: float, seeds: int = 3) -> None:
        self.out = tmp / "o"
        argv = [sys.executable, "-m", "compare.cli.main", "compare", "--scenario", TINY,
                "--steps", "12", "--param", "n_landmarks=4", "--methods", SLOW,
                "dead_reckoning", "--seeds", str(seeds), "--jobs", "2", "--no-figures",
                "--out", str(self.out)]
        env = {**os.environ, MARK: mark, "SPLAM_TEST_SLEEP": str(sleep),
               "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get(
                   "PYTHONPATH")])])}
        self.err_path = tmp / "stderr.txt"
        with open(self.err_path, "w") as err, open(tmp / "stdout.txt", "w") as so:
            self.proc = subprocess.Popen(argv, stdout=so, stderr=err, cwd=ROOT, env=env,
                                         start_new_session=True)
        self.pid = self.proc.pid

    @property
    def err(self) -> str:
        return self.err_path.read_text()

    def wait_for(self, pred, what: str, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while not pred():
            if self.proc.poll() is not None:
                pytest.fail(f"the sweep ended ({self.proc.returncode}) before {what}: "
                            f"{self.err[-2000:]}")
            if time.monotonic() > end:
                self.proc.kill()
                pytest.fail(f"timed out waiting for {what}")
            time.sleep(0.01)

    def signal(self, sig: int) -> int:
        """Send ``sig``; the exit status."""
        try:
            os.kill(self.pid, sig)
            return self.proc.wait(timeout=60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


def _children(sweep_: _Sweep, mark: str) -> list[int]:
    return [p for p in _marked(mark) if p != sweep_.pid]


@linux_only
def test_sigterm_keeps_finished_runs_writes_the_report_and_no_worker_survives(tmp_path,
                                                                              capsys,
                                                                              monkeypatch):
    """SIGTERM while runs are in flight: exit 143, one line naming what is kept, the report of
    the finished runs and the --resume command; no worker and no resource tracker left. The
    printed command then finishes the sweep, keeping the saved runs."""
    mark = uuid.uuid4().hex
    sw = _Sweep(tmp_path, mark, sleep=0.4)
    out = sw.out
    sw.wait_for(lambda: (out / "runs").is_dir() and any((out / "runs").glob("*.npz")),
                "the first run was saved")
    rc = sw.signal(signal.SIGTERM)
    left = _survivors(mark, 10.0)
    _kill_all(left)
    assert not left, f"processes outlived the sweep: {left}"
    err = sw.err
    assert rc == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    m = re.search(r"terminated \(SIGTERM\): (\d+) of 6 run\(s\) finished and kept", lines[0])
    assert m and int(m.group(1)) >= 1, err
    assert f"report of those: {out / 'report.md'}" in lines[0]
    assert "(terminated (SIGTERM))" in (out / "report.md").read_text().splitlines()[0]
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.npz")}
    assert len(kept) == int(m.group(1))
    cmd = shlex.split(lines[0].split("continue with: ", 1)[1])
    assert cmd[0] == "splam" and cmd[-1] == "--resume" and str(out) in cmd
    monkeypatch.setenv("SPLAM_TEST_SLEEP", "0")
    rc, _, err = _run([*cmd[1:], "--jobs", "0", "--quiet"], capsys)
    assert rc == 0, err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.npz")
            if p.name in kept} == kept
    assert len(list((out / "runs").glob("*.npz"))) == 6


@linux_only
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_signal_as_the_workers_start_leaves_no_process(tmp_path, sig):
    """The sweep's process signalled the moment its first worker process exists, before the
    worker has run its initialiser (the race of a worker that read ``os.getppid()`` after
    its parent was gone and then watched init): every worker and the resource tracker end
    within seconds. SIGTERM exits 143 with nothing finished and says so in one line."""
    mark = uuid.uuid4().hex
    sw = _Sweep(tmp_path, mark, sleep=0.4)
    sw.wait_for(lambda: any("spawn_main" in _cmdline(p) for p in _children(sw, mark)),
                "a worker process started")
    rc = sw.signal(sig)
    left = _survivors(mark, 10.0)
    _kill_all(left)
    assert not left, f"processes outlived the sweep: {left}"
    if sig == signal.SIGTERM:
        err = sw.err
        assert rc == 143, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert "terminated (SIGTERM): 0 of 6 run(s) finished" in lines[0], err
        assert "--resume" in lines[0]
    else:
        assert rc == -signal.SIGKILL


# ============================================================================ full disk
def test_disk_full_during_runs_exits_1_naming_the_saved_runs_and_resume(tmp_path, capsys,
                                                                        monkeypatch):
    """The second run cannot be written (ENOSPC): exit 1 (runs ran), the error once, the run
    already saved by name, the resume command; that command then finishes the sweep."""
    real = sweep.save_record
    calls: list[Path] = []

    def full(path, rec):
        calls.append(Path(path))
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, f"cannot write {path}: {os.strerror(errno.ENOSPC)}")
        return real(path, rec)

    monkeypatch.setattr(sweep, "save_record", full)
    out = tmp_path / "o"
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--seeds", 3,
                            "--no-figures"), capsys)
    assert rc == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("splam compare: error: cannot write ")
    assert "No space left on device" in lines[0] and "[Errno 28] [Errno 28]" not in err
    assert str(calls[1]) in lines[0]
    assert f"1 run(s) already saved in {out / 'runs'} ({calls[0].stem})" in lines[0]
    assert f"report of those: {out / 'report.md'}" in lines[0]
    cmd = shlex.split(lines[0].split("continue with: ", 1)[1])
    assert "--resume" in cmd
    first = calls[0].stat().st_mtime_ns
    monkeypatch.setattr(sweep, "save_record", real)
    rc, _, err = _run(cmd[1:], capsys)
    assert rc == 0, err
    assert calls[0].stat().st_mtime_ns == first and len(list((out / "runs").iterdir())) == 3


def _full_after(n: int, calls: list):
    """A ``Figure.savefig`` that, from its ``n``-th call on, writes half of the figure to its
    target and raises ENOSPC, as a file system that fills up mid-write does."""
    from matplotlib.figure import Figure

    real = Figure.savefig

    def savefig(self, fname, **kw):
        calls.append(fname)
        if len(calls) < n:
            return real(self, fname, **kw)
        buf = io.BytesIO()
        real(self, buf, **kw)
        data = buf.getvalue()[: len(buf.getvalue()) // 2]
        if hasattr(fname, "write"):
            fname.write(data)
        else:
            Path(fname).write_bytes(data)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    return savefig


def _complete_figures(out: Path) -> None:
    for p in (out / "figures").iterdir():
        data = p.read_bytes()
        if p.suffix == ".svg":
            assert data.rstrip().endswith(b"</svg>"), f"truncated {p}"
        elif p.suffix == ".png":
            assert data[-8:-4] == b"IEND", f"truncated {p}"
        else:
            pytest.fail(f"unexpected file {p} (a temporary file left behind?)")


def test_disk_full_while_writing_figures_leaves_no_truncated_file(tmp_path, capsys,
                                                                  monkeypatch):
    """Every run is saved, then the disk fills while the figures are written: exit 1 (not 2),
    no report.md and no truncated figure, the saved runs named, and ``--resume`` writes the
    report and the figures without running anything again."""
    from matplotlib.figure import Figure

    calls: list = []
    monkeypatch.setattr(Figure, "savefig", _full_after(4, calls))
    out = tmp_path / "o"
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--seeds", 2), capsys)
    assert rc == 1, err
    line = err.strip().splitlines()[-1]
    assert "all 2 run(s) finished and are saved in" in line and "No space left" in line, err
    assert not (out / "report.md").exists()
    _complete_figures(out)
    assert len(calls) == 4
    runs = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    cmd = shlex.split(line.split("write it with: ", 1)[1])
    monkeypatch.undo()
    rc, _, err = _run(cmd[1:], capsys)
    assert rc == 0, err
    assert (out / "report.md").is_file()
    _complete_figures(out)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == runs


def test_disk_full_while_writing_the_report_exits_1(tmp_path, capsys, monkeypatch):
    """report.md itself cannot be written: exit 1, nothing truncated, --resume redoes it."""
    from compare.report import report

    real = report.atomic_write_text

    def full(path, text):
        if Path(path).name == "report.md":
            raise OSError(errno.ENOSPC, f"cannot write {path}: {os.strerror(errno.ENOSPC)}")
        return real(path, text)

    monkeypatch.setattr(report, "atomic_write_text", full)
    out = tmp_path / "o"
    argv = _tiny(out, "--methods", "dead_reckoning", "--no-figures")
    rc, _, err = _run(argv, capsys)
    assert rc == 1 and "the report could not be written" in err, err
    assert not (out / "report.md").exists()
    monkeypatch.undo()
    rc, _, err = _run([*argv, "--resume"], capsys)
    assert rc == 0 and (out / "report.md").is_file(), err


# ============================================================================ Ctrl-C in figures
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_while_figures_are_drawn(tmp_path, capsys, monkeypatch, sig, status):
    """The signal arrives inside matplotlib, which reports it as its own error ("Invalid
    affine transformation matrix"): still an interrupt (130 / 143), the finished runs kept,
    a report of them written, the resume command printed."""
    from matplotlib.figure import Figure

    from compare.run import interrupts

    # the signal must not be ignored by how pytest was started (a background job of a
    # non-interactive shell starts with SIGINT ignored), nor held back by another test
    monkeypatch.setattr(interrupts, "_defer_depth", 0)
    monkeypatch.setattr(interrupts, "_pending", None)
    old = signal.signal(sig, signal.default_int_handler)
    request_restore = lambda: signal.signal(sig, old)  # noqa: E731
    real = Figure.savefig
    calls: list = []
    seen: dict = {}

    def savefig(self, fname, **kw):
        calls.append(fname)
        if len(calls) == 3:
            seen.update(handler=signal.getsignal(sig), depth=interrupts._defer_depth)
            try:
                os.kill(os.getpid(), sig)
                time.sleep(5)  # the handler raises here
            except KeyboardInterrupt:
                raise ValueError("Invalid affine transformation matrix") from None
        return real(self, fname, **kw)

    monkeypatch.setattr(Figure, "savefig", savefig)
    out = tmp_path / "o"
    try:
        rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--seeds", 2), capsys)
    finally:
        request_restore()
    assert rc == status, (err, len(calls), seen)
    line = err.strip().splitlines()[-1]
    assert "error" not in line and "2 of 2 run(s) finished and kept" in line, err
    assert f"report of those: {out / 'report.md'}" in line and "--resume" in line
    assert "interrupted" in (out / "report.md").read_text().splitlines()[0] or \
        "terminated" in (out / "report.md").read_text().splitlines()[0]
    _complete_figures(out)
    monkeypatch.undo()
    rc, _, err = _run([*shlex.split(line.split("continue with: ", 1)[1])[1:]], capsys)
    assert rc == 0, err
    assert "interrupted" not in (out / "report.md").read_text().splitlines()[0]


# ============================================================================ scheduler
def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_found_before_anything_is_written(tmp_path, capsys):
    """A scheduler address nobody listens on: exit 2 within seconds, naming the address; no
    results folder is created (so the same --out is usable at once) and --force has not
    deleted the earlier results."""
    addr = f"tcp://127.0.0.1:{_closed_port()}"
    out = tmp_path / "o"
    t0 = time.monotonic()
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--scheduler", addr), capsys)
    assert rc == 2 and f"cannot reach the Dask scheduler at {addr}" in err, err
    assert time.monotonic() - t0 < sweep.SCHEDULER_TIMEOUT_S
    assert not out.exists()
    assert _run(_tiny(out, "--methods", "dead_reckoning", "--no-figures"), capsys)[0] == 0
    runs = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--scheduler", addr,
                            "--force"), capsys)
    assert rc == 2 and addr in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == runs


def test_run_sweep_checks_the_scheduler_before_creating_the_folder(tmp_path):
    addr = f"tcp://127.0.0.1:{_closed_port()}"
    spec = RunSpec("dead_reckoning", DatasetSpec.make(TINY, n_steps=5))
    with pytest.raises(SchedulerUnreachable, match=re.escape(addr)):
        run_sweep([spec], tmp_path / "a" / "b", scheduler=addr, quiet=True)
    assert not (tmp_path / "a").exists()


# ============================================================================ scenario files
@pytest.fixture
def no_sweep(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("run_sweep was called although the arguments are invalid")

    monkeypatch.setattr(cli_harness, "run_sweep", boom)


def _saved(tmp_path: Path) -> Path:
    path = tmp_path / "good.npz"
    assert main(["simulate", "--scenario", "paper", "--steps", "20", "-o", str(path)]) == 0
    return path


def test_a_truncated_scenario_file_is_refused_before_any_run(tmp_path, capsys, no_sweep):
    """The message of ``splam dataset info`` and exit 2, before any run starts; no folder."""
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(_saved(tmp_path).read_bytes()[:3000])
    capsys.readouterr()
    rc, _, info = _run(["dataset", "info", trunc], capsys)
    assert rc == 2
    diagnosis = info.split("error: ", 1)[1].strip()
    assert str(trunc) in diagnosis and "truncated" in diagnosis
    out = tmp_path / "o"
    rc, _, err = _run(["compare", "--scenario", trunc, "--methods", "hybrid", "ekf_slam",
                       "--out", out], capsys)
    assert rc == 2
    assert err.strip() == f"splam compare: error: {diagnosis}"
    assert not out.exists()


def test_a_scenario_file_is_loaded_once_for_every_run(tmp_path, capsys, monkeypatch):
    from compare.data import scenarios

    path = _saved(tmp_path)
    loads: list = []
    real = scenarios.load_dataset
    monkeypatch.setattr(scenarios, "load_dataset", lambda p: loads.append(p) or real(p))
    monkeypatch.setattr(cli_harness, "run_sweep", lambda specs, out, **kw: [
        RunRecord(spec=s, status="ok") for s in specs])
    monkeypatch.setattr("compare.cli.harness.write_report", lambda *a, **k: None)
    rc, _, err = _run(["compare", "--scenario", path, "--methods", "dead_reckoning",
                       "ekf_slam", "--seeds", 3, "--quiet", "--out", tmp_path / "o"], capsys)
    assert rc == 0, err
    assert len(loads) == 1


@pytest.mark.parametrize("argv, limit", [
    (["compare", "--steps", "99999999999999999999999"], "from 1 to 2000000"),
    (["compare", "--steps", "100000000"], "from 1 to 2000000"),
    (["scale", "--family", "coverage", "--sizes", "100", "100000000"], "from 1 to 500000"),
    (["compare", "--seeds", "100000"], "from 1 to 10000"),
    (["paper", "--steps", "100000000"], "from 1 to 2000000"),
    (["separation", "--steps", "100000000"], "from 1 to 2000000"),
    (["gate", "--seeds", "100000"], "from 1 to 10000"),
    (["stochastic", "--steps", "100000000"], "from 1 to 2000000"),
])
def test_absurd_sizes_are_refused_naming_the_limit(capsys, no_sweep, argv, limit):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert limit in err and "Traceback" not in err, err


@pytest.mark.parametrize("argv, match", [
    (["compare", "--scenario", "paper", "--param", "n_steps=100000000"],
     "n_steps must be at most 2000000"),
    (["compare", "--scenario", "scaling", "--param", "family=density", "--param",
      "size=100000000"], "size must be at most 500000"),
])
def test_absurd_dataset_parameters_are_refused_naming_the_limit(tmp_path, capsys, no_sweep,
                                                                argv, match):
    rc, _, err = _run([*argv, "--out", tmp_path / "o"], capsys)
    assert rc == 2 and match in err, err


# ============================================================================ corrupt run files
@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_corrupt_run_file_is_set_aside_and_rerun_on_resume(tmp_path, capsys, damage):
    out = tmp_path / "o"
    argv = _tiny(out, "--methods", "dead_reckoning", "--seeds", 2, "--no-figures")
    assert _run(argv, capsys)[0] == 0
    victim, other = sorted((out / "runs").glob("*.npz"))
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"not a record")
    kept = other.stat().st_mtime_ns
    rc, _, err = _run([*argv, "--resume"], capsys)
    assert rc == 0, err
    moved = out / "runs" / "corrupt" / victim.name
    assert f"{victim}: not a readable run record" in err and f"moved to {moved}" in err, err
    assert moved.is_file() and moved.stat().st_size < len(data)
    assert load_record(victim).status == "ok"
    assert other.stat().st_mtime_ns == kept
    res = json.loads((out / "results.json").read_text())
    assert res["counts"]["ok"] == 2


# ============================================================================ budgets
#: Burns CPU per step: a budget counts the method's CPU time (sleeping would not count).
BURN = "tests.test_timing:BurningMapper"


def test_resume_with_a_larger_budget_reruns_the_timeouts_and_says_so(tmp_path, capsys,
                                                                     monkeypatch):
    monkeypatch.setenv("SPLAM_TEST_BURN", "0.05")
    specs = [RunSpec(BURN, DatasetSpec.make(TINY, seed=0, n_steps=30)),
             RunSpec("dead_reckoning", DatasetSpec.make(TINY, seed=0, n_steps=30))]
    first = run_sweep(specs, tmp_path, jobs=0, quiet=True, budget=0.3)
    assert [r.status for r in first] == ["timeout", "ok"]
    assert first[0].environment["budget_s"] == 0.3
    capsys.readouterr()
    # the same budget (or a smaller one): the timeout stands, nothing runs, nothing said
    seen: list = []
    again = run_sweep(specs, tmp_path, jobs=0, quiet=True, resume=True, budget=0.2,
                      on_result=seen.append)
    assert not seen and [r.status for r in again] == ["timeout", "ok"]
    assert capsys.readouterr().err == ""
    # a larger one: a timeout under 0.3 s is no result under 60 s
    monkeypatch.setenv("SPLAM_TEST_BURN", "0")
    later = run_sweep(specs, tmp_path, jobs=0, quiet=True, resume=True, budget=60.0,
                      on_result=seen.append)
    err = capsys.readouterr().err
    assert "--resume: 1 run(s) that timed out under a smaller budget will run again: " \
           "BurningMapper on " in err and "(budget 0.3 s, now 60 s)" in err, err
    assert [r.run_id for r in seen] == [specs[0].run_id]
    assert [r.status for r in later] == ["ok", "ok"]
    assert later[0].environment["budget_s"] == 60.0


def test_resume_without_a_budget_reruns_the_timeouts(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SPLAM_TEST_BURN", "0.05")
    specs = [RunSpec(BURN, DatasetSpec.make(TINY, seed=0, n_steps=30))]
    assert run_sweep(specs, tmp_path, jobs=0, quiet=True, budget=0.3)[0].status == "timeout"
    monkeypatch.setenv("SPLAM_TEST_BURN", "0")
    res = run_sweep(specs, tmp_path, jobs=0, quiet=True, resume=True)
    assert res[0].status == "ok"
    assert "(budget 0.3 s, now none)" in capsys.readouterr().err


def test_a_timeout_without_its_budget_uses_the_sweep_budget_recorded(tmp_path, capsys,
                                                                     monkeypatch):
    """A record written before runs carried their budget: the budget of the sweep recorded in
    results.json decides (kept under the same budget, run again under a larger one)."""
    from compare.core.record import save_record

    monkeypatch.setenv("SPLAM_TEST_BURN", "0.05")
    specs = [RunSpec(BURN, DatasetSpec.make(TINY, seed=0, n_steps=30))]
    rec = run_sweep(specs, tmp_path, jobs=0, quiet=True, budget=0.3)[0]
    assert rec.status == "timeout"
    rec.environment.pop("budget_s")
    save_record(tmp_path / "runs" / f"{rec.run_id}.npz", rec)
    assert run_sweep(specs, tmp_path, jobs=0, quiet=True, resume=True,
                     budget=0.3)[0].status == "timeout"
    assert capsys.readouterr().err == ""
    monkeypatch.setenv("SPLAM_TEST_BURN", "0")
    assert run_sweep(specs, tmp_path, jobs=0, quiet=True, resume=True,
                     budget=30.0)[0].status == "ok"
    assert "(budget 0.3 s, now 30 s)" in capsys.readouterr().err


# ============================================================================ exit status 2
def test_exit_2_means_nothing_ran(tmp_path, capsys):
    """A folder that cannot be created: nothing ran, exit 2; after a run has run every error
    is exit 1 (the tests above)."""
    blocker = tmp_path / "file"
    blocker.write_text("a file where the results folder should go")
    rc, _, err = _run(_tiny(blocker / "o", "--methods", "dead_reckoning"), capsys)
    assert rc == 2 and "cannot create the results folder" in err, err


def test_an_error_in_a_later_part_of_a_job_is_exit_1(tmp_path, capsys, monkeypatch):
    """``splam main`` runs its comparison, then its scaling part cannot even start (its folder
    cannot be created): runs did run, so exit 1 with the resume command, not 2."""
    def fake(specs, out, **kw):
        if kw.get("budget") is not None:  # the scaling part
            raise SweepWriteError(errno.ENOSPC, f"cannot create the results folder "
                                                        f"{out}: No space left on device")
        return [RunRecord(spec=s, status="ok") for s in specs]

    monkeypatch.setattr(cli_harness, "run_sweep", fake)
    monkeypatch.setattr("compare.cli.harness.write_report", lambda *a, **k: None)
    base = tmp_path / "m"
    rc, _, err = _run(["main", "--out", base, "--quiet"], capsys)
    assert rc == 1, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("splam main: error: cannot create the results folder")
    assert f"continue with: splam main --quiet --out {base} --resume" in line, line
