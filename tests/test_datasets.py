"""Real datasets from the gtsam wheel: Victoria Park and Plaza1/2, checked against the raw files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from compare.data.datasets import (
    VICTORIA_DEFAULT_ANCHORS,
    bounding_grid,
    choose_anchors,
    describe,
    example_data_file,
    load_named,
    plaza,
    sighting_counts,
    victoria_park,
)
from hybrid.data import Dataset, Grid, SensorKind
from hybrid.errors import FileFormatError
from hybrid.models import compose, compose_jacobians, wrap_angle
from hybrid.models import compose_chain as dead_reckoning

VICTORIA = example_data_file("victoria_park.txt")
#: distinct trees sighted in victoria_park.txt (computed from the raw file below, asserted)
VICTORIA_LANDMARKS = 151


def _raw_victoria(path: Path) -> tuple[dict, list]:
    """Independent parse of the raw text: odometry by (from, to) and sightings in file order."""
    odo, sight = {}, []
    for line in path.read_text().splitlines():
        f = line.split()
        if f[0] == "ODOMETRY":
            odo[(int(f[1]), int(f[2]))] = [float(v) for v in f[3:]]
        elif f[0] == "LANDMARK":
            sight.append((int(f[1]), int(f[2]), float(f[3]), float(f[4]), float(f[5])))
    return odo, sight


@pytest.fixture(scope="module")
def victoria() -> Dataset:
    return victoria_park()


@pytest.fixture(scope="module")
def raw_victoria():
    return _raw_victoria(VICTORIA)


class TestVictoria:
    def test_counts(self, victoria, raw_victoria):
        odo, sight = raw_victoria
        assert victoria.n_steps + 1 == 6969
        assert victoria.n_steps == 6968
        assert victoria.n_measurements == 3640
        assert len({s[1] for s in sight}) == VICTORIA_LANDMARKS
        assert len(victoria.landmark_ids) == VICTORIA_LANDMARKS
        assert np.unique(victoria.meas_ids).size == VICTORIA_LANDMARKS
        assert victoria.sensor is SensorKind.RANGE_BEARING
        assert victoria.meas_z.shape == (3640, 2)
        assert not victoria.has_ground_truth and victoria.times is None

    def test_chain_order_and_shared_numbering(self, victoria):
        ids = victoria.pose_ids
        assert ids[:8].tolist() == [0, 1, 2, 3, 4, 6, 7, 8]  # 5 is a tree (LANDMARK 4 5)
        assert np.unique(ids).size == ids.size
        assert not np.isin(victoria.landmark_ids, ids).any()  # one numbering, disjoint

    def test_odometry_equals_file(self, victoria, raw_victoria):
        odo, _ = raw_victoria
        ids = victoria.pose_ids
        expected = np.array([odo[(int(a), int(b))][:3] for a, b in zip(ids[:-1], ids[1:],
                                                                         strict=True)])
        np.testing.assert_allclose(victoria.odometry, expected, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(victoria.odometry[0], [0.000985144, -3.63222e-10,
                                                          -1.54136e-06], rtol=1e-12)
        np.testing.assert_allclose(victoria.odometry[4], [0.08819, -4.08686e-06, -0.000112047],
                                   rtol=1e-12)  # ODOMETRY 4 6
        # file layout "0.0001 0 0 4e-06 0 4e-06" is the upper triangle of the covariance
        np.testing.assert_allclose(victoria.odometry_cov[0], np.diag([1e-4, 4e-6, 4e-6]))

    def test_sightings_equal_file(self, victoria, raw_victoria):
        _, sight = raw_victoria
        pos = {int(p): t for t, p in enumerate(victoria.pose_ids)}
        step = np.array([pos[s[0]] - 1 for s in sight])
        order = np.argsort(step, kind="stable")
        xy = np.array([(s[2], s[3]) for s in sight])[order]
        np.testing.assert_array_equal(victoria.meas_ids, np.array([s[1] for s in sight])[order])
        np.testing.assert_array_equal(np.diff(victoria.meas_offsets),
                                      np.bincount(step, minlength=victoria.n_steps))
        np.testing.assert_allclose(victoria.meas_z[:, 0], np.hypot(xy[:, 0], xy[:, 1]),
                                   rtol=1e-12)
        np.testing.assert_allclose(victoria.meas_z[:, 1], np.arctan2(xy[:, 1], xy[:, 0]),
                                   atol=1e-12)
        # gtsam: bearing std sqrt(v1 / 10), range std sqrt(v1); v1 = 0.4 everywhere here
        np.testing.assert_allclose(victoria.meas_cov, np.tile(np.diag([0.4, 0.04]), (3640, 1, 1)),
                                   rtol=1e-12)
        assert victoria.max_range == pytest.approx(np.hypot(xy[:, 0], xy[:, 1]).max())

    def test_first_sighting(self, victoria):
        # "LANDMARK 4 5 11.5387 -3.2007 0.4 0 0.4": seen from pose 4 = end pose of step 3
        s = victoria.step(3)
        assert victoria.pose_ids[4] == 4
        assert s.landmark_ids.tolist() == [5]
        np.testing.assert_allclose(s.z[0], [math.hypot(11.5387, -3.2007),
                                            math.atan2(-3.2007, 11.5387)], rtol=1e-12)
        assert victoria.meas_offsets[3] == 0  # nothing before step 3

    def test_matches_gtsam_factor_errors(self, victoria):
        """Our (range, bearing) of a sighting, fed back to gtsam's factor, gives its error."""
        import gtsam

        t = 3
        pose = gtsam.Pose2(0.3, -0.2, 0.4)
        z = victoria.step(t).z[0]
        f = gtsam.BearingRangeFactor2D(1, 2, gtsam.Rot2(z[1]), z[0],
                                       gtsam.noiseModel.Unit.Create(2))
        point = pose.transformFrom(np.array([z[0] * math.cos(z[1]), z[0] * math.sin(z[1])]))
        v = gtsam.Values()
        v.insert(1, pose)
        v.insert(2, point)
        assert f.error(v) == pytest.approx(0.0, abs=1e-18)

    def test_anchors_spread_and_well_observed(self, victoria):
        """Anchors are the greedy pick: in order of sighting count, a tree is taken unless it
        is within 60 m of one taken before it; positions are mean dead-reckoned projections."""
        ids, counts = np.unique(victoria.meas_ids, return_counts=True)
        assert len(victoria.anchor_ids) == 4 and victoria.anchor_positions is None
        dr = dead_reckoning(victoria.initial_pose, victoria.odometry)
        t = np.repeat(np.arange(1, victoria.n_steps + 1), np.diff(victoria.meas_offsets))
        p, z = dr[t], victoria.meas_z
        proj = p[:, :2] + z[:, :1] * np.stack([np.cos(p[:, 2] + z[:, 1]),
                                                np.sin(p[:, 2] + z[:, 1])], 1)
        xy = np.array([proj[victoria.meas_ids == i].mean(0) for i in ids])
        rank = np.lexsort((ids, -counts))
        chosen = []
        for i in rank:
            near = [j for j in chosen if np.hypot(*(xy[i] - xy[j])) < 60.0]
            if ids[i] in victoria.anchor_ids:
                assert not near
                chosen.append(i)
            elif len(chosen) < 4:
                assert near, f"tree {ids[i]} was skipped although far from every anchor"
        assert ids[rank[0]] in victoria.anchor_ids  # the most-sighted tree
        assert counts[np.isin(ids, victoria.anchor_ids)].min() >= 40

    def test_domain_covers_dead_reckoning(self, victoria):
        dr = dead_reckoning(victoria.initial_pose, victoria.odometry)
        assert victoria.domain.contains(dr[:, :2]).all()
        assert victoria.domain.cell_size == pytest.approx((5.0, 5.0))
        np.testing.assert_array_equal(victoria.initial_pose, np.zeros(3))

    def test_describe(self, victoria):
        d = describe(victoria)
        assert (d["poses"], d["steps"], d["sightings"]) == (6969, 6968, 3640)
        assert d["landmarks"] == d["landmarks_measured"] == VICTORIA_LANDMARKS
        assert d["sightings_per_step_mean"] == pytest.approx(3640 / 6968)
        assert d["sightings_per_step_max"] == 2
        assert math.isnan(d["duration_s"]) and d["ground_truth"] is False
        assert d["sensor"] == "range_bearing" and d["anchors"] == 4


# ----------------------------------------------------------------------------- bad text files
HEAD = VICTORIA.read_text().splitlines()[:30]  # starts "ODOMETRY 0 1 ..."


def _write(tmp_path: Path, lines: list[str]) -> Path:
    p = tmp_path / "vp.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_small_copy_parses(tmp_path):
    ds = victoria_park(_write(tmp_path, HEAD), n_anchors=0)
    n_odo = sum(line.startswith("ODOMETRY") for line in HEAD)
    assert ds.n_steps == n_odo
    assert ds.n_measurements == sum(line.startswith("LANDMARK") for line in HEAD)
    assert len(ds.anchor_ids) == 0


@pytest.mark.parametrize("bad, line, match", [
    ("FOO 1 2 3", 11, "unknown tag"),
    ("ODOMETRY 8 10 0.19", 11, "fields"),  # truncated
    ("ODOMETRY 8 10 0.19 0 0 0.0001 0 0 4e-06 0 4e-06 7", 11, "fields"),
    ("ODOMETRY 8 10 abc 0 0 0.0001 0 0 4e-06 0 4e-06", 11, "non-numeric"),
    ("ODOMETRY 8 10 nan 0 0 0.0001 0 0 4e-06 0 4e-06", 11, "non-finite"),
    ("LANDMARK 8 9 inf 4.6 0.4 0 0.4", 11, "non-finite"),
    ("LANDMARK 8 9 15.2 4.6 0 0 0.4", 11, "variances must be positive"),
    ("BR 8 9 0.3 2.0 0.0 0.2", 11, "standard deviations must be positive"),
    ("ODOMETRY 8 10 0.19 0 0 -1e-4 0 0 4e-06 0 4e-06", 11, "variances must be positive"),
    ("ODOMETRY 8 10 0.19 0 0 1e-4 5 0 4e-06 0 4e-06", 11, "layout"),
    ("ODOMETRY 8 10 0.19 0 0 0 0 0 0 0 0", 11, "layout"),
    ("LANDMARK 8.5 9 15.2 4.6 0.4 0 0.4", 11, "integers"),
    ("BR 8 9 0.3 -2.0 0.1 0.2", 11, "negative range"),
    ("LANDMARK 999 9 15.2 4.6 0.4 0 0.4", 11, "999"),  # pose 999 is never defined
    ("LANDMARK 0 9 15.2 4.6 0.4 0 0.4", 11, "first pose"),  # before any odometry
    ("ODOMETRY 8 77 0.19 0 0 0.0001 0 0 4e-06 0 4e-06", 11, "single chain"),  # branch
])
def test_bad_line(tmp_path, bad, line, match):
    lines = HEAD[:10] + [bad] + HEAD[10:]
    p = _write(tmp_path, lines)
    with pytest.raises(FileFormatError, match=match) as err:
        victoria_park(p, n_anchors=0)
    assert err.value.line == line
    assert err.value.path == str(p)
    assert f"{p}:{line}" in str(err.value)


def test_disconnected_chain(tmp_path):
    lines = HEAD + ["ODOMETRY 500 501 0.1 0 0 0.0001 0 0 4e-06 0 4e-06"]
    with pytest.raises(FileFormatError, match="single chain"):
        victoria_park(_write(tmp_path, lines), n_anchors=0)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        victoria_park(tmp_path / "nope.txt")


def test_br_line_is_read(tmp_path):
    """A BR line (bearing, range given directly) lands with bearing and range swapped into
    our (range, bearing) order and its stds squared, in (range, bearing) order."""
    lines = HEAD[:10] + ["BR 8 9 0.3 2.0 0.1 0.5"] + HEAD[10:]
    ds = victoria_park(_write(tmp_path, lines), n_anchors=0)
    k = int(np.flatnonzero((ds.meas_ids == 9) & np.isclose(ds.meas_z[:, 0], 2.0))[0])
    np.testing.assert_allclose(ds.meas_z[k], [2.0, 0.3])
    np.testing.assert_allclose(ds.meas_cov[k], np.diag([0.25, 0.01]))


# ----------------------------------------------------------------------------- Plaza
PLAZA_COUNTS = {1: (9658, 9657, 3529), 2: (4091, 4090, 1816)}


@pytest.fixture(scope="module")
def plazas() -> dict[int, Dataset]:
    return {w: plaza(w) for w in (1, 2)}


@pytest.fixture(scope="module")
def raw_plaza() -> dict[int, dict]:
    return {w: scipy.io.loadmat(example_data_file(f"Plaza{w}_.mat")) for w in (1, 2)}


@pytest.mark.parametrize("w", [1, 2])
class TestPlaza:
    def test_counts(self, plazas, w):
        ds = plazas[w]
        poses, steps, ranges = PLAZA_COUNTS[w]
        assert (ds.n_steps + 1, ds.n_steps, ds.n_measurements) == (poses, steps, ranges)
        assert ds.landmark_ids.tolist() == [0, 1, 5, 6]
        assert ds.sensor is SensorKind.RANGE_ONLY and ds.meas_z.shape == (ranges, 1)
        assert ds.has_ground_truth
        assert ds.anchor_ids.tolist() == [0, 1, 5, 6] and ds.anchor_positions is None

    def test_alignment_with_raw_arrays(self, plazas, raw_plaza, w):
        ds, m = plazas[w], raw_plaza[w]
        np.testing.assert_array_equal(ds.times[1:], m["DR"][:, 0])
        np.testing.assert_array_equal(ds.times, m["GT"][:, 0])  # same clock, no offset
        np.testing.assert_array_equal(ds.true_poses[:, :2], m["GT"][:, 1:3])
        off = math.pi if w == 2 else 0.0
        np.testing.assert_allclose(wrap_angle(ds.true_poses[:, 2] - m["GT"][:, 3] - off), 0,
                                   atol=1e-12)
        tl = m["TL"][np.argsort(m["TL"][:, 0])]
        np.testing.assert_array_equal(ds.true_landmarks, tl[:, 1:3])
        np.testing.assert_allclose(np.hypot(ds.odometry[:, 0], ds.odometry[:, 1]),
                                   m["DR"][:, 1], rtol=1e-12)
        np.testing.assert_array_equal(ds.odometry[:, 2], m["DR"][:, 2])
        assert sorted(ds.meas_z[:, 0].tolist()) == sorted(m["TD"][:, 3].tolist())

    def test_heading_points_along_motion(self, plazas, w):
        tp = plazas[w].true_poses
        d = np.diff(tp[:, :2], axis=0)
        mv = np.hypot(d[:, 0], d[:, 1]) > 0.05
        err = wrap_angle(np.arctan2(d[mv, 1], d[mv, 0]) - tp[:-1, 2][mv])
        assert np.median(np.abs(err)) < 0.05

    def test_dead_reckoning_agrees_with_ground_truth_at_start(self, plazas, w):
        """From the true start pose, 20 s of odometry stays within the 99.9 % ellipse of its
        own propagated covariance, and 10 s from the start of motion likewise."""
        ds = plazas[w]
        dist = np.concatenate([[0], np.cumsum(np.hypot(ds.odometry[:, 0], ds.odometry[:, 1]))])
        for start, window in ((0, 20.0), (int(np.searchsorted(dist, 1.0)), 10.0)):
            end = int(np.searchsorted(ds.times, ds.times[start] + window))
            x, P = ds.true_poses[start].copy(), np.zeros((3, 3))
            for k in range(start, end):
                x, Jx, Ju = compose_jacobians(x, ds.odometry[k])
                P = Jx @ P @ Jx.T + Ju @ ds.odometry_cov[k] @ Ju.T
            np.testing.assert_allclose(x, dead_reckoning(ds.true_poses[start],
                                                         ds.odometry[start:end])[-1], atol=1e-9)
            e = x[:2] - ds.true_poses[end, :2]
            assert e @ np.linalg.solve(P[:2, :2], e) < 13.8  # chi2(2) 99.9 %
            eth = float(wrap_angle(x[2] - ds.true_poses[end, 2]))
            assert eth ** 2 / P[2, 2] < 10.8  # chi2(1) 99.9 %
            assert math.hypot(*e) < 0.1 * (dist[end] - dist[start]) + 0.2

    def test_odometry_noise_consistent_over_windows(self, plazas, w):
        """Mean NEES of 10 s dead-reckoning windows against ground truth is near its
        expectation (2 for position, 1 for heading): the fitted noise is neither much too
        small nor much too large."""
        ds = plazas[w]
        edges = np.searchsorted(ds.times, np.arange(ds.times[0], ds.times[-1], 10.0))
        nees_xy, nees_th = [], []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            x, P = ds.true_poses[a].copy(), np.zeros((3, 3))
            for k in range(a, b):
                x, Jx, Ju = compose_jacobians(x, ds.odometry[k])
                P = Jx @ P @ Jx.T + Ju @ ds.odometry_cov[k] @ Ju.T
            e = x[:2] - ds.true_poses[b, :2]
            nees_xy.append(e @ np.linalg.solve(P[:2, :2], e))
            nees_th.append(float(wrap_angle(x[2] - ds.true_poses[b, 2])) ** 2 / P[2, 2])
        assert 0.5 < np.mean(nees_xy) < 5.0
        if w == 2:  # Plaza1's DR heading is the GT heading: its variance is only the floor
            assert 0.4 < np.mean(nees_th) < 2.5
        else:
            assert np.max(nees_th) < 1e-6

    def test_ranges_agree_with_ground_truth(self, plazas, w):
        ds = plazas[w]
        t = np.repeat(np.arange(1, ds.n_steps + 1), np.diff(ds.meas_offsets))
        true = np.hypot(*(ds.true_landmark(ds.meas_ids) - ds.true_poses[t, :2]).T)
        r = ds.meas_z[:, 0]
        scale = np.sum(r * true) / np.sum(true ** 2)
        assert 1.06 < scale < 1.08  # ranges read 7 % long against GT-to-TL distances
        assert np.median(np.abs(r / scale - true)) < 0.5
        assert 2.0 < np.median(r - true) < 3.5
        assert ds.meas_cov[0, 0, 0] == pytest.approx(np.mean((r - true) ** 2))
        for b in ds.landmark_ids:  # the same scale for every beacon
            k = ds.meas_ids == b
            assert np.sum(r[k] * true[k]) / np.sum(true[k] ** 2) == pytest.approx(scale,
                                                                                   abs=0.005)

    def test_calibrated_ranges(self, plazas, w):
        ds = plaza(w, calibrate_ranges=True, anchors_known=True)
        raw = plazas[w]
        s = ds.meta["range_scale"]
        np.testing.assert_allclose(ds.meas_z * s, raw.meas_z, rtol=1e-12)
        assert 0.4 < math.sqrt(ds.meas_cov[0, 0, 0]) < 0.7
        np.testing.assert_array_equal(ds.anchor_positions, ds.true_landmarks)

    def test_range_times_near_their_pose(self, plazas, raw_plaza, w):
        ds, td = plazas[w], raw_plaza[w]["TD"]
        t_pose = ds.times[np.repeat(np.arange(1, ds.n_steps + 1), np.diff(ds.meas_offsets))]
        t_meas = np.sort(td[:, 0], kind="stable")
        gap = np.abs(t_pose - t_meas)
        assert gap.max() < 0.35  # within one DR period (a pose-0 range is moved to pose 1)
        assert np.median(gap) < 0.06

    def test_domain(self, plazas, w):
        ds = plazas[w]
        assert ds.domain.contains(ds.true_poses[:, :2]).all()
        assert ds.domain.contains(ds.true_landmarks).all()
        np.testing.assert_array_equal(ds.initial_pose, ds.true_poses[0])

    def test_describe(self, plazas, raw_plaza, w):
        d = describe(plazas[w])
        poses, steps, ranges = PLAZA_COUNTS[w]
        assert (d["poses"], d["steps"], d["sightings"], d["landmarks"]) == (poses, steps,
                                                                            ranges, 4)
        gt = raw_plaza[w]["GT"][:, 0]
        assert d["duration_s"] == pytest.approx(gt[-1] - gt[0])
        assert d["ground_truth"] is True and d["sensor"] == "range_only"


def test_plaza1_td_out_of_order_rows_are_sorted(plazas, raw_plaza):
    td = raw_plaza[1]["TD"]
    assert np.flatnonzero(np.diff(td[:, 0]) < 0).tolist() == [1987, 2865]
    assert plazas[1].meta["td_rows_out_of_order"] == 2
    assert plazas[1].meta["same_beacon_repeats_in_step"] == 33
    assert plazas[2].meta["same_beacon_repeats_in_step"] == 0
    assert plazas[2].meta["ranges_moved_from_pose0"] == 1


# ----------------------------------------------------------------------------- bad .mat files
@pytest.fixture(scope="module")
def small_mat(raw_plaza) -> dict:
    """The first 400 GT rows of Plaza2 with their DR rows and the ranges inside that span."""
    m = raw_plaza[2]
    gt = m["GT"][:400]
    td = m["TD"][m["TD"][:, 0] <= gt[-1, 0]]
    return {"DR": m["DR"][:399], "GT": gt, "TD": td, "TL": m["TL"], "DRp": m["DRp"][:400]}


def _save(tmp_path: Path, arrays: dict) -> Path:
    p = tmp_path / "plaza.mat"
    scipy.io.savemat(p, arrays)
    return p


def test_small_mat_loads(tmp_path, small_mat):
    ds = plaza(2, _save(tmp_path, small_mat))
    assert ds.n_steps == 399 and ds.n_measurements == small_mat["TD"].shape[0]


def _modified(small_mat, key, row, col, value):
    arrays = {k: v.copy() for k, v in small_mat.items()}
    arrays[key][row, col] = value
    return arrays


@pytest.mark.parametrize("key, row, col, value, match", [
    ("TD", 5, 3, np.nan, "non-finite"),
    ("TD", 7, 3, -1.5, "negative range"),
    ("TD", 9, 2, 3.0, "beacon id 3"),
    ("DR", 11, 1, np.inf, "non-finite"),
    ("DR", 12, 0, 0.0, "out of order"),
    ("GT", 20, 0, 0.0, "out of order"),
])
def test_bad_mat_values(tmp_path, small_mat, key, row, col, value, match):
    p = _save(tmp_path, _modified(small_mat, key, row, col, value))
    with pytest.raises(FileFormatError, match=match) as err:
        plaza(2, p)
    assert err.value.line == row + 1 and err.value.path == str(p)
    assert f"{key} row {row + 1}" in str(err.value)


def test_range_far_from_any_pose(tmp_path, small_mat):
    p = _save(tmp_path, _modified(small_mat, "TD", 4, 0, small_mat["GT"][-1, 0] + 50.0))
    with pytest.raises(FileFormatError, match="TD row 5: time"):
        plaza(2, p)


@pytest.mark.parametrize("key", ["DR", "GT", "TD", "TL"])
def test_missing_key(tmp_path, small_mat, key):
    arrays = {k: v for k, v in small_mat.items() if k != key}
    with pytest.raises(FileFormatError, match=f"missing array '{key}'"):
        plaza(2, _save(tmp_path, arrays))


def test_not_a_mat_file(tmp_path):
    p = tmp_path / "junk.mat"
    p.write_bytes(b"this is not a MATLAB file at all" * 10)
    with pytest.raises(FileFormatError):
        plaza(1, p)


def test_plaza_which_and_missing():
    with pytest.raises(ValueError, match="1 or 2"):
        plaza(3)
    with pytest.raises(FileNotFoundError):
        plaza(1, "/nonexistent/plaza.mat")


# ----------------------------------------------------------------------------- helpers, names
def test_dead_reckoning_matches_compose():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(50, 3)) * [0.5, 0.1, 0.3]
    x0 = np.array([1.0, -2.0, 2.9])
    poses = dead_reckoning(x0, u)
    x = x0
    for k in range(50):
        x = compose(x, u[k])
        np.testing.assert_allclose(poses[k + 1], x, atol=1e-12)


def test_bounding_grid():
    g = bounding_grid(np.array([[0.0, 0.0], [9.0, 4.0], [np.nan, 1.0]]), cell_size=2.0,
                      padding=1.0)
    assert (g.nx, g.ny) == (6, 3) and g.cell_size == pytest.approx((2.0, 2.0))
    assert g.x_min == pytest.approx(-1.5) and g.y_max == pytest.approx(5.0)
    with pytest.raises(ValueError):
        bounding_grid(np.zeros((1, 2)), cell_size=0.0, padding=1.0)


def test_load_named_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset 'nowhere'"):
        load_named("nowhere")
    with pytest.raises(FileNotFoundError):
        load_named(str(tmp_path / "missing.npz"))


def test_load_named_real(victoria, plazas):
    assert load_named("plaza2").n_measurements == plazas[2].n_measurements
    assert load_named("VICTORIA").n_measurements == victoria.n_measurements


def test_load_named_saved_file(tmp_path, plazas):
    from compare.data.io import save_dataset

    p = save_dataset(plazas[2], tmp_path / "p2.npz")
    back = load_named(str(p))
    assert describe(back) == describe(plazas[2])


def test_describe_small():
    ds = Dataset(
        name="small", sensor=SensorKind.RANGE_ONLY, initial_pose=np.zeros(3),
        initial_cov=np.eye(3), odometry=np.zeros((3, 3)), odometry_cov=np.tile(np.eye(3),
                                                                              (3, 1, 1)),
        meas_offsets=np.array([0, 2, 2, 5]), meas_ids=np.array([1, 2, 1, 1, 2]),
        meas_z=np.ones((5, 1)), meas_cov=np.ones((5, 1, 1)), landmark_ids=np.array([1, 2, 9]),
        anchor_ids=np.array([9]), domain=Grid(0, 0, 1, 1, 1, 1),
        times=np.array([1.0, 2.0, 2.5, 4.0]), anchor_positions=np.array([[0.5, 0.5]]))
    d = describe(ds)
    assert (d["poses"], d["steps"], d["landmarks"], d["landmarks_measured"]) == (4, 3, 3, 2)
    assert (d["sightings"], d["sightings_per_step_max"]) == (5, 3)
    assert d["sightings_per_step_mean"] == pytest.approx(5 / 3)
    assert d["duration_s"] == pytest.approx(3.0)
    assert d["ground_truth"] is False and d["anchors"] == 1 and d["anchors_known"] is True


def test_graph_noise_layout_is_accepted(tmp_path):
    """The second layout gtsam.load2D auto-detects, (c11 0 c22 c33 0 0), is read as a
    diagonal covariance, like the upper-triangle layout."""
    lines = list(HEAD)
    assert lines[9].startswith("ODOMETRY 8 10 ")
    f = lines[9].split()
    lines[9] = " ".join(f[:6] + ["2e-4", "0", "3e-6", "5e-6", "0", "0"])
    ds = victoria_park(_write(tmp_path, lines), n_anchors=0)
    t = int(np.flatnonzero(ds.pose_ids == 8)[0])
    np.testing.assert_allclose(ds.odometry_cov[t], np.diag([2e-4, 3e-6, 5e-6]), rtol=1e-12)


# ----------------------------------------------------------------------------- a-priori anchors
def test_default_victoria_anchors(victoria):
    assert tuple(victoria.anchor_ids.tolist()) == VICTORIA_DEFAULT_ANCHORS
    assert victoria.meta["anchors"] == "joint (estimated)"


def _min_pairwise(xy: np.ndarray) -> float:
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    return float(d[np.triu_indices(len(xy), 1)].min()) if len(xy) > 1 else math.inf


class TestChooseAnchors:
    def test_first_is_most_sighted_then_farthest(self):
        # a 5 x 5 grid, 10 m pitch; the centre is the most sighted
        g = np.stack(np.meshgrid(np.arange(5) * 10.0, np.arange(5) * 10.0), -1).reshape(-1, 2)
        ids = np.arange(100, 125)
        cnt = np.full(25, 3)
        cnt[12] = 9  # (20, 20)
        got, xy = choose_anchors(ids, g, cnt, n_anchors=5)
        # centre first, then the four corners (28.3 m away), ties to the smaller id
        assert got.tolist() == [100, 104, 112, 120, 124]
        np.testing.assert_array_equal(xy, g[got - 100])

    def test_spacing_rule_takes_every_anchor_that_fits(self):
        x = np.arange(101.0)
        pts = np.stack([x, np.zeros_like(x)], 1)
        cnt = np.ones(101, dtype=int)
        cnt[0] = 2
        got, xy = choose_anchors(np.arange(101), pts, cnt, min_spacing=25.0)
        assert got.tolist() == [0, 25, 50, 75, 100]
        # maximal: every other candidate is closer than the spacing to a chosen anchor
        rest = np.setdiff1d(np.arange(101), got)
        assert np.abs(x[rest, None] - xy[None, :, 0]).min(1).max() < 25.0

    def test_min_sightings_and_missing_positions_exclude(self):
        pts = np.array([[0.0, 0], [50, 0], [100, 0], [200, 0]])
        cnt = np.array([10, 5, 1, 7])
        pts_nan = pts.copy()
        pts_nan[3] = np.nan
        got, _ = choose_anchors([1, 2, 3, 4], pts_nan, cnt, n_anchors=2, min_sightings=2)
        assert got.tolist() == [1, 2]
        got, _ = choose_anchors([1, 2, 3, 4], pts, None, n_anchors=2)
        assert got.tolist() == [1, 4]  # equal counts: the smallest id first, then farthest

    def test_two_approximation_of_the_best_spacing(self):
        rng = np.random.default_rng(0)
        from itertools import combinations

        for _ in range(20):
            pts = rng.uniform(0, 100, size=(9, 2))
            best = max(_min_pairwise(pts[list(c)]) for c in combinations(range(9), 4))
            _, xy = choose_anchors(np.arange(9), pts, rng.integers(1, 5, 9), n_anchors=4)
            assert _min_pairwise(xy) >= 0.5 * best - 1e-12

    def test_deterministic_and_spacing_respected(self):
        rng = np.random.default_rng(1)
        pts = rng.uniform(0, 300, size=(150, 2))
        cnt = rng.integers(1, 60, 150)
        a = choose_anchors(np.arange(150) * 3, pts, cnt, n_anchors=16, min_spacing=40.0)
        b = choose_anchors(np.arange(150) * 3, pts, cnt, n_anchors=16, min_spacing=40.0)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert np.all(np.diff(a[0]) > 0) and _min_pairwise(a[1]) >= 40.0

    @pytest.mark.parametrize("kwargs, match", [
        (dict(n_anchors=6, min_spacing=30.0), "only 3 anchors fit at least 30 m"),  # 0, 90, 40
        (dict(n_anchors=0), "n_anchors"),
        (dict(n_anchors=2.5), "n_anchors"),
        (dict(), "min_spacing"),
        (dict(n_anchors=2, min_spacing=-1.0), "min_spacing"),
        (dict(n_anchors=2, min_sightings=0), "min_sightings"),
        (dict(n_anchors=20), "only 10 landmarks"),
    ])
    def test_bad_requests(self, kwargs, match):
        pts = np.stack([np.arange(10) * 10.0, np.zeros(10)], 1)
        with pytest.raises(ValueError, match=match):
            choose_anchors(np.arange(10), pts, np.ones(10, dtype=int), **kwargs)

    def test_bad_inputs(self):
        pts = np.zeros((3, 2))
        with pytest.raises(ValueError, match="shape"):
            choose_anchors([1, 2, 3], np.zeros((2, 2)), n_anchors=1)
        with pytest.raises(ValueError, match="distinct"):
            choose_anchors([1, 1, 2], pts, n_anchors=1)
        with pytest.raises(ValueError, match="integer"):
            choose_anchors([1.0, 2.0, 3.0], pts, n_anchors=1)
        with pytest.raises(ValueError, match="sightings"):
            choose_anchors([1, 2, 3], pts, [1, 2], n_anchors=1)


def test_sighting_counts(victoria):
    ids, counts = sighting_counts(victoria)
    assert counts.sum() == victoria.n_measurements and ids.size == VICTORIA_LANDMARKS
    assert counts[ids == 249][0] == np.sum(victoria.meas_ids == 249)


class TestVictoriaGivenAnchors:
    def test_given_ids_and_positions_are_a_priori(self, tmp_path):
        p = _write(tmp_path, HEAD)
        base = victoria_park(p, n_anchors=0)
        ids, _ = sighting_counts(base)
        assert ids.size >= 2
        pick = ids[[1, 0]]  # deliberately not sorted
        xy = np.array([[1.0, 2.0], [3.0, 4.0]])
        ds = victoria_park(p, anchor_ids=pick, anchor_positions=xy)
        np.testing.assert_array_equal(ds.anchor_ids, ids[:2])
        np.testing.assert_array_equal(ds.anchor_positions, xy[::-1])  # follows the sort
        assert ds.meta["anchors"] == "known a priori" and "given" in ds.meta["anchor_rule"]
        np.testing.assert_array_equal(ds.meas_z, base.meas_z)
        joint = victoria_park(p, anchor_ids=pick)
        assert joint.anchor_positions is None and joint.meta["anchors"] == "joint (estimated)"
        np.testing.assert_array_equal(joint.anchor_ids, ids[:2])

    @pytest.mark.parametrize("kwargs, match", [
        (dict(anchor_positions=[[0.0, 0.0]]), "needs anchor_ids"),
        (dict(anchor_ids=[424242]), "424242"),
        (dict(anchor_ids="first"), "integer ids"),
        (dict(anchor_ids=[9, 9]), "repeat"),
        (dict(anchor_ids=[9], n_anchors=3), "n_anchors"),
        (dict(anchor_ids=[9], anchor_positions=[[0.0, 0.0], [1.0, 1.0]]), "shape"),
        (dict(anchor_ids=[9], anchor_positions=[[np.nan, 0.0]]), "finite"),
        (dict(n_anchors=-1), "n_anchors"),
    ])
    def test_bad_options(self, tmp_path, kwargs, match):
        with pytest.raises(ValueError, match=match):
            victoria_park(_write(tmp_path, HEAD), **kwargs)

    def test_anchors_from_a_reference_map_of_the_full_run(self, victoria):
        """The intended use: anchors chosen from a reference map with sighting counts.
        Here the reference is the mean dead-reckoned projection (the batch solution is the
        real reference, computed by the experiment that uses this)."""
        ids, counts = sighting_counts(victoria)
        dr = dead_reckoning(victoria.initial_pose, victoria.odometry)
        t = np.repeat(np.arange(1, victoria.n_steps + 1), np.diff(victoria.meas_offsets))
        p, z = dr[t], victoria.meas_z
        proj = p[:, :2] + z[:, :1] * np.stack([np.cos(p[:, 2] + z[:, 1]),
                                                np.sin(p[:, 2] + z[:, 1])], 1)
        ref = np.array([proj[victoria.meas_ids == i].mean(0) for i in ids])
        for K in (4, 8, 16, 32):
            a_ids, a_xy = choose_anchors(ids, ref, counts, n_anchors=K, min_sightings=5)
            assert a_ids.size == K and counts[np.isin(ids, a_ids)].min() >= 5
            ds = victoria_park(anchor_ids=a_ids, anchor_positions=a_xy)
            np.testing.assert_array_equal(ds.anchor_ids, a_ids)
            np.testing.assert_array_equal(ds.anchor_positions, a_xy)


def test_victoria_domain_holds_any_rotation_of_the_dead_reckoned_path():
    """The default domain is the square about the start that holds the dead-reckoned path
    and the projected sightings under any rotation about the start (the odometry's drift is
    mostly a rotation); the bounding box does not."""
    from compare.data.datasets import victoria_park

    ds = victoria_park()
    box = victoria_park(domain="box")
    g, b = ds.domain, box.domain
    assert g.x_min <= b.x_min and g.y_min <= b.y_min and g.x_max >= b.x_max and \
        g.y_max >= b.y_max
    pts = np.array([[0.0, 226.0], [200.0, 240.0]])  # where the batch trajectory goes
    assert np.all(g.contains(pts)) and not np.all(b.contains(pts))
    with pytest.raises(ValueError, match="domain must be"):
        victoria_park(domain="disc")
