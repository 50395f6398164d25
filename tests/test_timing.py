"""What the harness times is the method's work, on clocks that survive a loaded machine.

* The steps a run times are handed on with ``checked=True``: the input checks ran once,
  when the ``Dataset`` was built (every check of ``DatasetInfo.check_step`` is also a
  check of ``Dataset.validate``: both reject the same bad steps).
* ``Mapper.warm_up`` compiles or loads the hybrid's kernels before the first step: after it
  a run adds no compiled signature, and warming up changes no result.
* Per-step CPU time beside wall time: a method that sleeps costs wall time and no CPU; a
  method that burns CPU in a thread of its own is read on the process clock.
* The budget counts the method's time (construction and steps), not the harness's queries
  or the warm-up; the final answer, the queries, the evaluation and the start-up are
  reported apart.
* Reports read times on the CPU clock by default and warn at the top when the load
  exceeded the cores.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from compare.core import evaluate as E
from compare.core.record import Timings
from compare.data.simulate import PaperScenarioConfig, paper_scenario
from compare.report.report import time_columns, write_report
from compare.run.results import load_summary
from compare.run.runner import run_method
from hybrid import bivariate as bv
from hybrid import obsmodel as om
from hybrid.contract import LandmarkEstimates
from hybrid.data import Dataset, DatasetInfo
from hybrid.errors import DataError
from hybrid.mapper import HybridMapper
from tests.failing_mapper import WarningMapper

ROOT = Path(__file__).parents[1]


def _paper(steps: int = 60, anchors: int = 3) -> Dataset:
    return paper_scenario(PaperScenarioConfig(n_anchors=anchors),
                          rng=np.random.default_rng(0)).truncated(steps)


# ----------------------------------------------------------------------------- test mappers
class SleepingMapper(WarningMapper):
    """Sleeps 20 ms per step: wall time, no CPU time."""

    def _update(self, step):
        time.sleep(0.02)
        super()._update(step)


class BurningMapper(WarningMapper):
    """Burns ``SPLAM_TEST_BURN`` seconds of CPU (default 0.05) per step."""

    def _update(self, step):
        end = time.thread_time() + float(os.environ.get("SPLAM_TEST_BURN", "0.05"))
        while time.thread_time() < end:
            pass
        super()._update(step)


class BusyThreadMapper(WarningMapper):
    """Each step burns about 20 ms of CPU in a thread of its own while the caller waits."""

    def _update(self, step):
        def burn():
            end = time.thread_time() + 0.02
            while time.thread_time() < end:
                pass

        th = threading.Thread(target=burn)
        th.start()
        th.join()
        super()._update(step)


class SlowQueriesMapper(WarningMapper):
    """Cheap steps, a slow warm-up and slow answers to the harness's queries."""

    def warm_up(self):
        time.sleep(0.5)

    def landmark_means(self):
        time.sleep(0.01)
        return LandmarkEstimates.empty(cov=False)

    def landmarks(self):
        time.sleep(0.3)
        return LandmarkEstimates.empty()


# ----------------------------------------------------------------------------- input checks
def test_the_harness_times_no_input_check(monkeypatch):
    calls = []
    real = DatasetInfo.check_step
    monkeypatch.setattr(DatasetInfo, "check_step",
                        lambda self, step: calls.append(step.index) or real(self, step))
    ds = _paper(30)
    rec = run_method("dead_reckoning", ds, seed=0)
    assert rec.status == "ok" and len(rec.timings.step_ns) == 30
    assert calls == []  # the Dataset validated every step when it was built
    m = WarningMapper(ds.info)
    m.step(ds.step(0))  # the public call without checked=True still checks
    assert calls == [0]


@pytest.mark.parametrize("corrupt", ["nan_z", "negative_range", "unknown_id", "asym_cov",
                                     "nan_odometry", "indefinite_odometry_cov"])
def test_dataset_validation_rejects_what_check_step_rejects(corrupt):
    """A step ``check_step`` rejects cannot be part of a Dataset: the harness may skip it."""
    ds = _paper(20)
    t = 5
    i = int(ds.meas_offsets[t])
    assert ds.meas_offsets[t + 1] > i  # step 5 has measurements
    odo, odo_cov = ds.odometry.copy(), ds.odometry_cov.copy()
    ids, z, zc = ds.meas_ids.copy(), ds.meas_z.copy(), ds.meas_cov.copy()
    if corrupt == "nan_z":
        z[i, 1] = np.nan
    elif corrupt == "negative_range":
        z[i, 0] = -1.0
    elif corrupt == "unknown_id":
        ids[i] = 10_000
    elif corrupt == "asym_cov":
        zc[i, 0, 1] += 1e-3
    elif corrupt == "nan_odometry":
        odo[t, 0] = np.nan
    else:
        odo_cov[t] = np.diag([1.0, -1.0, 1.0])
    fields = dict(odometry=odo, odometry_cov=odo_cov, meas_ids=ids, meas_z=z, meas_cov=zc)
    bad_step = dataclasses.replace(ds.step(t), odometry=odo[t], odometry_cov=odo_cov[t],
                                   landmark_ids=ids[i:ds.meas_offsets[t + 1]],
                                   z=z[i:ds.meas_offsets[t + 1]],
                                   z_cov=zc[i:ds.meas_offsets[t + 1]])
    with pytest.raises(DataError, match="step 5"):
        ds.info.check_step(bad_step)
    with pytest.raises(DataError, match="step 5"):
        dataclasses.replace(ds, **fields)


# ----------------------------------------------------------------------------- warm-up
KERNELS = [(bv, "_cell_probs_nb"), (bv, "_phi2_tail_nb"), (bv, "_owens_t_nb"),
           (om, "_error_moments_nb"), (om, "_direction_moments_nb")]


def _signatures() -> dict[str, int]:
    return {name: len(getattr(mod, name).signatures) for mod, name in KERNELS}


_WARM_SCRIPT = """
import json, sys
import numpy as np
from hybrid import bivariate as bv, obsmodel as om
from hybrid.frontend import DiscretisationConfig
from hybrid.mapper import HybridConfig, HybridMapper
from tests.test_timing import KERNELS, _paper

def sigs():
    return {n: len(getattr(m, n).signatures) for m, n in KERNELS}

disc = {"fast": {}, "faithful": {"model": "faithful"},
        "block": {"obs_model": om.ObsModelOptions(geometry="block")}}[sys.argv[1]]
ds = _paper(80)
m = HybridMapper(ds.info, HybridConfig(discretisation=DiscretisationConfig(**disc)))
fresh = sigs()
m.warm_up()
warm = sigs()
for t in range(ds.n_steps):
    m.step(ds.step(t), checked=True)
print(json.dumps({"fresh": fresh, "warm": warm, "after": sigs(),
                  "accepted": m.stats()["updates_accepted"]}))
"""


@pytest.mark.skipif(not bv.numba_available(), reason="numba not installed")
@pytest.mark.parametrize("model", ["fast", "faithful", "block"])
def test_warm_up_compiles_every_kernel_a_run_uses(model):
    """In a fresh interpreter (nothing compiled or loaded yet): after ``warm_up`` no step
    compiles or loads a kernel, so the first timed step is the method's work."""
    env = {**os.environ, "SPLAM_KERNEL": "numba"}
    proc = subprocess.run([sys.executable, "-c", _WARM_SCRIPT, model], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sum(out["fresh"].values()) == 0
    assert sum(out["warm"].values()) >= 2, out
    assert out["accepted"] > 0  # the models were computed
    assert out["after"] == out["warm"], out


def test_warm_up_changes_no_result():
    ds = _paper(80)
    a, b = HybridMapper(ds.info), HybridMapper(ds.info)
    b.warm_up()
    for t in range(ds.n_steps):
        a.step(ds.step(t))
        b.step(ds.step(t), checked=True)
    ea, eb = a.landmarks(), b.landmarks()
    np.testing.assert_array_equal(ea.mean, eb.mean)
    np.testing.assert_array_equal(ea.cells.probs, eb.cells.probs)
    np.testing.assert_array_equal(a.pose().cov, b.pose().cov)


def test_budget_counts_cpu_time_not_waiting():
    """A method that waits (sleeps) uses no CPU: the budget does not stop it; one that
    burns CPU is stopped after the first step past the budget."""
    ds = _paper(20)
    rec = run_method("tests.test_timing:SleepingMapper", ds, seed=0, budget_s=0.1)
    assert rec.status == "ok" and rec.timings.step_total_s > 0.3
    rec = run_method("tests.test_timing:BurningMapper", ds, seed=0, budget_s=0.2)
    assert rec.status == "timeout" and 3 <= rec.diagnostics.steps_done <= 6
    assert "the method's CPU time" in rec.reason and "budget 0.2 s" in rec.reason


def test_warm_up_time_is_reported_apart_and_not_budgeted():
    ds = _paper(40)
    rec = run_method("tests.test_timing:SlowQueriesMapper", ds, seed=0, budget_s=0.2)
    t = rec.timings
    assert rec.status == "ok", rec.reason  # 0.4 s of queries and 0.5 s of warm-up
    assert t.warmup_s >= 0.5 and t.final_query_s >= 0.3 and t.query_s >= 0.4
    assert t.method_s < 0.2
    m = rec.metrics
    assert m["warmup_s"] == t.warmup_s and m["final_query_s"] == t.final_query_s
    # the harness's own time excludes warm-up, queries and the final answer
    assert m["harness_s"] < m["wall_s"] - 1.2


# ----------------------------------------------------------------------------- clocks
def test_cpu_time_beside_wall_time():
    ds = _paper(15)
    rec = run_method("tests.test_timing:SleepingMapper", ds, seed=0)
    t, m = rec.timings, rec.metrics
    assert t.cpu_clock == "thread" and m["cpu_threaded"] == 0.0
    assert m["step_median_us"] >= 20_000 > 20 * m["cpu_step_median_us"]
    assert m["cpu_wall_frac"] < 0.05
    assert len(t.step_thread_ns) == len(t.step_process_ns) == len(t.step_ns) == 15
    assert np.all(t.step_process_ns >= 0) and np.all(t.step_thread_ns >= 0)
    np.testing.assert_array_equal(t.step_times_ns("wall"), t.step_ns)
    np.testing.assert_array_equal(t.step_times_ns("cpu"), t.step_thread_ns)


def test_threads_of_the_method_are_read_on_the_process_clock():
    ds = _paper(15)
    rec = run_method("tests.test_timing:BusyThreadMapper", ds, seed=0)
    t, m = rec.timings, rec.metrics
    assert t.cpu_clock == "process" and m["cpu_threaded"] == 1.0
    # the burning thread's 20 ms per step show on the process clock, not the caller's
    assert m["cpu_step_median_us"] >= 15_000
    assert float(np.median(t.step_thread_ns)) < 5e6


def test_record_without_cpu_times_falls_back_to_wall():
    t = Timings(step_ns=np.array([5, 7, 9], dtype=np.int64))
    assert t.cpu_clock == "none" and t.step_cpu_ns is None
    np.testing.assert_array_equal(t.step_times_ns("cpu"), t.step_ns)
    with pytest.raises(ValueError, match="clock"):
        t.step_times_ns("gpu")
    m = E.time_metrics(t, 0)
    assert m["cpu_step_median_us"] == m["step_median_us"] == 0.007


def test_time_key_and_columns():
    assert E.time_key("step_median_full_us", "cpu") == "cpu_step_median_full_us"
    assert E.time_key("step_median_full_us", "wall") == "step_median_full_us"
    with pytest.raises(ValueError, match="clock"):
        E.time_key("step_median_us", "tsc")
    from compare.report.report import TABLE

    cpu = {k: h for k, h, _ in time_columns(TABLE, "cpu")}
    wall = {k: h for k, h, _ in time_columns(TABLE, "wall")}
    assert cpu["cpu_step_median_us"] == "step median, whole run, CPU (us)"
    assert cpu["step_median_us"] == "step median, whole run, wall (us)"
    assert wall["step_median_us"] == "step median, whole run, wall (us)"
    assert list(wall)[list(wall).index("step_median_us") + 1] == "cpu_step_median_us"


def test_load_is_recorded_and_reported(tmp_path):
    ds = _paper(10)
    rec = run_method("dead_reckoning", ds, seed=0)
    t = rec.timings
    assert t.cpu_count >= 1 and len(t.load_start) == 3 and np.isfinite(t.max_load)
    assert rec.metrics["load_start"] == t.load_start[0]
    idle = dataclasses.replace(t, load_start=(0.1, 0.1, 0.1), load_end=(0.2, 0.1, 0.1),
                               cpu_count=2)
    busy = dataclasses.replace(t, load_start=(6.5, 3.0, 1.0), load_end=(6.0, 3.0, 1.0),
                               cpu_count=2)
    for timings, warned in ((idle, False), (busy, True)):
        r = dataclasses.replace(rec, timings=timings)
        assert bool(load_summary([r])["overloaded_runs"]) is warned
        text = write_report(tmp_path / str(warned), [r], figures=False).read_text()
        assert ("**Machine load.**" in text) is warned
        assert "step median, whole run, CPU (us)" in text
    head = text.split("## ")[0]
    assert "exceeded the 2 cores during 1 of 1 runs (at most 6.5)" in head
    wall = write_report(tmp_path / "wall", [dataclasses.replace(rec, timings=busy)],
                        {"clock": "wall"}, figures=False).read_text()
    assert "`--clock wall`" in wall.split("## ")[0]


def test_clock_option_selects_the_report_clock(tmp_path, capsys):
    """``--clock wall`` reads the tables on wall time; a resume may change the clock."""
    from compare.cli.main import main

    out = tmp_path / "o"
    argv = ["compare", "--scenario", "paper", "--anchors", "3", "--seeds", "1", "--steps",
            "12", "--methods", "dead_reckoning", "--out", str(out), "--jobs", "0",
            "--quiet", "--no-figures"]
    assert main([*argv, "--clock", "wall"]) == 0
    assert "step median, whole run, wall (us)" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["clock"] == "wall"
    assert ("| step median, whole run, wall (us) | step median, whole run, CPU (us) |"
            in (out / "report.md").read_text())
    assert main([*argv, "--resume"]) == 0
    assert "step median, whole run, CPU (us)" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["clock"] == "cpu"
    assert ("| step median, whole run, CPU (us) | step median, whole run, wall (us) |"
            in (out / "report.md").read_text())
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--clock", "tsc"])
    assert exc.value.code == 2


def test_workers_run_blas_single_threaded_unless_told(tmp_path, monkeypatch):
    """Pool workers start with one BLAS/OpenMP thread (a spinning BLAS thread makes CPU
    time depend on the machine's load); a setting in the environment is kept."""
    from compare.core.specs import DatasetSpec, RunSpec
    from compare.run.runner import WORKER_THREADS, worker_environment
    from compare.run.sweep import run_sweep

    for k in WORKER_THREADS:
        monkeypatch.delenv(k, raising=False)
    assert worker_environment({"OMP_NUM_THREADS": "4"})["OMP_NUM_THREADS"] == "4"
    assert worker_environment({})["OPENBLAS_NUM_THREADS"] == "1"
    spec = RunSpec("dead_reckoning", DatasetSpec.make("paper", seed=0, steps=10, n_anchors=3))
    rec = run_sweep([spec], tmp_path, jobs=1, quiet=True)[0]
    assert rec.status == "ok", rec.error
    assert rec.environment["threads"] == WORKER_THREADS
