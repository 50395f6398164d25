"""Metrics of a map with no fixed frame: one SE(2) alignment of landmarks and anchors
(design section 5, "Aligned map error"; section 2.12), and the pose error against the
batch reference on simulated data."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from compare.core import evaluate as E
from compare.core import metrics as M
from compare.core.record import DatasetSummary, RunRecord
from compare.core.specs import DatasetSpec, RunSpec
from compare.report.report import FREE_FRAME_NOTE, write_report
from compare.run.runner import run_method
from hybrid.contract import LandmarkEstimates
from hybrid.data import Grid
from tests.harness_fixtures import tiny_dataset

TINY = "tests.harness_fixtures:tiny_dataset"
KNOWN = "tests.test_aligned_metrics:_known_anchors"
#: Anchors 0-3 on the corners of a square about (5, 5), landmarks 4-7 on a smaller cross.
ANCHOR_XY = np.array([[2.0, 2.0], [8.0, 2.0], [8.0, 8.0], [2.0, 8.0]])
LM_XY = np.array([[7.0, 5.0], [3.0, 5.0], [5.0, 7.0], [5.0, 3.0]])
RADIAL = (LM_XY - 5.0) / 2.0  # unit vectors from the centre (5, 5)
#: The domain grid: 0.5 m cells.
GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)


def _known_anchors(rng: np.random.Generator, **kw) -> object:
    ds = tiny_dataset(rng, **kw)
    return dataclasses.replace(ds, anchor_positions=ds.true_landmarks[
        np.searchsorted(ds.landmark_ids, ds.anchor_ids)])


def _summary(*, extra: int = 0, anchors_known: bool = False,
             grid: Grid = GRID) -> DatasetSummary:
    """Truth of 4 anchors and 4 (+ ``extra``) landmarks; 0.5 m cells by default."""
    more = np.full((extra, 2), 6.0) + np.arange(extra)[:, None] * 0.1
    xy = np.concatenate([ANCHOR_XY, LM_XY, more])
    ids = np.arange(len(xy), dtype=np.int64)
    return DatasetSummary(name="t", label="t", n_steps=1, sensor="range_bearing", grid=grid,
                          has_truth=True, n_landmarks=len(ids), n_mapped_truth=len(ids) - 4,
                          n_measurements=0, anchor_ids=ids[:4], anchors_known=anchors_known,
                          truth_ids=ids, truth_xy=xy)


def _est(ids: range, xy: np.ndarray) -> LandmarkEstimates:
    return LandmarkEstimates(np.asarray(ids, dtype=np.int64), np.asarray(xy, dtype=float))


def _evaluate(ds: DatasetSummary, final: LandmarkEstimates,
              anchors: LandmarkEstimates | None) -> dict[str, float]:
    rec = RunRecord(spec=RunSpec("dead_reckoning", DatasetSpec.make("t")), dataset=ds,
                    final=final, anchors=anchors)
    return E.evaluate(rec)


def test_rigidly_moved_map_has_no_aligned_error():
    """A map rotated and translated rigidly (landmarks and anchors alike): the absolute
    errors are metres, the aligned ones zero."""
    theta, t = 0.4, np.array([1.5, -2.0])
    m = _evaluate(_summary(), _est(range(4, 8), M.apply_se2(theta, t, LM_XY)),
                  _est(range(4), M.apply_se2(theta, t, ANCHOR_XY)))
    assert m["lm_rmse"] > 1.0 and m["anchor_rmse"] > 1.0
    assert m["lm_rmse_aligned"] < 1e-9 and m["lm_max_aligned"] < 1e-9
    assert m["anchor_rmse_aligned"] < 1e-9
    assert m["lm_within_aligned_frac"] == 1.0 and m["lm_within_radius"] == 0.25
    assert m["map_align_n"] == 8 and m["lm_n_aligned"] == 4
    assert math.isclose(m["map_align_theta"], -theta, abs_tol=1e-12)


def test_known_perturbation_gives_its_rmse_and_missing_estimates_are_not_within():
    """Radial perturbations of a symmetric map leave the alignment the identity (they have
    no mean and no moment), so the aligned errors are the perturbations themselves, under
    any rigid motion on top; a landmark with no estimate is not within the radius."""
    size = np.array([0.3, 0.3, 0.1, 0.1])
    theta, t = -1.1, np.array([0.7, 3.0])
    est = M.apply_se2(theta, t, LM_XY + size[:, None] * RADIAL)
    m = E.aligned_map_metrics(_summary(extra=1), _est(range(4, 8), est),
                              _est(range(4), M.apply_se2(theta, t, ANCHOR_XY)))
    assert math.isclose(m["lm_rmse_aligned"], math.sqrt(0.05), rel_tol=1e-9)
    assert math.isclose(m["lm_median_aligned"], 0.2, rel_tol=1e-9)
    assert math.isclose(m["lm_max_aligned"], 0.3, rel_tol=1e-9)
    assert m["anchor_rmse_aligned"] < 1e-9
    assert m["lm_within_aligned_frac"] == pytest.approx(2 / 5)  # 2 within, 2 outside, 1 missing


def test_alignment_uses_the_anchors_too():
    """Landmarks shifted by 0.5 m, anchors where they belong: the landmarks alone would align
    perfectly, the whole map aligns half way (0.25 m each); with known anchors only the
    landmarks are aligned."""
    shifted = LM_XY + np.array([0.5, 0.0])
    ds = _summary()
    m = E.aligned_map_metrics(ds, _est(range(4, 8), shifted), _est(range(4), ANCHOR_XY))
    assert m["lm_rmse_aligned"] == pytest.approx(0.25, abs=1e-9)
    assert m["anchor_rmse_aligned"] == pytest.approx(0.25, abs=1e-9)
    assert m["map_align_tx"] == pytest.approx(-0.25, abs=1e-9)
    assert m["lm_within_aligned_frac"] == 1.0
    alone = E.aligned_map_metrics(_summary(anchors_known=True), _est(range(4, 8), shifted),
                                  _est(range(4), ANCHOR_XY))
    assert alone["lm_rmse_aligned"] < 1e-9 and "anchor_rmse_aligned" not in alone
    assert alone["map_align_n"] == 4


def test_radius_is_half_the_smaller_cell_side_and_too_few_points_give_nothing():
    ds = _summary(grid=Grid(0.0, 0.0, 10.0, 5.0, 20, 20))  # 0.5 x 0.25 m cells
    m = E.aligned_map_metrics(ds, _est(range(4, 5), LM_XY[:1]), None)
    assert m == {"lm_within_radius": 0.125}  # one point: no alignment, no aligned metric


def test_reference_pose_error_on_simulated_data(tmp_path: Path):
    """On simulated data with a converged batch run, every run on that dataset also gets
    the pose error against it; the report leads with the aligned map where the anchors
    are estimated jointly, and not where they are known."""
    spec = DatasetSpec.make(TINY, seed=0, n_steps=12, n_landmarks=5)
    dr = run_method("dead_reckoning", spec)
    assert not any(k.startswith("ref_") for k in dr.metrics)
    assert E.add_reference_metrics([dr]) == {}  # no batch run: the truth alone
    batch = run_method("batch", spec)
    assert batch.stats["lm_converged"] == 1.0
    refs = E.add_reference_metrics([dr, batch])
    (ref,) = refs.values()
    assert ref.usable and ref.with_truth and ref.record is batch
    assert math.isfinite(dr.metrics["ref_ate_rmse_se2"]) and dr.metrics["ref_ate_rmse_se2"] > 0
    assert batch.metrics["ref_ate_rmse_se2"] < 1e-9
    assert dr.metrics["ate_rmse_se2"] > 0 and math.isfinite(dr.metrics["lm_rmse_aligned"])
    scale = run_method("dead_reckoning", DatasetSpec.make(TINY, seed=0, n_steps=12, size=5,
                                                          family="tinyfam"))
    row, = E.per_size_table([scale], "tinyfam")
    assert row["joint_anchors"] and math.isfinite(row["lm_rmse_aligned"])
    text = write_report(tmp_path / "joint", [dr, batch, scale], figures=False).read_text()
    assert FREE_FRAME_NOTE in text and "ATE vs batch reference, SE(2) (m)" in text
    assert "Reference on data without ground truth" not in text
    head = next(ln for ln in text.splitlines() if ln.startswith("| method | ok/runs"))
    assert head.split(" | ")[2] == "lm RMSE, aligned map (m)"  # the aligned figures lead
    assert "within half a cell, aligned (fraction)" in text.split("## Scaling")[1]
    known = run_method("dead_reckoning", DatasetSpec.make(KNOWN, seed=0, n_steps=12,
                                                          n_landmarks=5))
    text = write_report(tmp_path / "known", [known], figures=False).read_text()
    assert FREE_FRAME_NOTE not in text and "aligned map" not in text


def test_scaling_figures_use_the_aligned_map_where_the_anchors_are_joint(tmp_path: Path):
    """The accuracy panels and the accuracy-against-cost figure plot the SE(2)-aligned map
    error on a family whose anchors are estimated jointly (the absolute error there is the
    common drift), the plain error elsewhere."""
    from compare.report.report import _scaling_figures
    joint = run_method("dead_reckoning", DatasetSpec.make(TINY, seed=0, n_steps=12, size=5,
                                                          family="tinyfam"))
    caption = _scaling_figures(tmp_path / "j", [joint], None)[-1][0]
    assert "SE(2)-aligned map" in caption
    known = run_method("dead_reckoning", DatasetSpec.make(KNOWN, seed=0, n_steps=12, size=5,
                                                          family="tinyfam"))
    caption = _scaling_figures(tmp_path / "k", [known], None)[-1][0]
    assert "aligned" not in caption
