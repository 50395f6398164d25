"""The comparison harness end to end: CLI runs, files, resume, failures, Dask, budget.

Spawned worker processes are slow to start, so the end-to-end sweep runs once
per module (a fixture) on a tiny dataset and several tests inspect its output.
"""

from __future__ import annotations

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
from compare.core.evaluate import is_timing_key
from compare.core.methods import build_config, resolve_method
from compare.core.record import (
    RecordSchemaError,
    load_record,
    record_from_bytes,
    record_to_bytes,
    save_record,
)
from compare.core.specs import DatasetSpec, RunSpec
from compare.data.io import to_tum
from compare.data.scenarios import build_dataset
from compare.report.report import write_report
from compare.run.runner import execute, run_method
from compare.run.sweep import (
    SweepInterrupted,
    SweepWriteError,
    load_results,
    project_time,
    run_sweep,
)
from hybrid.contract import Mapper
from tests.harness_fixtures import tiny_dataset

TINY = "tests.harness_fixtures:tiny_dataset"
FAILING = "tests.failing_mapper:FailingMapper"


@dataclasses.dataclass(frozen=True)
class Inner:
    a: int = 1


@dataclasses.dataclass(frozen=True)
class Cfg:
    inner: Inner = Inner()
    b: float = 0.0


def _compare_specs(methods, seeds, **params) -> list[RunSpec]:
    return [RunSpec(m, DatasetSpec.make(TINY, seed=s, **params), seed=s)
            for s in seeds for m in methods]


@pytest.fixture(scope="module")
def compare_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    specs = _compare_specs(["dead_reckoning", FAILING], [0, 1], n_steps=25, n_landmarks=5)
    results = run_sweep(specs, out, jobs=2, quiet=True,
                        sweep_config={"command": "splam compare (test)"})
    write_report(out, results, {"command": "splam compare (test)"})
    return out


def _runs_json(out: Path) -> dict:
    return {r["run_id"]: r for r in json.loads((out / "results.json").read_text())["runs"]}


# ---------------------------------------------------------------- end to end: compare
def test_compare_writes_every_promised_file(compare_out):
    out = compare_out
    for name in ("report.md", "results.json", "runs.csv"):
        assert (out / name).is_file(), name
    runs = sorted((out / "runs").glob("*.npz"))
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
    assert res["seeds"] == [0, 1]
    assert res["counts"] == {"ok": 2, "failed": 2, "skipped": 0, "timeout": 0}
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
        assert r.diagnostics.failed_step == 3


def test_convergence_bookkeeping_matches_metrics(compare_out):
    """The harness's O(L) convergence tracking equals compare.core.metrics.convergence_step
    applied to the stored per-landmark curves."""
    from compare.core.metrics import convergence_step

    for r in load_results(compare_out).values():
        if r.status != "ok":
            continue
        c = r.checkpoints
        ref = convergence_step(c.steps, c.error, c.error_threshold)
        np.testing.assert_array_equal(c.conv_step, ref)
        assert c.steps[-1] == r.metrics["n_steps"] and c.resolution == 1
        np.testing.assert_array_equal(c.steps, np.arange(26))  # every step: exact


def test_same_seed_same_results(compare_out):
    """A run repeated in this process gives the spawned worker's numbers exactly (timings
    and memory aside); another seed gives other data and other numbers."""
    spawned = [r for r in load_results(compare_out).values()
               if r.spec.display == "dead_reckoning"]
    for r in spawned:
        again = record_from_bytes(execute(r.spec))
        keys = [k for k in r.metrics if not is_timing_key(k)]

        def same(a, b):
            return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))

        differ = [k for k in keys if not same(r.metrics[k], again.metrics[k])]
        assert len(keys) > 20 and not differ, differ
        np.testing.assert_array_equal(r.trajectory.final, again.trajectory.final)
        np.testing.assert_array_equal(r.final.mean, again.final.mean)
    a, b = sorted(spawned, key=lambda r: r.spec.seed)
    assert a.metrics["lm_rmse"] != b.metrics["lm_rmse"]


def test_tum_trajectory_files(compare_out):
    r = next(r for r in load_results(compare_out).values() if r.status == "ok")
    rows = np.loadtxt(compare_out / "trajectories" / f"{r.run_id}.tum")
    traj = r.trajectory.final
    assert rows.shape == (len(traj), 8)
    np.testing.assert_allclose(rows[:, 0], r.dataset.times, atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:3], traj[:, :2], rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(rows[:, 3:6], 0.0)
    np.testing.assert_allclose(np.hypot(rows[:, 6], rows[:, 7]), 1.0, atol=1e-8)
    yaw = 2 * np.arctan2(rows[:, 6], rows[:, 7])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - traj[:, 2]))), 0.0, atol=1e-7)


def test_resume_runs_only_what_is_missing(compare_out, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(compare_out, out)
    runs = sorted((out / "runs").glob("*.npz"))
    victim = next(p for p in runs if p.name.startswith("dead_reckoning"))
    before = {p.name: p.read_bytes() for p in runs if p != victim}
    specs = [load_record(p).spec for p in runs]
    victim.unlink()  # as if the sweep had been interrupted before this run finished
    seen = []
    results = run_sweep(specs, out, jobs=1, resume=True, quiet=True,
                        on_result=lambda r: seen.append(r.run_id))
    assert seen == [victim.stem]
    assert victim.is_file()
    for name, data in before.items():
        assert (out / "runs" / name).read_bytes() == data  # untouched
    assert len(results) == 4 and {r.status for r in results} == {"ok", "failed"}
    with open(out / "runs.csv") as f:
        assert len(list(csv.DictReader(f))) == 4
    # retry_failed re-runs the recorded failures (and only those)
    seen.clear()
    run_sweep(specs, out, jobs=0, resume=True, retry_failed=True, quiet=True,
              on_result=lambda r: seen.append(r.spec.display))
    assert seen == ["FailingMapper", "FailingMapper"]


def test_resume_refuses_old_result_folders(tmp_path):
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "x.json").write_text("{}")
    with pytest.raises(RecordSchemaError, match="older splam"):
        run_sweep(_compare_specs(["dead_reckoning"], [0], n_steps=5), tmp_path, jobs=0,
                  resume=True, quiet=True)


# ---------------------------------------------------------------- end to end: scale
def _fake_family(sizes, n_steps=10, method="dead_reckoning", **kw):
    return [RunSpec(method, DatasetSpec.make(TINY, seed=0, family="fake", size=s,
                                             n_steps=n_steps), **kw) for s in sizes]


def test_scale_slopes_and_files(tmp_path):
    out = tmp_path / "scale"
    results = run_sweep(_fake_family([4, 8], n_steps=30), out, jobs=0, quiet=True)
    write_report(out, results, {"command": "test"})
    res = json.loads((out / "results.json").read_text())
    fit = res["scaling"]["fake"]["dead_reckoning"]
    assert fit["sizes"] == [4, 8] and math.isfinite(fit["slope_step_median_full_us"])
    assert math.isfinite(fit["slope_step_median_full_us_vs_map"])
    for stem in ("scaling__fake", "accuracy_vs_cost__fake"):
        for ext in ("png", "svg"):
            assert (out / "figures" / f"{stem}.{ext}").is_file()
    with open(out / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(int(r["size"]) for r in rows) == [4, 8]
    assert all(r["family"] == "fake" and r["status"] == "ok" for r in rows)
    # the map really grows: landmarks in the map at the end are counted, not assumed (the
    # one anchor of the tiny dataset is not a map component)
    assert [float(r["n_in_map_final"]) for r in sorted(rows, key=lambda r: int(r["size"]))] \
        == [3.0, 7.0]
    report = (out / "report.md").read_text()
    assert "Scaling: family `fake`" in report and "vs map size" in report
    # the memory the scaling figure plots (above the worker's baseline) is in the table too
    assert "| mapper peak RSS above baseline (MB) |" in report


def test_budget_stops_a_run_and_skips_larger_sizes(tmp_path):
    """A run past its budget is stopped and recorded as a timeout with its partial timings;
    larger sizes of the same method are then skipped with the reason."""
    specs = _fake_family([4, 8], n_steps=40, method="tests.test_timing:BurningMapper")
    ran = []
    results = run_sweep(specs, tmp_path, jobs=0, budget=0.5, quiet=True,
                        on_result=lambda r: ran.append((r.spec.dataset.size, r.status)))
    assert ran == [(4, "timeout"), (8, "skipped")]
    t = results[0]
    assert 0 < t.diagnostics.steps_done < 40 and len(t.timings.step_ns) == t.diagnostics.steps_done
    assert "timeout: stopped after step" in t.reason and "budget 0.5 s" in t.reason
    assert t.metrics["step_median_us"] > 0
    assert "size 4 of this method already exceeded the budget" in results[1].reason
    with open(tmp_path / "runs.csv") as f:
        rows = {r["size"]: r for r in csv.DictReader(f)}
    assert rows["4"]["status"] == "timeout" and rows["8"]["status"] == "skipped"


def test_budget_projection_needs_two_measured_sizes(tmp_path):
    """No size is skipped on an assumed slope; from two measured sizes the projection is
    stated with the sizes and the slope it came from."""
    specs = _fake_family([4, 8, 16, 1_000_000])
    ran = []
    results = run_sweep(specs[:2], tmp_path / "a", jobs=0, budget=1e3, quiet=True,
                        on_result=lambda r: ran.append(r.status))
    assert ran == ["ok", "ok"]  # one measured size never skips the next
    # give the measured sizes a steep growth so the projection exceeds the budget
    for r, wall in zip(results, (1.0, 100.0), strict=True):
        r.metrics["budgeted_s"] = wall
        save_record(tmp_path / "a" / "runs" / f"{r.run_id}.npz", r)
    out = run_sweep(specs, tmp_path / "a", jobs=0, budget=1e3, quiet=True, resume=True)
    assert [r.status for r in out] == ["ok", "ok", "skipped", "skipped"]
    assert "projected from sizes 4, 8" in out[2].reason and "slope 6.64" in out[2].reason


def test_project_time_hand_values():
    # one size: no projection (no assumed slope)
    p, s, used = project_time([100], [2.0], 1000)
    assert math.isnan(p) and math.isnan(s) and used == []
    # two sizes: local slope, medians over seeds
    p, s, used = project_time([100, 100, 200, 200], [1.0, 3.0, 7.0, 9.0], 400)
    assert s == pytest.approx(np.log(8 / 2) / np.log(2)) and p == pytest.approx(32.0)
    assert used == [100.0, 200.0]
    # a faster larger size never gives a negative slope
    assert project_time([10, 20], [2.0, 1.0], 40)[1] == 0.0
    assert np.isnan(project_time([], [], 10)[0])


# ---------------------------------------------------------------- end to end: paper
@pytest.mark.slow
def test_paper_figures_and_summary(tmp_path):
    """The paper sections on a short run: Figs. 1 and 2 for K = 1 and K = 3, the
    per-landmark summary table and the observability diagnostic."""
    from compare.experiments.comparison import PAPER_LABELS, paper_sections

    out = tmp_path / "paper"
    specs = []
    for k in (1, 3):
        ds = DatasetSpec.make("paper", seed=0, n_anchors=k, n_steps=40)
        specs += [RunSpec("hybrid", ds, label=PAPER_LABELS[g],
                          config={"estimator": {"gate": g}}) for g in (False, True)]
    results = run_sweep(specs, out, jobs=0, quiet=True)
    assert [r.status for r in results] == ["ok"] * 4, [r.error for r in results]
    write_report(out, results, {}, preamble=paper_sections(out, results),
                 figure_kinds=("error_vs_time", "step_times"))
    figs = {p.name for p in (out / "figures").iterdir()}
    for n in (1, 2):
        for k in (1, 3):
            assert any(f.startswith(f"paper_fig{n}__paper-n_anchors={k}") and f.endswith(".png")
                       for f in figs), (n, k, figs)
    assert "paper_observability.png" in figs and "paper_observability.svg" in figs
    report = (out / "report.md").read_text()
    assert report.count("**Fig. 1 (without the gate)") == 2
    assert report.count("**Fig. 2 (with the gate)") == 2
    assert "rejected by the gate" in report and "Observability, K = 1" in report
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
    built = build_dataset(ds.source, ds.seed, ds.param_dict, ds.steps)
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
    cfg = build_config(DeadReckoning, {"range_only_init": "none"})
    assert cfg == DeadReckoningConfig(range_only_init="none")
    with pytest.raises(ValueError, match="unknown DeadReckoningConfig fields"):
        build_config(DeadReckoning, {"nope": 1})

    class Annotated(DeadReckoning):  # an annotation alone declares no config type
        config_class = None

        def __init__(self, info, config: Cfg | None = None, *, rng=None):
            Mapper.__init__(self, info, config, rng=rng)

    with pytest.raises(TypeError, match="declares no config dataclass"):
        build_config(Annotated, {"inner": {"a": 7}, "b": 2.5})

    class Declared(Annotated):
        config_class = Cfg

    got = build_config(Declared, {"inner": {"a": 7}, "b": 2.5})
    assert got == Cfg(inner=Inner(7), b=2.5)


def test_run_method_on_noise_free_data():
    """Dead reckoning on noise-free data: zero errors, everything converges at the first
    checkpoint after a landmark's first sighting."""
    ds = tiny_dataset(np.random.default_rng(0), n_steps=20, noise_free=True)
    r = run_method("dead_reckoning", ds, record_every=5)
    m = r.metrics
    assert m["lm_rmse"] < 1e-9 and m["ate_rmse"] < 1e-9 and m["heading_rmse"] < 1e-12
    assert m["conv_frac"] == 1.0 and m["conv_step_median"] == 5 and m["conv_resolution"] == 5
    np.testing.assert_array_equal(r.checkpoints.steps, [0, 5, 10, 15, 20])
    assert len(r.timings.step_ns) == 20 and (r.timings.step_ns > 0).all()
    # the map holds every landmark but the anchors (unknown a priori: in anchors())
    assert m["n_estimated"] == len(ds.landmark_ids) - len(ds.anchor_ids)
    assert m["anchor_rmse"] < 1e-9 and m["lm_n"] == len(ds.landmark_ids) - 1


def test_diagnostics_are_recorded_and_reported(tmp_path):
    spec = RunSpec("tests.failing_mapper:WarningMapper", DatasetSpec.make(TINY, n_steps=5))
    res = run_sweep([spec], tmp_path, jobs=0, quiet=True)[0]
    assert res.status == "ok"
    assert res.diagnostics.warnings == ["UserWarning: test diagnostic: only one anchor"]
    text = write_report(tmp_path, [res], figures=False).read_text()
    assert "test diagnostic: only one anchor" in text


def test_smoother_checkpoint_after_finish():
    """The last checkpoint holds iSAM2's estimates after finish(); the batch smoother's
    per-step values are initial values, so its per-step metrics are not applicable and its
    trajectory is the optimum."""
    pytest.importorskip("gtsam")
    from compare.core import metrics as M

    ds = tiny_dataset(np.random.default_rng(2), n_steps=12)
    r = run_method("isam2", ds, record_every=4)
    c = r.checkpoints
    i, j = M.match_ids(r.final.ids, c.ids)
    err = M.landmark_errors(r.final.mean[i], ds.true_landmarks[np.searchsorted(
        ds.landmark_ids, c.ids[j])])
    np.testing.assert_allclose(c.error[-1][j], err)
    b = run_method("batch", ds, record_every=4)
    assert not b.trajectory.online_valid and b.trajectory.smoothed is not None
    assert math.isnan(b.metrics.get("pose_nees_mean", math.nan))
    assert "online_ate_rmse" not in b.metrics
    np.testing.assert_array_equal(b.checkpoints.steps, [12])  # only the optimum
    assert b.metrics["ate_rmse"] == pytest.approx(r.metrics["ate_rmse"], abs=1e-6)


def test_checkpoints_query_means_only():
    """During the run the harness asks for means (landmark_means, pose_mean); landmarks()
    with covariances is called once, at the end."""
    ds = tiny_dataset(np.random.default_rng(0), n_steps=30)
    r = run_method("tests.failing_mapper:CountingMapper", ds, record_every=10)
    st = r.stats
    assert st["calls_landmarks"] == 1
    assert st["calls_landmark_means"] == 4  # steps 0, 10, 20, 30
    assert st["calls_pose"] == 4 and st["calls_pose_mean"] >= 30 - 3
    t = r.timings
    assert t.query_s > 0 and t.final_query_s >= 0 and t.wall_s >= t.method_s
    np.testing.assert_array_equal(r.trajectory.cov_steps, [0, 10, 20, 30])


def test_isam2_joint_marginals_equal_per_key_marginals():
    """The chunked joint-marginal pass gives each landmark's own marginal covariance."""
    pytest.importorskip("gtsam")
    from baselines import gtsam_smoothers as G

    ds = tiny_dataset(np.random.default_rng(4), n_steps=30, n_landmarks=9)
    m = G.ISAM2Mapper(ds.info)
    for s in ds.steps():
        m.step(s)
    est = m.landmarks()
    ref = np.stack([np.asarray(m.isam.marginalCovariance(G.landmark_key(int(i))))
                    for i in est.ids])
    np.testing.assert_allclose(est.cov, ref, rtol=1e-9, atol=1e-12)
    old = G.MARGINAL_CHUNK
    try:
        G.MARGINAL_CHUNK = 2  # several chunks, one of a single key
        m._lm_cache = None
        np.testing.assert_allclose(m.landmarks().cov, ref, rtol=1e-9, atol=1e-12)
    finally:
        G.MARGINAL_CHUNK = old


def test_to_tum_hand_values():
    line = to_tum(np.array([[1.0, 2.0, np.pi / 2]]), np.array([0.5])).split()
    assert [float(v) for v in line] == pytest.approx(
        [0.5, 1, 2, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


# ---------------------------------------------------------------- records and files
def test_record_round_trip_is_lossless(tmp_path):
    r = run_method("hybrid", tiny_dataset(np.random.default_rng(1), n_steps=15))
    r.metrics["nan_metric"] = float("nan")
    back = load_record(save_record(tmp_path / "r.npz", r))
    assert back.spec == r.spec and back.status == r.status and back.run_id == r.run_id
    assert math.isnan(back.metrics.pop("nan_metric"))
    r.metrics.pop("nan_metric")
    assert back.metrics == r.metrics
    assert back.timings.step_ns.dtype == np.int64
    np.testing.assert_array_equal(back.timings.step_ns, r.timings.step_ns)
    assert back.final.ids.dtype == np.int64 and back.final.cells is not None
    np.testing.assert_array_equal(back.final.cells.probs, r.final.cells.probs)
    assert back.final.cells.grid == r.final.cells.grid
    np.testing.assert_array_equal(back.checkpoints.error, r.checkpoints.error)  # NaNs kept
    assert back.dataset.grid == r.dataset.grid and back.diagnostics == r.diagnostics
    import io

    buf = io.BytesIO()
    np.savez(buf, record_json=np.frombuffer(b'{"schema_version": 1}', dtype=np.uint8))
    with pytest.raises(RecordSchemaError, match="x.npz: run-record schema 1"):
        record_from_bytes(buf.getvalue(), where="x.npz")
    with pytest.raises(RecordSchemaError, match="not a readable run record"):
        record_from_bytes(record_to_bytes(r)[:100], where="x.npz")


def test_files_follow_the_umask(compare_out, tmp_path):
    import os
    import stat

    old = os.umask(0o022)
    try:
        out = tmp_path / "perm"
        run_sweep(_compare_specs(["dead_reckoning"], [0], n_steps=5), out, jobs=0, quiet=True)
        from compare.data.io import save_dataset

        save_dataset(tiny_dataset(np.random.default_rng(0), n_steps=3), tmp_path / "d.npz")
    finally:
        os.umask(old)
    files = [*(out / "runs").glob("*.npz"), out / "results.json", out / "runs.csv",
             tmp_path / "d.npz"]
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o644, f


def test_unwritable_folder_names_the_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "runs").write_text("a file where the runs folder should be")
    with pytest.raises(SweepWriteError, match=r"cannot create the results folder .*out"):
        run_sweep(_compare_specs(["dead_reckoning"], [0], n_steps=5), out, jobs=0,
                  quiet=True)


def test_write_error_after_some_runs_lists_what_is_saved(tmp_path, monkeypatch):
    from compare.run import sweep

    calls = []
    real = sweep.save_record

    def flaky(path, rec):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, f"cannot write {path}: No space left on device")
        return real(path, rec)

    monkeypatch.setattr(sweep, "save_record", flaky)
    specs = _compare_specs(["dead_reckoning"], [0, 1], n_steps=5)
    with pytest.raises(SweepWriteError) as ei:
        run_sweep(specs, tmp_path, jobs=0, quiet=True)
    msg = str(ei.value)
    assert "No space left" in msg and str(calls[1]) in msg
    assert "1 run(s) already saved" in msg and specs[0].run_id in msg


def test_interrupt_saves_finished_runs(tmp_path):
    specs = _compare_specs(["dead_reckoning"], [0, 1, 2], n_steps=5)

    def stop(rec):
        raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as ei:
        run_sweep(specs, tmp_path, jobs=1, quiet=True, on_result=stop)
    assert [r.run_id for r in ei.value.results] == [specs[0].run_id]
    assert (tmp_path / "runs" / f"{specs[0].run_id}.npz").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["counts"]["ok"] == 1


# ---------------------------------------------------------------- references
def _no_truth(rng, **kw):
    ds = tiny_dataset(rng, **kw)
    return dataclasses.replace(ds, true_poses=None, true_landmarks=None)


NO_TRUTH = "tests.test_harness:_no_truth"


def test_reference_is_used_only_when_converged(tmp_path):
    """On data without ground truth the converged batch run is the reference; one that hit
    its iteration limit is never used, and the report says so in its first lines."""
    ds = DatasetSpec.make(NO_TRUTH, seed=0, n_steps=20)
    good = [RunSpec("isam2", ds), RunSpec("batch", ds, config={"init": "isam2"})]
    results = run_sweep(good, tmp_path / "good", jobs=0, quiet=True)
    text = write_report(tmp_path / "good", results, figures=False).read_text()
    head = "\n".join(text.splitlines()[:6])
    assert "Reference: `batch` (batch Levenberg-Marquardt from isam2, converged" in head
    isam = results[0]
    assert isam.metrics["ref_lm_rmse"] < 1e-3 and isam.metrics["ref_ate_rmse_se2"] < 1e-3
    bad = [RunSpec("isam2", ds), RunSpec("batch", ds, config={"max_iterations": 1,
                                                              "init": "dead_reckoning"})]
    results = run_sweep(bad, tmp_path / "bad", jobs=0, quiet=True)
    assert results[1].stats["lm_converged"] == 0.0
    text = write_report(tmp_path / "bad", results, figures=False).read_text()
    head = "\n".join(text.splitlines()[:6])
    assert "No reference" in head and "did not converge" in head
    assert not any(k.startswith("ref_") for r in results for k in r.metrics)
    assert "lm RMSE vs reference (m)" in text  # the column is there, empty
    none = run_sweep([RunSpec("isam2", ds)], tmp_path / "none", jobs=0, quiet=True)
    text = write_report(tmp_path / "none", none, figures=False).read_text()
    assert "no `batch` run on this dataset" in text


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
        local = record_from_bytes(execute(r.spec))
        assert r.metrics["lm_rmse"] == local.metrics["lm_rmse"]
        np.testing.assert_array_equal(r.trajectory.final, local.trajectory.final)
        assert r.environment["pid"] != local.environment["pid"]
    assert len(list((tmp_path / "runs").glob("*.npz"))) == 3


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
def test_kill_9_leaves_no_orphaned_worker(tmp_path):
    """The sweep's process killed with SIGKILL: its worker notices and exits."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pidfile = tmp_path / "worker.pid"
    code = ("from compare.core.specs import RunSpec, DatasetSpec\n"
            "from compare.run.sweep import run_sweep\n"
            f"s = RunSpec('tests.failing_mapper:SlowMapper', DatasetSpec.make({TINY!r}, "
            "n_steps=2000))\n"
            f"run_sweep([s], {str(tmp_path / 'out')!r}, jobs=1, quiet=True)\n")
    env = dict(os.environ, SPLAM_TEST_PIDFILE=str(pidfile), SPLAM_TEST_SLEEP="0.05",
               PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    try:
        for _ in range(300):
            if pidfile.exists() and pidfile.read_text():
                break
            time.sleep(0.1)
        worker = int(pidfile.read_text())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        for _ in range(100):
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the worker outlived its killed parent by 10 s")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_progress_names_the_run_and_counts_its_steps(tmp_path, capsys, monkeypatch):
    """On a terminal the sweep's bar names each running run and shows the steps done inside
    it (read from the worker's progress file, written once a second: the run lasts about
    3 s)."""
    from compare.run import sweep

    monkeypatch.setattr(sweep, "_is_terminal", lambda stream: True)
    monkeypatch.setenv("SPLAM_TEST_SLEEP", "0.02")
    spec = RunSpec("tests.failing_mapper:SlowMapper", DatasetSpec.make(TINY, n_steps=150))
    run_sweep([spec], tmp_path, jobs=1, quiet=False)
    err = capsys.readouterr().err
    assert "SlowMapper on tiny" in err or "SlowMapper on tests" in err, err[-500:]
    assert re.search(r"step \d+/150", err), err[-500:]
    assert "\r" in err  # the bar redraws itself


def test_progress_on_a_non_terminal_is_one_line_per_run(tmp_path, capsys):
    """stderr is not a terminal (captured here, a log file in a batch job): no bar and no
    carriage returns, one line per finished run naming it and its status."""
    specs = _compare_specs(["dead_reckoning", FAILING], [0, 1], n_steps=6)
    run_sweep(specs, tmp_path, jobs=0, quiet=False)
    err = capsys.readouterr().err
    assert "\r" not in err, err[:300]
    lines = err.splitlines()
    assert len(lines) == len(specs), err
    assert lines[0].startswith("[1/4] ok: dead_reckoning on ") and " seed 0 in " in lines[0]
    assert lines[1].startswith("[2/4] failed: FailingMapper on ")
    assert "deliberate failure at step 3" in lines[1]


def test_progress_on_a_non_terminal_has_a_heartbeat_for_long_runs(tmp_path, capsys,
                                                                   monkeypatch):
    """While a long run is in flight a line at most every HEARTBEAT_S seconds (0.5 s here, 30 s
    by default) names it and its step."""
    from compare.run import sweep

    monkeypatch.setattr(sweep, "HEARTBEAT_S", 0.5)
    monkeypatch.setenv("SPLAM_TEST_SLEEP", "0.02")
    spec = RunSpec("tests.failing_mapper:SlowMapper", DatasetSpec.make(TINY, n_steps=150))
    run_sweep([spec], tmp_path, jobs=1, quiet=False)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    beats = [ln for ln in lines if ln.startswith("[0/1] running (")]
    assert beats and all("SlowMapper on tests" in ln for ln in beats), err
    assert any(re.search(r"step \d+/150", ln) for ln in beats), err
    assert lines[-1].startswith("[1/1] ok: SlowMapper") and len(lines) == len(beats) + 1
    # at most one line per 0.5 s (the run lasts about 3 s plus the worker's start)
    wall = float(re.search(r" in ([\d.]+) s", lines[-1]).group(1))
    assert len(beats) <= wall / 0.5 + 4, err


@pytest.mark.parametrize("method", ["hybrid", "discrete_bayes", "ekf_slam", "fastslam", "isam2",
                                    "batch", "dead_reckoning"])
def test_mean_queries_agree_with_the_full_queries(method):
    """pose_mean / landmark_means (the per-step and checkpoint queries) give exactly the
    means of pose() / landmarks(), before and after finish()."""
    ds = tiny_dataset(np.random.default_rng(3), n_steps=20)
    m = resolve_method(method)(ds.info, rng=np.random.default_rng(0))
    for s in ds.steps():
        m.step(s)
    for _ in range(2):
        full, means = m.landmarks(), m.landmark_means()
        np.testing.assert_array_equal(full.ids, means.ids)
        np.testing.assert_allclose(means.mean, full.mean, rtol=0, atol=1e-12)
        assert means.cov is None
        np.testing.assert_allclose(m.pose_mean(), m.pose().mean, rtol=0, atol=1e-12)
        m.finish()


@pytest.mark.parametrize("method", ["hybrid", "discrete_bayes", "ekf_slam", "isam2",
                                    "fastslam", "dead_reckoning"])
def test_anchor_errors_for_every_method_that_estimates_anchors(method):
    """Anchors estimated jointly (no a-priori positions): every method reports them and the
    run gets an anchor RMSE; with a-priori anchors there is no anchor error to report."""
    ds = tiny_dataset(np.random.default_rng(5), n_steps=25, n_anchors=2)
    assert ds.anchor_positions is None
    r = run_method(method, ds)
    assert r.anchors is not None and set(r.anchors.ids) <= set(ds.anchor_ids)
    assert r.metrics["anchor_n"] == 2 and r.metrics["anchor_rmse"] < 0.5
    known = dataclasses.replace(ds, anchor_positions=ds.true_landmarks[
        np.searchsorted(ds.landmark_ids, ds.anchor_ids)])
    assert "anchor_rmse" not in run_method(method, known).metrics


def test_record_holds_the_configuration_the_method_ran_with():
    """The comparison defaults are applied and recorded: batch starts from iSAM2."""
    ds = tiny_dataset(np.random.default_rng(0), n_steps=8)
    r = run_method("batch", ds)
    assert r.config["init"] == "isam2" and r.config["max_iterations"] == 100
    assert run_method("batch", ds, config={"init": "dead_reckoning"}).config["init"] == \
        "dead_reckoning"
    assert run_method("ekf_slam", ds).config["use_anchor_positions"] is True


def test_nothing_is_called_truth_on_data_without_it(tmp_path):
    ds = DatasetSpec.make(NO_TRUTH, seed=0, n_steps=15)
    results = run_sweep([RunSpec("isam2", ds), RunSpec("batch", ds)], tmp_path, jobs=0,
                        quiet=True)
    text = write_report(tmp_path, results, figures=True).read_text()
    body = text.replace("without ground truth", "").replace("No ground truth", "") \
        .replace("no ground truth", "")
    assert not re.search(r"\btruth\b|\btrue\b", body, flags=re.I), \
        [ln for ln in body.splitlines() if re.search(r"truth|true", ln, flags=re.I)]


def test_full_map_window():
    from compare.core.evaluate import full_map_window

    grow = np.r_[np.arange(1, 81), np.full(20, 80)]  # full after step 80 of 100
    assert full_map_window(grow, 100) == 80
    assert full_map_window(np.arange(1, 101), 100) == 75  # never full: the last quarter
    assert full_map_window(np.r_[np.arange(1, 98), [97] * 3], 100) == 75  # too short a window
    assert full_map_window(None, 40) == 30


def test_no_slope_against_a_nearly_constant_abscissa():
    from compare.core.evaluate import _slope_if_spread

    y = np.array([1.0, 2.0, 4.0])
    assert math.isnan(_slope_if_spread(np.array([10.4, 10.8, 11.1]), y))
    assert _slope_if_spread(np.array([1.0, 2.0, 4.0]), y) == pytest.approx(1.0)
