"""The comparison harness end to end: CLI runs, files, resume, failures, Dask, budget.

Spawned worker processes are slow to start, so the end-to-end sweep runs once
per module (a fixture) on a tiny dataset and several tests inspect its output.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from baselines.dead_reckoning import DeadReckoning, DeadReckoningConfig
from compare import cli_harness
from compare.harness import (
    DatasetSpec,
    RunResult,
    RunSpec,
    build_config,
    execute,
    load_results,
    project_time,
    resolve_method,
    run_method,
    run_sweep,
    to_tum,
)
from hybrid.contract import Mapper
from tests.harness_fixtures import tiny_dataset

TINY = "tests.harness_fixtures:tiny_dataset"
FAILING = "tests.failing_mapper:FailingMapper"
TIMING_KEYS = re.compile(r"(_s|_us|_mb)$")


@dataclasses.dataclass(frozen=True)
class Inner:
    a: int = 1


@dataclasses.dataclass(frozen=True)
class Cfg:
    inner: Inner = Inner()
    b: float = 0.0


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="splam")
    sub = parser.add_subparsers(dest="command", required=True)
    cli_harness.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def compare_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    rc = _cli(["compare", "--scenario", TINY, "--param", "n_steps=25", "--param",
               "n_landmarks=5", "--methods", "dead_reckoning", FAILING, "--seeds", "2",
               "--jobs", "2", "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def _runs_json(out: Path) -> dict:
    return {r["run_id"]: r for r in json.loads((out / "results.json").read_text())["runs"]}


# ---------------------------------------------------------------- end to end: compare
def test_compare_writes_every_promised_file(compare_out):
    out = compare_out
    for name in ("report.md", "results.json", "runs.csv"):
        assert (out / name).is_file(), name
    runs = sorted((out / "runs").glob("*.json"))
    assert len(runs) == 4  # 2 methods x 2 seeds
    figs = {p.name for p in (out / "figures").iterdir()}
    for kind in ("map", "error_vs_time", "convergence", "step_times"):
        for ext in ("png", "svg"):
            # one per dataset recipe: the seeds are its Monte Carlo runs
            assert sum(n.startswith(kind + "__") and n.endswith(ext) for n in figs) == 1, \
                (kind, ext, figs)
    report = (out / "report.md").read_text()
    linked = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert linked and all((out / p).is_file() for p in linked)
    assert "deliberate failure at step 3" in report
    tums = sorted((out / "trajectories").glob("*.tum"))
    assert len(tums) == 4  # two dead-reckoning runs + two ground truths
    res = json.loads((out / "results.json").read_text())
    for pkg in ("python", "numpy", "scipy", "gtsam"):
        assert res["environment"]["versions"][pkg]
    assert res["environment"]["machine"]["cpu_count"] >= 1
    assert res["seeds"] == [0, 1] and res["counts"] == {"ok": 2, "failed": 2, "skipped": 0}
    assert res["config"]["command"].startswith("splam")


def test_csv_and_json_agree_and_numbers_are_finite(compare_out):
    runs = _runs_json(compare_out)
    with open(compare_out / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(runs) == 4
    checked = 0
    for row in rows:
        r = runs[row["run_id"]]
        assert row["status"] == r["status"] and row["method"] == r["method"]
        for k, v in r["metrics"].items():
            cell = row[k]
            if v is None:
                assert cell == ""
            elif isinstance(v, bool):
                assert cell == ("true" if v else "false")
            elif isinstance(v, int | float):
                assert float(cell) == v, (k, cell, v)  # repr round-trips exactly
                checked += 1
        if r["status"] == "ok":
            m = r["metrics"]
            for k in ("lm_rmse", "lm_max", "ate_rmse", "heading_rmse", "step_median_us",
                      "step_p95_us", "step_total_s", "peak_rss_mb", "pose_nees_mean",
                      "lm_nees_mean", "conv_frac"):
                assert isinstance(m[k], float) and math.isfinite(m[k]), k
            assert m["step_median_us"] > 0 and m["peak_rss_mb"] > 1
            assert m["n_steps"] == 25 and m["lm_coverage"] > 0
    assert checked > 50


def test_failing_method_is_recorded_and_others_complete(compare_out):
    res = load_results(compare_out)
    by = {}
    for r in res.values():
        by.setdefault(r.spec.display, []).append(r)
    assert [r.status for r in by["dead_reckoning"]] == ["ok", "ok"]
    for r in by["FailingMapper"]:
        assert r.status == "failed"
        assert "RuntimeError: deliberate failure at step 3" in r.error
        assert "failing_mapper.py" in r.traceback
        assert "raised by FailingMapper.step at step 3" in r.traceback
        assert r.info["failed_step"] == 3


def test_convergence_bookkeeping_matches_metrics(compare_out):
    """The harness's O(L) convergence tracking equals compare.metrics.convergence_step
    applied to the stored per-landmark curves."""
    from compare.metrics import convergence_step

    for r in load_results(compare_out).values():
        if r.status != "ok":
            continue
        a = r.arrays
        ref = convergence_step(a["checkpoints"], a["ckpt_lm_error"], r.metrics["error_threshold"])
        np.testing.assert_array_equal(a["conv_step"], ref)
        assert a["checkpoints"][-1] == r.metrics["n_steps"]


def test_same_seed_same_results(compare_out):
    """A run repeated in this process gives the spawned worker's numbers exactly (timings
    and memory aside); another seed gives other data and other numbers."""
    spawned = [r for r in load_results(compare_out).values()
               if r.spec.display == "dead_reckoning"]
    for r in spawned:
        again = RunResult.from_dict(execute(r.spec))
        keys = [k for k in r.metrics if not TIMING_KEYS.search(k)]

        def same(a, b):
            return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))

        differ = [k for k in keys if not same(r.metrics[k], again.metrics[k])]
        assert len(keys) > 20 and not differ, differ
        np.testing.assert_array_equal(r.arrays["trajectory"], again.arrays["trajectory"])
        np.testing.assert_array_equal(r.arrays["lm_mean"], again.arrays["lm_mean"])
    a, b = sorted(spawned, key=lambda r: r.spec.seed)
    assert a.metrics["lm_rmse"] != b.metrics["lm_rmse"]


def test_tum_trajectory_files(compare_out):
    r = next(r for r in load_results(compare_out).values() if r.status == "ok")
    rows = np.loadtxt(compare_out / "trajectories" / f"{r.run_id}.tum")
    traj = r.arrays["trajectory"]
    assert rows.shape == (len(traj), 8)
    np.testing.assert_allclose(rows[:, 0], r.arrays["times"], atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:3], traj[:, :2], rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(rows[:, 3:6], 0.0)
    np.testing.assert_allclose(np.hypot(rows[:, 6], rows[:, 7]), 1.0, atol=1e-8)
    yaw = 2 * np.arctan2(rows[:, 6], rows[:, 7])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - traj[:, 2]))), 0.0, atol=1e-7)


def test_resume_runs_only_what_is_missing(compare_out, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(compare_out, out)
    runs = sorted((out / "runs").glob("*.json"))
    victim = next(p for p in runs if p.name.startswith("dead_reckoning"))
    before = {p.name: p.read_text() for p in runs if p != victim}
    victim.unlink()  # as if the sweep had been interrupted before this run finished
    seen = []
    specs = [RunSpec.from_dict(json.loads(t)["spec"]) for t in before.values()]
    specs.append(RunSpec.from_dict(json.loads((compare_out / "runs" / victim.name)
                                              .read_text())["spec"]))
    results = run_sweep(specs, out, jobs=1, resume=True, quiet=True,
                        on_result=lambda r: seen.append(r.run_id))
    assert seen == [victim.stem]
    assert victim.is_file()
    for name, text in before.items():
        assert (out / "runs" / name).read_text() == text  # untouched
    assert len(results) == 4 and {r.status for r in results} == {"ok", "failed"}
    with open(out / "runs.csv") as f:
        assert len(list(csv.DictReader(f))) == 4
    # retry_failed re-runs the recorded failures (and only those)
    seen.clear()
    run_sweep(specs, out, jobs=0, resume=True, retry_failed=True, quiet=True,
              on_result=lambda r: seen.append(r.spec.display))
    assert seen == ["FailingMapper", "FailingMapper"]


# ---------------------------------------------------------------- end to end: scale
def test_scale_cli_slopes_and_files(tmp_path):
    out = tmp_path / "scale"
    rc = _cli(["scale", "--family", "density", "--sizes", "40", "80", "--methods",
               "dead_reckoning", "--seeds", "1", "--steps", "30", "--jobs", "0", "--out",
               str(out), "--quiet"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    fit = res["scaling"]["density"]["dead_reckoning"]
    assert fit["sizes"] == [40, 80] and math.isfinite(fit["slope_step_median_us"])
    for ext in ("png", "svg"):
        assert (out / "figures" / f"scaling__density.{ext}").is_file()
    with open(out / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(int(r["size"]) for r in rows) == [40, 80]
    assert all(r["family"] == "density" and r["status"] == "ok" for r in rows)
    report = (out / "report.md").read_text()
    assert "Scaling: family `density`" in report and "slope" in report


def test_budget_skips_sizes_with_reason(tmp_path):
    """With a budget below the smallest run's time, the next sizes are skipped, not run."""
    specs = [RunSpec("dead_reckoning", DatasetSpec.make(TINY, seed=0, family="fake", size=s,
                                                        n_steps=10)) for s in (10, 20, 40)]
    ran = []
    results = run_sweep(specs, tmp_path, jobs=0, budget=1e-9, quiet=True,
                        on_result=lambda r: ran.append((r.spec.dataset.size, r.status)))
    assert ran == [(10, "ok"), (20, "skipped"), (40, "skipped")]
    assert "projected run time" in results[1].reason and "exceeds the budget" in \
        results[1].reason
    assert "smaller size" in results[2].reason
    with open(tmp_path / "runs.csv") as f:
        rows = {r["size"]: r for r in csv.DictReader(f)}
    assert rows["20"]["status"] == "skipped" and "budget" in rows["20"]["reason"]
    # a generous budget runs everything
    ran.clear()
    run_sweep(specs, tmp_path / "all", jobs=0, budget=1e6, quiet=True,
              on_result=lambda r: ran.append(r.status))
    assert ran == ["ok", "ok", "ok"]


def test_project_time_hand_values():
    # one size: prior slope
    assert project_time([100], [2.0], 1000, prior_slope=2.0) == pytest.approx((200.0, 2.0))
    # two sizes: local slope, medians over seeds
    p, s = project_time([100, 100, 200, 200], [1.0, 3.0, 7.0, 9.0], 400)
    assert s == pytest.approx(np.log(8 / 2) / np.log(2)) and p == pytest.approx(32.0)
    # a faster larger size never gives a negative slope
    assert project_time([10, 20], [2.0, 1.0], 40)[1] == 0.0
    assert np.isnan(project_time([], [], 10)[0])


# ---------------------------------------------------------------- end to end: paper
@pytest.mark.slow
def test_paper_cli_figures_and_summary(tmp_path):
    """``splam paper`` on a short run: Figs. 1 and 2 for K = 1 and K = 3, the per-landmark
    summary table and the observability diagnostic (in-process runs to keep it quick)."""
    pytest.importorskip("hybrid.mapper")
    out = tmp_path / "paper"
    rc = _cli(["paper", "--steps", "40", "--record-every", "5", "--jobs", "0", "--out",
               str(out), "--quiet"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["counts"]["ok"] == 4, [r["error"] for r in res["runs"]]
    gates = sorted((r["spec"]["dataset"]["params"]["n_anchors"],
                    r["spec"]["config"]["estimator"]["gate"]) for r in res["runs"])
    assert gates == [(1, False), (1, True), (3, False), (3, True)]
    figs = {p.name for p in (out / "figures").iterdir()}
    for n in (1, 2):
        for k in (1, 3):
            assert any(f.startswith(f"paper_fig{n}__paper-n_anchors={k}") and f.endswith(".png")
                       for f in figs), (n, k, figs)
    assert "paper_observability.png" in figs and "paper_observability.svg" in figs
    report = (out / "report.md").read_text()
    assert report.count("**Fig. 1 (without the gate)") == 2
    assert report.count("**Fig. 2 (with the gate)") == 2
    assert "rejected by the gate" in report and "Observability (design 2.10), K = 1" in report
    assert "ObservabilityWarning" in report  # K = 1 fires the diagnostic
    assert "| landmark | no gate: conv. step |" in report


# ---------------------------------------------------------------- units
def test_specs_round_trip_and_ids():
    ds = DatasetSpec.make(TINY, seed=3, steps=7, n_steps=20, z_sigma=[0.1, 0.2])
    assert DatasetSpec.from_dict(json.loads(json.dumps(ds.to_dict()))) == ds
    spec = RunSpec("dead_reckoning", ds, seed=3, config={"min_sightings": 4}, label="DR")
    back = RunSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and back.run_id == spec.run_id
    other = dataclasses.replace(spec, config=(("min_sightings", 5),))
    assert other.run_id != spec.run_id
    assert dataclasses.replace(spec, seed=4).run_id != spec.run_id
    assert re.fullmatch(r"[A-Za-z0-9_.=-]+", spec.run_id)
    built = ds.build()
    assert built.n_steps == 7  # generated 20, cut to 7
    with pytest.raises(ValueError, match="family"):
        DatasetSpec.make("scaling", size=10)


def test_resolve_method_and_build_config():
    assert resolve_method("dead_reckoning") is DeadReckoning
    assert resolve_method(FAILING).__name__ == "FailingMapper"
    with pytest.raises(KeyError, match="known"):
        resolve_method("no_such_method")
    with pytest.raises(TypeError, match="not a Mapper"):
        resolve_method("tests.harness_fixtures:tiny_dataset")
    cfg = build_config(DeadReckoning, {"min_sightings": 5})
    assert cfg == DeadReckoningConfig(min_sightings=5)
    with pytest.raises(ValueError, match="unknown DeadReckoningConfig fields"):
        build_config(DeadReckoning, {"nope": 1})

    class Annotated(DeadReckoning):  # config type found from the annotation only
        config_class = None

        def __init__(self, info, config: Cfg | None = None, *, rng=None):
            Mapper.__init__(self, info, config, rng=rng)

    got = build_config(Annotated, {"inner": {"a": 7}, "b": 2.5})
    assert got == Cfg(inner=Inner(7), b=2.5)


def test_run_method_on_noise_free_data():
    """Dead reckoning on noise-free data: zero errors, everything converges at the first
    checkpoint after a landmark's first sighting."""
    ds = tiny_dataset(np.random.default_rng(0), n_steps=20, noise_free=True)
    r = run_method("dead_reckoning", ds, record_every=5)
    m = r.metrics
    assert m["lm_rmse"] < 1e-9 and m["ate_rmse"] < 1e-9 and m["heading_rmse"] < 1e-12
    assert m["conv_frac"] == 1.0 and m["conv_step_median"] == 5
    np.testing.assert_array_equal(r.arrays["checkpoints"], [5, 10, 15, 20])
    assert len(r.arrays["step_ns"]) == 20 and (r.arrays["step_ns"] > 0).all()
    assert m["n_estimated"] == len(ds.landmark_ids)  # anchors unknown a priori: estimated
    assert m["anchor_rmse"] < 1e-9 and m["lm_n"] == len(ds.landmark_ids) - 1


def test_diagnostics_are_recorded_and_reported(tmp_path):
    spec = RunSpec("tests.failing_mapper:WarningMapper", DatasetSpec.make(TINY, n_steps=5))
    res = run_sweep([spec], tmp_path, jobs=0, quiet=True)[0]
    assert res.status == "ok"
    assert res.info["diagnostics"] == ["UserWarning: test diagnostic: only one anchor"]
    from compare.report import write_report

    text = write_report(tmp_path, [res], figures=False).read_text()
    assert "test diagnostic: only one anchor" in text


def test_smoother_checkpoint_after_finish():
    """The last checkpoint holds the estimates after finish() (batch optimises only there)."""
    pytest.importorskip("gtsam")
    ds = tiny_dataset(np.random.default_rng(2), n_steps=12)
    r = run_method("batch", ds, record_every=4)
    last = r.arrays["ckpt_lm_error"][-1]
    ids = r.arrays["curve_ids"]
    sel = np.isin(ids, r.arrays["final_error_ids"])
    np.testing.assert_allclose(last[sel], r.arrays["final_error"])
    assert r.metrics["smoothed"] is True


def test_to_tum_hand_values():
    line = to_tum(np.array([[1.0, 2.0, np.pi / 2]]), np.array([0.5])).split()
    assert [float(v) for v in line] == pytest.approx(
        [0.5, 1, 2, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


# ---------------------------------------------------------------- slow: other executors
@pytest.mark.slow
def test_dask_local_cluster_gives_same_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    specs = [RunSpec("dead_reckoning", DatasetSpec.make(TINY, seed=s, n_steps=15), seed=s)
             for s in (0, 1)] + [RunSpec(FAILING, DatasetSpec.make(TINY, seed=0, n_steps=15))]
    with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        results = run_sweep(specs, tmp_path, scheduler=cluster.scheduler_address, quiet=True)
    assert [r.status for r in results] == ["ok", "ok", "failed"]
    assert "deliberate failure" in results[2].error
    for r in results[:2]:
        local = RunResult.from_dict(execute(r.spec))
        assert r.metrics["lm_rmse"] == local.metrics["lm_rmse"]
        np.testing.assert_array_equal(r.arrays["trajectory"], local.arrays["trajectory"])
        assert r.info["pid"] != local.info["pid"]
    assert len(list((tmp_path / "runs").glob("*.json"))) == 3


@pytest.mark.slow
def test_worker_death_is_isolated(tmp_path):
    """A worker killed mid-run (os._exit) is recorded as failed; the run that shared the
    broken pool is retried alone and completes."""
    ds = DatasetSpec.make(TINY, seed=0, n_steps=15)
    specs = [RunSpec("tests.failing_mapper:CrashingMapper", ds), RunSpec("dead_reckoning", ds)]
    results = run_sweep(specs, tmp_path, jobs=2, quiet=True)
    assert results[0].status == "failed" and "worker process died" in results[0].error
    assert results[1].status == "ok"


@pytest.mark.slow
def test_main_quick(tmp_path, capsys):
    """The README main job in its quick form: both reports exist and the paths are printed."""
    rc = _cli(["main", "--quick", "--out", str(tmp_path), "--quiet", "--methods",
               "dead_reckoning", "ekf_slam"])
    assert rc == 0
    for part in ("compare", "scale"):
        assert (tmp_path / part / "report.md").is_file()
        assert (tmp_path / part / "runs.csv").is_file()
    printed = capsys.readouterr().out
    assert str(tmp_path / "compare" / "report.md") in printed
