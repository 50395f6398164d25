"""The verdict (compare.core.verdict, compare.report.verdict): rankings, ratios and the
spread test against hand-computed values, slopes with their intervals, crossovers, and
the section at the top of a report written from a fixture sweep."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from compare.core import verdict as V
from compare.core.specs import DatasetSpec, RunSpec
from compare.report.report import write_report
from compare.run.sweep import run_sweep

TINY = "tests.harness_fixtures:tiny_dataset"


def test_rank_hand_values():
    rk = V.rank({"b": [2.0, 2.2, 2.1], "a": [1.0, 1.2, 1.1], "hybrid": [2.2]},
                criterion="landmark error", key="lm_rmse", unit="m", hybrid="hybrid")
    assert [s.method for s in rk.standings] == ["a", "b", "hybrid"]
    a, b, h = rk.standings
    assert a.rank == 1 and a.separated is None and a.ratio_to_best == 1.0
    assert b.mean == pytest.approx(2.1) and b.std == pytest.approx(0.1)
    assert b.ratio_to_best == pytest.approx(2.1 / 1.1)
    assert b.ratio_to_hybrid == pytest.approx(2.1 / 2.2)
    # difference 1.0 against 2 * sqrt(0.01/3 + 0.01/3) = 0.163: beyond the spread
    assert b.separated is True
    assert h.n == 1 and math.isnan(h.std) and h.separated is None  # one seed: unknown
    # difference 1.0 against 2 * sqrt(1/3 + 0.25/3) = 1.29: within the spread
    rk = V.rank({"a": [1.0, 2.0, 3.0], "b": [2.5, 3.0, 3.5]}, criterion="c", key="k",
                unit="m")
    assert rk.standings[1].separated is False
    assert math.isnan(rk.standings[1].ratio_to_hybrid)  # no hybrid
    assert V.rank({"a": [math.nan]}, criterion="c", key="k", unit="m") is None


def test_slope_fit_interval_and_sizes():
    x = [100, 100, 1000, 1000, 10000, 10000]
    y = [3 * s ** 1.5 * f for s, f in zip(x, [1.1, 0.9, 1.05, 0.95, 1.2, 0.8], strict=True)]
    f = V.slope_fit("m", x, y)
    ref = stats.linregress(np.log(x), np.log(y))
    half = stats.t.ppf(0.975, 4) * ref.stderr
    assert f.slope == pytest.approx(ref.slope) and f.n_sizes == 3
    assert (f.lo, f.hi) == pytest.approx((ref.slope - half, ref.slope + half))
    assert f.lo < 1.5 < f.hi and f.r2 == pytest.approx(ref.rvalue ** 2)
    two = V.slope_fit("m", [100, 1000], [1.0, 10.0])
    assert two.slope == pytest.approx(1.0) and two.n_sizes == 2
    assert math.isnan(two.lo) and math.isnan(two.r2)  # no interval, no R^2 from 2 sizes
    assert math.isnan(V.slope_fit("m", [100], [1.0]).slope)


def test_crossover_hand_values():
    # a = M / 10, b = 200: equal at M = 2,000, a cheaper below
    xs = V.crossovers({"a": {100: 10.0, 1000: 100.0, 10000: 1000.0},
                       "b": {100: 200.0, 1000: 200.0, 10000: 200.0}})
    assert len(xs) == 1
    c = xs[0]
    assert (c.faster, c.slower, c.below, c.above) == ("b", "a", 1000, 10000)
    assert c.at == pytest.approx(2000.0)
    assert V.crossovers({"a": {1: 1.0, 2: 2.0}, "b": {1: 3.0, 2: 4.0}}) == []
    # the sentences leave out crossovers between two variants of the hybrid (the dial)
    fits = [V.slope_fit(m, [1, 2], [1, 2]) for m in ("hybrid", "hybrid_online 2R", "ekf")]
    xs = [V.Crossover("hybrid", "hybrid_online 2R", 100, 1000, 300.0),
          V.Crossover("hybrid", "ekf", 100, 1000, 500.0)]
    text = " ".join(V._scaling_sentences("f", fits, {}, xs, "hybrid"))
    assert "cheaper per step than ekf between M = 100 and 1,000 (about 500)" in text
    assert "than hybrid_online 2R" not in text


def test_hybrid_of():
    assert V.hybrid_of(["ekf_slam", "hybrid_online", "hybrid"]) == "hybrid"
    assert V.hybrid_of(["ekf_slam", "hybrid_online"]) == "hybrid_online"
    assert V.hybrid_of(["ekf_slam", "hybrid_online 2R"]) == "hybrid_online 2R"
    assert V.hybrid_of(["ekf_slam"]) is None


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("verdict")
    specs = [RunSpec(m, DatasetSpec.make(TINY, seed=s, n_steps=25, n_landmarks=5), seed=s)
             for s in (0, 1, 2) for m in ("dead_reckoning", "ekf_slam", "fastslam")]
    results = run_sweep(specs, out, jobs=0, quiet=True)
    write_report(out, results, {"command": "test"})
    return out, results


def test_dataset_verdict_from_a_sweep_equals_hand_computation(sweep):
    _, results = sweep
    (dv,) = V.dataset_verdicts(results)
    assert dv.n_seeds == 3 and not dv.identical_data and dv.hybrid is None
    acc = dv.rankings[0]
    # the tiny dataset's one anchor is estimated jointly: the aligned map leads
    assert acc.key == "lm_rmse_aligned" and acc.criterion == "landmark error, aligned map"
    by_m: dict[str, list[float]] = {}
    for r in results:
        by_m.setdefault(r.spec.display, []).append(r.metrics["lm_rmse_aligned"])
    means = {m: float(np.mean(v)) for m, v in by_m.items()}
    best = min(means, key=means.__getitem__)
    assert acc.best.method == best and acc.best.mean == pytest.approx(means[best])
    for s in acc.standings:
        assert s.mean == pytest.approx(means[s.method])
        assert s.std == pytest.approx(float(np.std(by_m[s.method], ddof=1)))
        assert s.ratio_to_best == pytest.approx(means[s.method] / means[best])
    assert [rk.criterion for rk in dv.rankings] == [
        "landmark error, aligned map", "pose error, SE(2)-aligned", "per-step time",
        "peak memory"]
    assert dv.sentences[0].startswith(f"On {results[0].spec.dataset.label()}, {best} has "
                                      "the smallest landmark error, aligned map")
    cost = dv.rankings[2]
    if cost.best.method != best:  # the cheapest against the most accurate
        t = {m: float(np.mean([r.metrics["cpu_step_median_full_us"] for r in results
                               if r.spec.display == m])) for m in means}
        cheap = min(t, key=t.__getitem__)
        want = (f"The cheapest per step is {cheap} ({t[cheap]:.3g} us, "
                f"{t[best] / t[cheap]:.3g}x faster than {best}), with "
                f"{means[cheap] / means[best]:.3g}x {best}'s landmark error, aligned map.")
        assert want.replace(f"{t[cheap]:.3g} us", f"{t[cheap] / 1e3:.3g} ms" if t[cheap] >= 1e3
                            else f"{t[cheap]:.3g} us") in dv.sentences


def test_report_opens_with_the_verdict(sweep):
    out, results = sweep
    text = (out / "report.md").read_text()
    sections = [ln for ln in text.splitlines() if ln.startswith("## ")]
    assert sections[0] == "## Verdict"
    (dv,) = V.dataset_verdicts(results)
    assert " ".join(dv.sentences) in text
    assert "/ best" in text


def test_identical_data_is_said(tmp_path):
    """A dataset that does not depend on the seed: every seed replays it."""
    specs = [RunSpec("dead_reckoning", DatasetSpec.make(TINY, seed=0, n_steps=10,
                                                        n_landmarks=4), seed=s)
             for s in (0, 1)]
    results = run_sweep(specs, tmp_path, jobs=0, quiet=True)
    (dv,) = V.dataset_verdicts(results)
    assert dv.identical_data
    assert any("not a Monte Carlo spread over data" in s for s in dv.sentences)


def test_scaling_verdict_slopes_and_report(tmp_path):
    specs = [RunSpec("dead_reckoning", DatasetSpec.make(TINY, seed=0, family="fake", size=s,
                                                        n_steps=20)) for s in (4, 8, 16)]
    results = run_sweep(specs, tmp_path, jobs=0, quiet=True)
    write_report(tmp_path, results, {"command": "test"}, figures=False)
    (sv,) = V.scaling_verdicts(results)
    (f,) = sv.fits
    assert f.n_sizes == 3 and f.sizes == (4, 8, 16)
    assert math.isfinite(f.lo) and f.lo <= f.slope <= f.hi and math.isfinite(f.r2)
    assert sv.sentences[0].startswith("On `fake`, per-step time grows as M to the power: "
                                      "dead_reckoning ")
    text = (tmp_path / "report.md").read_text()
    assert "**Scaling, family `fake`**" in text and "95 % interval" in text


def test_main_tables_are_short_and_the_appendix_has_every_column(sweep):
    out, _ = sweep
    text = (out / "report.md").read_text()
    body, appendix = text.split("## Appendix: every column")
    dataset = body.split("## Warnings")[1]
    heads = [ln for ln in dataset.splitlines() if ln.startswith("| method | ok/runs")]
    assert heads and all(h.count(" | ") + 1 <= 8 for h in heads)
    assert "per-step time, map full, CPU (ms)" in heads[0]
    full = [ln for ln in appendix.splitlines() if ln.startswith("| method | ok/runs")]
    assert len(full) == len(heads) and full[0].count(" | ") > heads[0].count(" | ")
    assert "step p95, whole run, CPU (us)" in full[0] and "step p95" not in heads[0]
    assert "appendix table A1" in dataset
    # 3 significant digits and a 2-digit spread in the main table
    row = next(ln for ln in dataset.splitlines() if ln.startswith("| ekf_slam |"))
    cell = row.split(" | ")[2]
    mean, std = cell.split(" ± ")
    assert len(mean.replace("0.", "").replace(".", "").lstrip("0")) <= 3
    assert len(std.replace("0.", "").replace(".", "").lstrip("0").split("e")[0]) <= 2
