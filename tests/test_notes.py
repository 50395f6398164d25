"""The report's computed explanations (compare.core.notes, compare.report.notes): the
discretisation floor of cell-based methods, reference-by-construction, the Warnings
section; timed-out runs labelled partial (runs.csv, the report, the map-full median);
provenance (package version, git commit, numba and gtsam versions)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import shutil
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from compare.cli.harness import print_summary
from compare.core import evaluate as E
from compare.core import notes as N
from compare.core.record import STATUS_TIMEOUT
from compare.core.specs import DatasetSpec, RunSpec
from compare.report.notes import IDENTICAL_DATA_NOTE, warning_lines
from compare.report.report import write_report
from compare.run import machine
from compare.run.results import LEAD_COLUMNS, flat_row
from compare.run.sweep import run_sweep

TINY = "tests.harness_fixtures:tiny_dataset"
METHODS = ("dead_reckoning", "hybrid", "discrete_bayes", "isam2", "batch")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("notes")
    specs = [RunSpec(m, DatasetSpec.make(TINY, seed=0, n_steps=25, n_landmarks=5), seed=s)
             for s in (0, 1) for m in METHODS]
    results = run_sweep(specs, out, jobs=0, quiet=True)
    assert all(r.ok for r in results), [(r.spec.method, r.error) for r in results]
    write_report(out, results, {"command": "test"}, figures=False)
    return out, results, (out / "report.md").read_text()


def _section(text: str, head: str) -> str:
    return text.split(head, 1)[1].split("\n## ", 1)[0]


# ----------------------------------------------------------------------------- the floor
def test_cell_floor_rms_hand_values_and_monte_carlo():
    assert N.cell_floor_rms(1.0, 1.0) == pytest.approx(1 / math.sqrt(6))
    assert N.cell_floor_rms(0.5, 0.5) == pytest.approx(0.5 * 0.40824829)
    assert N.cell_floor_rms(2.0, 1.0) == pytest.approx(math.sqrt(5 / 12))
    rng = np.random.default_rng(0)
    p = rng.uniform([0, 0], [2.0, 1.0], size=(200_000, 2)) - [1.0, 0.5]
    assert np.sqrt(np.mean(np.sum(p * p, axis=1))) == pytest.approx(
        N.cell_floor_rms(2.0, 1.0), rel=5e-3)


def test_floor_of_cell_based_methods_from_their_cells(sweep):
    _, results, text = sweep
    floors = {f.method: f for fs in N.cell_floors(results).values() for f in fs}
    assert set(floors) == {"hybrid", "discrete_bayes"}  # the others are not cell-based
    for m, f in floors.items():
        runs = [r for r in results if r.spec.method == m]
        w, h = runs[0].final.cells.grid.cell_size
        assert (f.cell_w, f.cell_h, f.source) == (pytest.approx(w), pytest.approx(h),
                                                   N.SOURCE_CELLS)
        assert f.floor == pytest.approx(math.sqrt((w * w + h * h) / 12))
        assert f.key == "lm_rmse_aligned"  # the tiny dataset estimates its anchors jointly
        assert f.measured == pytest.approx(np.mean([r.metrics[f.key] for r in runs]))
        assert f.ratio == pytest.approx(f.measured / f.floor)
        # the true landmarks' own distance to their cells' centres
        ds = runs[0].dataset
        xy = ds.truth_xy[~np.isin(ds.truth_ids, ds.anchor_ids)]
        grid = runs[0].final.cells.grid
        d = xy - grid.centres(grid.cell_index(xy))
        assert f.truth_floor == pytest.approx(np.sqrt(np.mean(np.sum(d * d, axis=1))))
        para = text.split(f"**Discretisation floor, {m}.**", 1)[1].split("\n\n", 1)[0]
        assert f"= {f.floor:.3g} m" in para and f"Measured: {f.measured:.3g} m" in para
        assert f"{f.ratio:.3g}x the floor" in para
    assert "c/sqrt(6) = 0.408 c" in text


def test_run_cell_falls_back_to_the_stat_then_the_domain_grid(sweep):
    _, results, _ = sweep
    hyb = next(r for r in results if r.spec.method == "hybrid")
    no_cells = dataclasses.replace(hyb, final=dataclasses.replace(hyb.final, cells=None))
    assert N.run_cell(no_cells) == (hyb.stats["map_cell"], hyb.stats["map_cell"],
                                    N.SOURCE_STAT)
    bare = dataclasses.replace(no_cells, diagnostics=dataclasses.replace(
        hyb.diagnostics, stats={}))
    w, h = hyb.dataset.grid.cell_size
    assert N.run_cell(bare) == (w, h, N.SOURCE_DOMAIN)
    dr = next(r for r in results if r.spec.method == "dead_reckoning")
    assert N.run_cell(dr) is None
    f = N.CellFloor("d", "m", 1.0, 1.0, N.SOURCE_CELLS, 0.4, "lm_rmse", "c", 0.1)
    assert f.standing == "below"
    assert dataclasses.replace(f, measured=0.45).standing == "at"
    assert dataclasses.replace(f, measured=1.0).standing == "above"
    assert dataclasses.replace(f, measured=math.nan).standing == ""


# ----------------------------------------------------------------------------- by construction
def test_reference_by_construction_names_the_initialising_method(sweep):
    _, results, text = sweep
    refs = E.choose_references(results)
    built = N.by_construction(results, refs)
    assert {b.method for b in built} == {"isam2"}
    b = built[0]
    isam = [r for r in results if r.spec.method == "isam2"]
    assert b.reference == "batch" and b.with_truth
    assert b.ref_ate_rmse == pytest.approx(np.mean([r.metrics["ref_ate_rmse_se2"]
                                                    for r in isam]))
    assert "**By construction.** The reference `batch` is the batch optimisation started " \
           "from isam2's solution" in text
    assert f"poses {b.ref_ate_rmse:.3g} m" in text
    # no reference initialised from a method that ran: no note
    other = {k: dataclasses.replace(v, record=dataclasses.replace(
        v.record, config={**v.record.config, "init": "odometry"})) for k, v in refs.items()}
    assert N.by_construction(results, other) == []


# ----------------------------------------------------------------------------- identical data
def test_identical_data_is_said_where_the_spread_is_stated(sweep):
    _, _, text = sweep
    seeds_line = next(ln for ln in text.splitlines() if ln.startswith("Seeds: 0, 1"))
    assert IDENTICAL_DATA_NOTE in seeds_line


# ----------------------------------------------------------------------------- warnings
def test_warnings_section_lists_method_warnings_and_worse_than_dead_reckoning(sweep):
    _, results, text = sweep
    sec = _section(text, "## Warnings\n")
    assert text.index("## Warnings") < text.index("## tests.harness_fixtures")
    for r in results:
        for w in r.diagnostics.warnings:
            assert f"- {r.spec.display}: {w}" in sec
    ws = N.run_warnings(results)
    worse = {(w.method, w.seed) for w in ws if w.kind == "worse_than_dead_reckoning"}
    for r in results:
        if r.spec.method == "dead_reckoning":
            continue
        dr = next(d for d in results if d.spec.method == "dead_reckoning"
                  and d.spec.seed == r.spec.seed)
        assert ((r.spec.display, r.spec.seed) in worse) == \
            (r.metrics["lm_rmse_aligned"] > dr.metrics["lm_rmse_aligned"])
    assert not any(w.kind == "fewer_estimated" for w in ws)


def test_fewer_estimated_and_no_warnings():
    spec = RunSpec("hybrid", DatasetSpec.make(TINY, seed=0, n_steps=5, n_landmarks=3), seed=3)
    from compare.core.record import RunRecord

    r = RunRecord(spec=spec, metrics={"n_in_map_final": 1000.0, "n_estimated": 970.0})
    ws = N.run_warnings([r])
    assert [(w.kind, w.text) for w in ws] == [
        ("fewer_estimated", "in map (end) 1000 but estimated 970 (30 missing)")]
    lines = "\n".join(warning_lines(ws))
    assert "seed 3: in map (end) 1000 but estimated 970" in lines
    t = dataclasses.replace(r, status=STATUS_TIMEOUT)
    assert "(partial: the run timed out)" in "\n".join(warning_lines(N.run_warnings([t])))
    none = warning_lines([])
    assert none[0] == "## Warnings" and none[2].startswith("None")


def test_scale_report_has_warnings_and_the_floor_per_size(tmp_path):
    specs = [RunSpec(m, DatasetSpec.make(TINY, seed=0, n_steps=12, size=s, family="fake"),
                     seed=0) for s in (3, 6) for m in ("dead_reckoning", "hybrid")]
    results = run_sweep(specs, tmp_path, jobs=0, quiet=True)
    text = write_report(tmp_path, results, figures=False).read_text()
    assert "## Warnings" in text and "## Scaling: family `fake`" in text
    sec = _section(text, "## Warnings\n")
    for r in results:
        for w in r.diagnostics.warnings:  # scaling runs' warnings are listed too
            assert f"- {r.spec.display}: {w}" in sec
    floors = N.size_floors(results, "fake")
    assert set(floors) == {("hybrid", 3), ("hybrid", 6)}
    for (_, size), (floor, src) in floors.items():
        r = next(r for r in results if r.spec.method == "hybrid" and r.spec.dataset.size == size)
        w, h = r.final.cells.grid.cell_size
        assert floor == pytest.approx(N.cell_floor_rms(w, h)) and src == N.SOURCE_CELLS
        row = next(ln for ln in text.splitlines() if ln.startswith(f"| hybrid | {size} |"))
        assert f"| {floor:.3g} |" in row
    assert "| discretisation floor (m) |" in text
    assert "slope: time/step (map full) vs M" in text


# ----------------------------------------------------------------------------- partial runs
def test_timed_out_run_is_partial_and_has_no_map_full_median(sweep, tmp_path):
    _, results, _ = sweep
    r = next(r for r in results if r.spec.method == "dead_reckoning")
    T = r.dataset.n_steps
    start = E.full_map_window(r.dataset.n_in_map, T)
    assert r.metrics["full_from_step"] == start
    # the map fills late: a run stopped after 5 steps never reached its map-full window
    grow = np.minimum(np.arange(1, T + 1), 20).astype(np.int64)
    n = 5
    t = r.timings

    def cut(a):
        return None if a is None else a[:n]

    stopped = dataclasses.replace(
        r, status=STATUS_TIMEOUT, dataset=dataclasses.replace(r.dataset, n_in_map=grow),
        timings=dataclasses.replace(t, step_ns=t.step_ns[:n], step_thread_ns=cut(
            t.step_thread_ns), step_process_ns=cut(t.step_process_ns)),
        diagnostics=dataclasses.replace(r.diagnostics, steps_done=n,
                                        reason="timeout: test"))
    m = E.evaluate(stopped)
    assert m["full_from_step"] == E.full_map_window(grow, T) > n  # the full run's window
    assert math.isnan(m["step_median_full_us"]) and math.isnan(m["cpu_step_median_full_us"])
    assert m["step_median_us"] > 0  # the whole-run (steps done) median is there
    # an ok run's map-full median is the median over its window
    assert r.metrics["step_median_full_us"] == pytest.approx(
        float(np.median(t.step_ns[start:]) / 1e3))
    stopped.metrics = m
    row = flat_row(stopped)
    assert row["partial"] is True and flat_row(r)["partial"] is False
    assert LEAD_COLUMNS.index("partial") == LEAD_COLUMNS.index("status") + 1
    out = tmp_path / "o"
    text = write_report(out, [r, stopped], figures=False).read_text()
    sec = _section(text, "## Stopped by the time budget")
    assert "step median, map full, CPU (us)" in sec
    assert "- (stopped before the map was full)" in sec
    assert f"{m['lm_rmse_aligned']:.3g} (partial)" in sec
    assert f"{m['cpu_step_median_us']:.4g} (partial)" in sec
    with open(out / "runs.csv") as f:
        rows = {row["status"]: row for row in csv.DictReader(f)}
    assert rows["timeout"]["partial"] == "true" and rows["ok"]["partial"] == "false"
    res = json.loads((out / "results.json").read_text())
    assert sorted(x["partial"] for x in res["runs"]) == [False, True]
    # the console summary marks the timed-out run's numbers too
    buf = io.StringIO()
    print_summary([r, stopped], out, stream=buf)
    lines = buf.getvalue().splitlines()
    assert "step median, whole run, CPU (us)" in lines[0]
    (timed_out,) = [ln for ln in lines if " timeout " in ln]
    assert timed_out.count("(partial)") == 3
    (ok_line,) = [ln for ln in lines if " ok " in ln]
    assert "(partial)" not in ok_line


def test_step_time_headers_name_their_window(sweep):
    _, _, text = sweep
    assert "step median, whole run, CPU (us)" in text
    assert "step p95, whole run, CPU (us)" in text
    assert "per-step time, map full (ms)" in text
    assert "step median, CPU (us)" not in text


# ----------------------------------------------------------------------------- provenance
def test_environment_records_package_version_commit_and_libraries(sweep):
    out, _, text = sweep
    env = json.loads((out / "results.json").read_text())["environment"]
    assert env["package"]["version"] == metadata.version("hybrid-splam")
    assert env["versions"]["numba"] == metadata.version("numba")
    assert env["versions"]["gtsam"] == metadata.version("gtsam")
    where = Path(machine.__file__).resolve().parent.parent
    if shutil.which("git"):
        got = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=where,
                             capture_output=True, text=True, check=False)
        want = got.stdout.strip() if got.returncode == 0 else None
        assert env["package"]["commit"] == want
    head = text.split("## ")[0]
    assert f"hybrid-splam {env['package']['version']}" in head
    assert f"numba {env['versions']['numba']}" in head
    if env["package"]["commit"]:
        assert f"(commit {env['package']['commit']})" in head


def test_git_commit_is_none_outside_a_checkout_or_without_git(tmp_path, monkeypatch):
    assert machine.git_commit(str(tmp_path)) is None  # not a checkout

    def missing(*a, **k):
        raise FileNotFoundError("git")

    machine.git_commit.cache_clear()
    monkeypatch.setattr(machine.subprocess, "run", missing)
    try:
        assert machine.git_commit() is None
        assert machine.environment()["package"]["commit"] is None
    finally:
        machine.git_commit.cache_clear()


def test_without_truth_the_verdict_and_the_section_say_by_construction(sweep, tmp_path):
    """On data without ground truth iSAM2's near-zero error against the reference (the
    batch run started from its solution) is said to be by construction, in the verdict and
    in the dataset's section."""
    from compare.core import verdict as V

    _, results, _ = sweep
    blind = [dataclasses.replace(r, dataset=dataclasses.replace(r.dataset, has_truth=False),
                                 metrics=dict(r.metrics)) for r in results]
    text = write_report(tmp_path, blind, figures=False).read_text()
    isam = [r for r in blind if r.spec.method == "isam2"]
    assert all(math.isfinite(r.metrics["ref_lm_rmse"]) for r in isam)
    (dv,) = V.dataset_verdicts(blind)
    assert dv.rankings[0].key == "ref_lm_rmse"
    sentence = ("isam2's error against the reference is small by construction: the "
                "reference `batch` is the batch optimisation started from isam2's solution.")
    assert dv.sentences[1] == sentence and sentence in text  # after the accuracy one
    lm = np.mean([r.metrics["ref_lm_rmse"] for r in isam])
    assert f"(landmarks {lm:.3g} m" in _section(text, "## tests.harness_fixtures")
    # the floor of the cell-based methods is then against the reference
    floors = {f.method: f for fs in N.cell_floors(blind).values() for f in fs}
    assert floors["hybrid"].key == "ref_lm_rmse"
    assert math.isnan(floors["hybrid"].truth_floor)  # no truth: no true positions
