"""Simulation: the paper's section 3 scenario and the scalable generator.

The checks compare the generated data with the generative model it claims:
exact integration of eq. 17 (against an independent RK4 integration), the
odometry covariance against a Monte Carlo of the truth, the measurement noise
against its stated sigma, visibility against a brute-force computation.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from compare.data.simulate import (
    PAPER_LANDMARKS,
    PAPER_THREE_ANCHORS,
    SCALING_FAMILIES,
    TRAJECTORIES,
    PaperScenarioConfig,
    ScalingConfig,
    arc_increment,
    arc_increment_jacobian,
    paper_scenario,
    scaling_family,
    scaling_scenario,
)
from hybrid.data import Dataset, Grid, SensorKind
from hybrid.models import between, range_bearing, range_only, wrap_angle

ARRAY_FIELDS = [f.name for f in dataclasses.fields(Dataset)
                if f.name not in ("name", "sensor", "domain", "max_range", "meta")]


def assert_identical(a: Dataset, b: Dataset) -> None:
    """Every field equal, arrays bit for bit."""
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
        else:
            assert x.dtype == y.dtype, name
            assert np.array_equal(x, y), name
    assert (a.name, a.sensor, a.domain, a.max_range, a.meta) == \
        (b.name, b.sensor, b.domain, b.max_range, b.meta)


def rk4_unicycle(pose: np.ndarray, v: float, omega: float, dt: float, n: int = 2000):
    """Independent fine RK4 integration of xdot = v cos phi, ydot = v sin phi, phidot = omega."""
    def f(p):
        return np.array([v * math.cos(p[2]), v * math.sin(p[2]), omega])
    h = dt / n
    p = np.array(pose, dtype=float)
    for _ in range(n):
        k1 = f(p)
        k2 = f(p + 0.5 * h * k1)
        k3 = f(p + 0.5 * h * k2)
        k4 = f(p + h * k3)
        p = p + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


def brute_force_visible(poses, landmarks, max_range, min_range=0.0, fov=2 * math.pi):
    """Visibility mask, shape (T, M), by direct computation over all pairs."""
    d = landmarks[None, :, :] - poses[:, None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    vis = (r <= max_range) & (r >= min_range)
    if fov < 2 * math.pi:
        b = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2])
        vis &= np.abs(b) <= 0.5 * fov
    return vis


def measured_mask(ds: Dataset) -> np.ndarray:
    """(T, L) mask of which landmark rows each step measured."""
    mask = np.zeros((ds.n_steps, len(ds.landmark_ids)), dtype=bool)
    steps = np.repeat(np.arange(ds.n_steps), np.diff(ds.meas_offsets))
    rows = np.searchsorted(ds.landmark_ids, ds.meas_ids)
    assert not np.any(np.bincount(steps * len(ds.landmark_ids) + rows) > 1), "duplicate"
    mask[steps, rows] = True
    return mask


# ============================================================================ paper
@pytest.fixture(scope="module")
def paper() -> Dataset:
    return paper_scenario(rng=np.random.default_rng(20260101))


class TestArc:
    @pytest.mark.parametrize("v, omega", [(1.0, 0.25), (2.0, -1.3), (0.7, 0.0), (1.0, 1e-9),
                                          (3.0, 5.0)])
    def test_arc_is_exact_solution_of_the_unicycle(self, v, omega):
        dt = 0.4
        start = np.array([0.3, -1.2, 0.8])
        end = rk4_unicycle(start, v, omega, dt)
        inc = arc_increment(v, omega, dt)
        np.testing.assert_allclose(between(start, end), inc, atol=1e-11)

    def test_paper_increment_solves_eq17(self):
        cfg = PaperScenarioConfig()
        for V in (0.6, 1.0, 1.4):
            start = np.array([1.0, 5.0, -np.pi / 2])
            end = rk4_unicycle(start, V, V / cfg.radius, cfg.dt)
            np.testing.assert_allclose(between(start, end), cfg.odometry_increment(V),
                                       atol=1e-12)

    def test_jacobian_matches_central_differences(self):
        cfg = PaperScenarioConfig()
        h = 1e-6
        for V in (0.5, 1.0, 2.0):
            num = (cfg.odometry_increment(V + h) - cfg.odometry_increment(V - h)) / (2 * h)
            np.testing.assert_allclose(arc_increment_jacobian(V, cfg.radius, cfg.dt), num,
                                       rtol=1e-7, atol=1e-12)


class TestPaperScenario:
    def test_layout_matches_the_paper(self, paper):
        assert paper.domain == Grid(0, 0, 10, 10, 20, 20)
        assert paper.sensor is SensorKind.RANGE_BEARING
        np.testing.assert_array_equal(paper.landmark_ids, np.arange(13))
        np.testing.assert_array_equal(paper.anchor_ids, [0])
        np.testing.assert_array_equal(paper.true_landmarks[0], [5.0, 5.0])
        np.testing.assert_array_equal(paper.anchor_positions, [[5.0, 5.0]])
        np.testing.assert_array_equal(paper.initial_pose, [1.0, 5.0, -np.pi / 2])
        np.testing.assert_array_equal(paper.true_poses[0], paper.initial_pose)
        cfg = PaperScenarioConfig()
        assert paper.n_steps == cfg.run_steps == math.ceil(4 * 2 * np.pi * 4 / 0.1)
        np.testing.assert_allclose(paper.times, np.arange(paper.n_steps + 1) * 0.1)
        assert paper.max_range == 6.0

    def test_true_path_stays_on_the_circle(self, paper):
        xy = paper.true_poses[:, :2]
        radius = np.hypot(xy[:, 0] - 5, xy[:, 1] - 5)
        assert np.abs(radius - 4.0).max() < 1e-9
        # heading is tangent, counter-clockwise: phi = polar angle + pi/2
        polar = np.arctan2(xy[:, 1] - 5, xy[:, 0] - 5)
        assert np.abs(wrap_angle(paper.true_poses[:, 2] - polar - np.pi / 2)).max() < 1e-9
        # it moves counter-clockwise and drives about four laps
        laps = np.sum(wrap_angle(np.diff(polar))) / (2 * np.pi)
        assert 3.8 < laps < 4.2

    def test_odometry_is_the_commanded_arc_with_induced_covariance(self, paper):
        cfg = PaperScenarioConfig()
        a = cfg.u * cfg.dt / cfg.radius
        expected = [cfg.radius * np.sin(a), cfg.radius * (1 - np.cos(a)), a]
        np.testing.assert_allclose(paper.odometry, np.tile(expected, (paper.n_steps, 1)),
                                   rtol=0, atol=1e-15)
        h = 1e-6
        J = (cfg.odometry_increment(cfg.u + h) - cfg.odometry_increment(cfg.u - h)) / (2 * h)
        cov = cfg.sigma_v**2 * np.outer(J, J) + cfg.odometry_cov_floor * np.eye(3)
        np.testing.assert_allclose(paper.odometry_cov, np.tile(cov, (paper.n_steps, 1, 1)),
                                   rtol=1e-8, atol=1e-18)
        eig = np.linalg.eigvalsh(paper.odometry_cov[0] - cfg.odometry_cov_floor * np.eye(3))
        assert abs(eig[0]) < 1e-18 and abs(eig[1]) < 1e-18  # rank one before the floor
        assert np.linalg.eigvalsh(paper.odometry_cov[0])[0] >= 0.99 * cfg.odometry_cov_floor

    def test_monte_carlo_of_true_increments_matches_stated_covariance(self):
        # 400 laps (100,000 one-step truths); a tiny range keeps the run free of measurements
        cfg = PaperScenarioConfig(n_laps=400.0, max_range=0.01)
        ds = paper_scenario(cfg, rng=np.random.default_rng(7))
        assert ds.n_measurements == 0
        inc = between(ds.true_poses[:-1], ds.true_poses[1:])
        n = inc.shape[0]
        assert n > 100_000
        res = inc - ds.odometry
        S = np.cov(res, rowvar=False)
        Sigma = ds.odometry_cov[0]
        # Wishart standard error of each sample-covariance entry, plus the floor and the
        # second-order curvature term (both well below 1e-8)
        se = np.sqrt((np.outer(np.diag(Sigma), np.diag(Sigma)) + Sigma**2) / n)
        assert np.all(np.abs(S - Sigma) <= 5 * se + 2 * cfg.odometry_cov_floor)
        # the variance along J, sigma_v^2 |J|^2, to the chi-square sd sqrt(2 / n)
        J = arc_increment_jacobian(cfg.u, cfg.radius, cfg.dt)
        along = res @ (J / np.linalg.norm(J))
        ratio = along.var() / (cfg.sigma_v**2 * J @ J)
        assert abs(ratio - 1) < 4.5 * np.sqrt(2 / n)
        stated = (J / np.linalg.norm(J)) @ Sigma @ (J / np.linalg.norm(J))
        assert abs(along.var() / stated - 1) < 4.5 * np.sqrt(2 / n) + 1e-3
        # heading and along-track increments are unbiased (dphi is linear in V)
        assert abs(res[:, 2].mean()) < 5 * np.sqrt(Sigma[2, 2] / n)
        assert abs(res[:, 0].mean()) < 5 * np.sqrt(Sigma[0, 0] / n)
        # the lateral offset has a second-order bias, covered by the floor's spread
        assert abs(res[:, 1].mean()) < np.sqrt(cfg.odometry_cov_floor)
        # the spread orthogonal to J is below the floor: the covariance is rank one + floor
        basis = np.linalg.svd(J[None, :])[2][1:]  # orthonormal complement of J
        orth = res @ basis.T
        assert np.var(orth, axis=0).max() < cfg.odometry_cov_floor

    def test_measurements_are_h_plus_stated_noise(self, paper):
        steps = np.repeat(np.arange(paper.n_steps), np.diff(paper.meas_offsets))
        pose = paper.true_poses[steps + 1]  # measurements of step t are taken at pose t + 1
        h = range_bearing(pose, paper.true_landmark(paper.meas_ids))
        res = paper.meas_z - h
        res[:, 1] = wrap_angle(res[:, 1])
        cfg = PaperScenarioConfig()
        n = res.shape[0]
        for k, sigma in enumerate((cfg.sigma_range, cfg.sigma_bearing)):
            assert abs(res[:, k].mean()) < 4.5 * sigma / np.sqrt(n)  # z-test on the mean
            ratio = res[:, k].var() / sigma**2  # variance: sd of the ratio is sqrt(2/n)
            assert abs(ratio - 1) < 4.5 * np.sqrt(2 / n)
        np.testing.assert_array_equal(paper.meas_cov,
                                      np.tile(np.diag([cfg.sigma_range**2,
                                                       cfg.sigma_bearing**2]), (n, 1, 1)))
        assert np.all(np.abs(paper.meas_z[:, 1]) <= np.pi)

    def test_every_landmark_in_range_is_measured_and_only_those(self, paper):
        vis = brute_force_visible(paper.true_poses[1:], paper.true_landmarks, 6.0)
        np.testing.assert_array_equal(measured_mask(paper), vis)
        assert vis.any(axis=0).all()  # every landmark is within range at some step
        assert vis[:, 0].all()  # the anchor is always in view

    def test_landmarks_off_cell_boundaries_and_spread(self, paper):
        lm = paper.true_landmarks[1:]
        assert lm.shape == (12, 2)
        off = np.mod(lm, 0.5)
        assert np.all(np.minimum(off, 0.5 - off) >= 0.15)
        assert np.all((lm > 0) & (lm < 10))
        d = np.hypot(*(lm[:, None] - lm[None]).transpose(2, 0, 1))
        assert d[np.triu_indices(12, 1)].min() > 1.0
        quadrants = set(map(tuple, (lm > 5).astype(int)))
        assert len(quadrants) == 4

    def test_three_anchor_and_unknown_anchor_variants(self):
        rng = np.random.default_rng(3)
        ds = paper_scenario(PaperScenarioConfig(n_anchors=3), rng=rng)
        np.testing.assert_array_equal(ds.anchor_ids, PAPER_THREE_ANCHORS)
        np.testing.assert_array_equal(ds.anchor_positions,
                                      np.asarray(PAPER_LANDMARKS)[list(PAPER_THREE_ANCHORS)])
        # at least two anchors are always in view: rotation about one anchor is observable
        vis = measured_mask(ds)[:, list(PAPER_THREE_ANCHORS)]
        assert vis.sum(axis=1).min() >= 2
        ds = paper_scenario(PaperScenarioConfig(anchors_known=False), rng=rng)
        assert ds.anchor_positions is None
        assert ds.info.anchor_positions is None

    def test_deterministic_per_seed(self):
        a = paper_scenario(rng=np.random.default_rng(11))
        b = paper_scenario(rng=np.random.default_rng(11))
        assert_identical(a, b)
        c = paper_scenario(rng=np.random.default_rng(12))
        assert not np.array_equal(a.meas_z, c.meas_z)
        assert not np.array_equal(a.true_poses, c.true_poses)

    def test_meta_holds_json_scalars(self, paper):
        meta = json.loads(json.dumps(paper.meta))
        assert meta == paper.meta
        assert all(v is None or isinstance(v, str | int | float | bool) for v in meta.values())
        cfg = PaperScenarioConfig()
        for f in dataclasses.fields(cfg):
            assert f.name in meta
        assert meta["sigma_v"] == cfg.sigma_v and meta["n_steps_run"] == paper.n_steps
        assert json.loads(meta["landmarks"]) == [list(p) for p in PAPER_LANDMARKS]

    def test_n_steps_replaces_laps(self):
        ds = paper_scenario(PaperScenarioConfig(n_steps=300), rng=np.random.default_rng(0))
        assert ds.n_steps == 300 and ds.meta["n_steps"] == 300
        full = paper_scenario(rng=np.random.default_rng(0))
        # the same noise streams: a shorter run is a prefix of the full one
        np.testing.assert_array_equal(ds.true_poses, full.true_poses[:301])

    def test_fov_restricts_measurements(self):
        ds = paper_scenario(PaperScenarioConfig(fov=np.pi / 2, n_laps=1),
                            rng=np.random.default_rng(0))
        vis = brute_force_visible(ds.true_poses[1:], ds.true_landmarks, 6.0, fov=np.pi / 2)
        np.testing.assert_array_equal(measured_mask(ds), vis)

    @pytest.mark.parametrize("kwargs", [
        dict(dt=0.0), dict(u=-1.0), dict(sigma_v=0.0), dict(sigma_range=-0.1),
        dict(sigma_bearing=float("nan")), dict(max_range=0.0), dict(n_anchors=2),
        dict(odometry_cov_floor=0.0), dict(landmarks=((5.0, 5.0),), n_anchors=3),
        dict(landmarks=((11.0, 5.0),)), dict(radius=6.0), dict(fov=7.0),
        dict(landmarks=((5.0, 5.0), (1.0, 5.0))), dict(n_steps=-3), dict(n_steps=2.5),
    ])
    def test_config_validation(self, kwargs):
        with pytest.raises(ValueError):
            PaperScenarioConfig(**kwargs)


# ============================================================================ scaling
def small(**kw) -> ScalingConfig:
    base = dict(n_landmarks=400, side=40.0, n_anchors=4, n_steps=300)
    base.update(kw)
    return ScalingConfig(**base)


class TestScalingScenario:
    def test_counts_ids_and_anchors(self):
        cfg = small()
        ds = scaling_scenario(cfg, rng=np.random.default_rng(0))
        np.testing.assert_array_equal(ds.landmark_ids, np.arange(400))
        assert ds.true_landmarks.shape == (400, 2)
        assert ds.n_steps == 300 and ds.true_poses.shape == (301, 3)
        np.testing.assert_array_equal(ds.anchor_ids, np.arange(4))
        np.testing.assert_array_equal(ds.anchor_positions, ds.true_landmarks[:4])
        assert ds.domain == Grid(0, 0, 40, 40, 80, 80)
        np.testing.assert_array_equal(ds.odometry_cov, np.tile(cfg.odometry_covariance,
                                                               (300, 1, 1)))
        np.testing.assert_allclose(ds.times, np.arange(301) * cfg.dt)

    def test_landmarks_keep_the_margin_from_cell_boundaries(self):
        cfg = small(n_landmarks=5000, boundary_margin=0.12)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(1))
        off = np.mod(ds.true_landmarks, cfg.cell_size)
        assert np.all(np.minimum(off, cfg.cell_size - off) >= cfg.boundary_margin)
        assert np.all((ds.true_landmarks > 0) & (ds.true_landmarks < cfg.side))
        # uniform over the domain: each quarter holds a quarter of the landmarks
        q = np.bincount(((ds.true_landmarks > 20) @ [1, 2]), minlength=4) / 5000
        assert np.all(np.abs(q - 0.25) < 5 * np.sqrt(0.25 * 0.75 / 5000))

    @pytest.mark.parametrize("trajectory", TRAJECTORIES)
    @pytest.mark.parametrize("fov", [2 * np.pi, np.pi / 2])
    def test_visibility_matches_brute_force(self, trajectory, fov):
        cfg = small(trajectory=trajectory, fov=fov, min_range=0.5)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(2))
        vis = brute_force_visible(ds.true_poses[1:], ds.true_landmarks, cfg.max_range,
                                  cfg.min_range, fov)
        np.testing.assert_array_equal(measured_mask(ds), vis)
        assert vis.sum() > 100
        if fov < 2 * np.pi:  # landmarks within range but outside the cone exist, unmeasured
            in_range = brute_force_visible(ds.true_poses[1:], ds.true_landmarks, cfg.max_range,
                                           cfg.min_range)
            assert (in_range & ~vis).sum() > 100

    def test_max_per_step_keeps_the_closest(self):
        cfg = small(n_landmarks=3000, max_per_step=5)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(4))
        counts = np.diff(ds.meas_offsets)
        assert counts.max() == 5
        full = scaling_scenario(dataclasses.replace(cfg, max_per_step=None),
                                rng=np.random.default_rng(4))
        np.testing.assert_array_equal(full.true_poses, ds.true_poses)
        for t in range(0, ds.n_steps, 37):
            a, b = full.meas_offsets[t], full.meas_offsets[t + 1]
            ids = full.meas_ids[a:b]
            true_r = np.hypot(*(full.true_landmark(ids) - full.true_poses[t + 1, :2]).T)
            want = np.sort(ids[np.argsort(true_r, kind="stable")[:5]])
            got = ds.meas_ids[ds.meas_offsets[t]:ds.meas_offsets[t + 1]]
            np.testing.assert_array_equal(got, want)

    def test_true_increments_are_commanded_plus_Q_noise(self):
        cfg = small(n_steps=20000, n_landmarks=10)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(5))
        res = between(ds.true_poses[:-1], ds.true_poses[1:]) - ds.odometry
        res[:, 2] = wrap_angle(res[:, 2])
        n = res.shape[0]
        Q = cfg.odometry_covariance
        assert np.all(np.abs(res.mean(axis=0)) < 5 * np.sqrt(np.diag(Q) / n))
        S = np.cov(res, rowvar=False)
        se = np.sqrt((np.outer(np.diag(Q), np.diag(Q)) + Q**2) / n)
        assert np.all(np.abs(S - Q) <= 5 * se)

    def test_commanded_increments_are_unicycle_arcs(self):
        cfg = small()
        ds = scaling_scenario(cfg, rng=np.random.default_rng(6))
        omega = ds.odometry[:, 2] / cfg.dt
        np.testing.assert_allclose(ds.odometry, arc_increment(cfg.speed, omega, cfg.dt),
                                   atol=1e-14)
        assert np.abs(omega).max() <= cfg.speed / cfg.min_turn_radius + 1e-12

    def test_measurement_noise_range_bearing_and_range_only(self):
        for sensor in ("range_bearing", "range_only"):
            cfg = small(sensor=sensor, n_landmarks=2000)
            ds = scaling_scenario(cfg, rng=np.random.default_rng(7))
            steps = np.repeat(np.arange(ds.n_steps), np.diff(ds.meas_offsets))
            pose, lm = ds.true_poses[steps + 1], ds.true_landmark(ds.meas_ids)
            if sensor == "range_bearing":
                res = ds.meas_z - range_bearing(pose, lm)
                res[:, 1] = wrap_angle(res[:, 1])
                sigmas = (cfg.sigma_range, cfg.sigma_bearing)
            else:
                assert ds.sensor is SensorKind.RANGE_ONLY and ds.meas_z.shape[1] == 1
                res = ds.meas_z - range_only(pose, lm)
                sigmas = (cfg.sigma_range,)
            n = res.shape[0]
            assert n > 2000
            for k, s in enumerate(sigmas):
                assert abs(res[:, k].mean()) < 4.5 * s / np.sqrt(n)
                assert abs(res[:, k].var() / s**2 - 1) < 4.5 * np.sqrt(2 / n)
            true_r = np.hypot(*(lm - pose[:, :2]).T)
            assert true_r.min() >= cfg.min_range and true_r.max() <= cfg.max_range

    @pytest.mark.parametrize("layout", ["lattice", "farthest"])
    def test_anchors_are_spread(self, layout):
        cfg = ScalingConfig(n_landmarks=2000, n_anchors=9, anchor_layout=layout)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(8))
        a = ds.true_landmark(ds.anchor_ids)
        d = np.hypot(*(a[:, None] - a[None]).transpose(2, 0, 1))[np.triu_indices(9, 1)]
        if layout == "lattice":  # a 3 x 3 lattice of pitch L/3, snapped to cell centres
            assert d.min() >= cfg.side / 3 - cfg.cell_size * np.sqrt(2)
        else:
            # farthest-point sampling is a 2-approximation of the best dispersion, which
            # for 9 points in the (about 100 x 100) visited square is L/2
            assert d.min() >= cfg.side / 4 * 0.95
            seen = np.unique(ds.meas_ids)
            assert np.isin(ds.anchor_ids, seen).all()
        off = np.mod(a, cfg.cell_size)
        assert np.all(np.minimum(off, cfg.cell_size - off) >= cfg.boundary_margin)

    def test_lawnmower_covers_the_domain_and_circle_is_a_circle(self):
        ds = scaling_scenario(ScalingConfig(n_landmarks=3000), rng=np.random.default_rng(9))
        seen = np.unique(ds.meas_ids)
        assert seen.size / 3000 > 0.97
        cfg = ScalingConfig(trajectory="circle", n_landmarks=100)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(9))
        r = np.hypot(*(ds.true_poses[:, :2] - 50).T)
        assert np.abs(r - 35).max() < 1.5
        np.testing.assert_allclose(ds.true_poses[-1, :2], ds.true_poses[0, :2],
                                   atol=cfg.waypoint_tolerance + cfg.speed * cfg.dt)
        assert 0.9 < ds.n_steps * cfg.speed * cfg.dt / (2 * np.pi * 35) < 1.05

    def test_lawnmower_repeats_lanes_without_leaving_the_domain(self):
        """Beyond one pass the lanes are driven again in reverse order (each in its own
        direction), never by a U-turn back along the last lane, which overshoots the edge."""
        cfg = small(n_steps=None, n_passes=2.5, lane_spacing=8.0)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(14))
        one = scaling_scenario(dataclasses.replace(cfg, n_passes=1.0),
                               rng=np.random.default_rng(14))
        np.testing.assert_array_equal(ds.true_poses[:one.n_steps + 1], one.true_poses)
        assert 2.1 * one.n_steps < ds.n_steps < 2.7 * one.n_steps  # 22 of 9-leg passes
        xy = ds.true_poses[:, :2]
        assert np.all((xy > 0) & (xy < cfg.side))
        # the lane being driven (nearest lane ordinate) ping-pongs 0..4, 3..0, 1..3
        lanes = cfg.lane_ys()
        lane = np.abs(xy[:, 1, None] - lanes[None]).argmin(1)
        runs = lane[np.r_[True, np.diff(lane) != 0]]
        assert runs.tolist() == [0, 1, 2, 3, 4, 3, 2, 1, 0, 1, 2, 3]
        with pytest.raises(ValueError, match="n_passes"):
            small(n_passes=0.5)

    def test_deterministic_and_trajectory_independent_of_map(self):
        for traj in TRAJECTORIES:
            cfg = small(trajectory=traj, n_steps=None)
            a = scaling_scenario(cfg, rng=np.random.default_rng(10))
            b = scaling_scenario(cfg, rng=np.random.default_rng(10))
            assert_identical(a, b)
            c = scaling_scenario(dataclasses.replace(cfg, n_landmarks=50),
                                 rng=np.random.default_rng(10))
            np.testing.assert_array_equal(a.true_poses, c.true_poses)
            np.testing.assert_array_equal(a.odometry, c.odometry)
            d = scaling_scenario(cfg, rng=np.random.default_rng(11))
            assert not np.array_equal(a.true_landmarks, d.true_landmarks)

    def test_meta_is_json(self):
        ds = scaling_scenario(small(), rng=np.random.default_rng(0))
        assert json.loads(json.dumps(ds.meta)) == ds.meta
        assert ds.meta["n_landmarks"] == 400 and ds.meta["n_steps_run"] == 300

    @pytest.mark.parametrize("kwargs", [
        dict(n_landmarks=0), dict(n_anchors=500), dict(side=40.3), dict(dt=0.0),
        dict(boundary_margin=0.25), dict(trajectory="spiral"), dict(sensor="lidar"),
        dict(odometry_sigma=(0.1, 0.0, 0.1)), dict(heading_gain=3.0),
        dict(waypoint_tolerance=1.0), dict(min_range=7.0), dict(max_per_step=0),
        dict(anchor_layout="random"), dict(n_steps=-1), dict(circle_radius=30.0),
        dict(fov=7.0), dict(sigma_range=0.0), dict(n_waypoints=1),
    ])
    def test_config_validation(self, kwargs):
        with pytest.raises(ValueError):
            small(**kwargs)


class TestScalingFamilies:
    def test_unknown_family_names_the_allowed_ones(self):
        with pytest.raises(ValueError, match="coverage.*density.*domain_k9"):
            scaling_family("area", 1000)
        with pytest.raises(ValueError, match="n_landmarks"):
            scaling_family("coverage", 1000, n_landmarks=5)
        with pytest.raises(ValueError, match="side"):
            scaling_family("coverage", 1000, side=30.0)
        with pytest.raises(ValueError, match="n_anchors"):
            scaling_family("density", 1000, n_anchors=4)
        with pytest.raises(ValueError, match="side"):
            scaling_family("domain_k9", 1000, side=30.0)
        with pytest.raises(ValueError, match="unknown ScalingConfig fields"):
            scaling_family("coverage", 1000, anchor_spacng=5.0)
        assert SCALING_FAMILIES == ("coverage", "density", "domain_k9")

    def test_old_domain_name_points_to_the_replacements(self):
        with pytest.raises(ValueError, match="'coverage'.*'domain_k9'"):
            scaling_family("domain", 1000)

    def test_sides(self):
        assert scaling_family("domain_k9", 1000).side == 100.0
        assert scaling_family("domain_k9", 4000).side == 200.0
        assert scaling_family("domain_k9", 16000).side == 400.0
        assert scaling_family("coverage", 1000).side == 100.0
        assert scaling_family("coverage", 4000).side == 200.0
        assert scaling_family("coverage", 10_000).side == 316.0  # sqrt(1e5) in 0.5 m cells
        assert scaling_family("density", 16000).side == 100.0
        assert scaling_family("density", 300, side=30.0).side == 30.0
        cfg = scaling_family("domain_k9", 2500, trajectory="circle", n_anchors=4)
        assert cfg.trajectory == "circle" and cfg.n_anchors == 4
        assert cfg.side % cfg.cell_size == 0
        assert abs(cfg.density - 0.1) < 0.001

    def test_legacy_family_is_the_old_domain_family(self):
        cfg = scaling_family("domain_k9", 2000)
        assert cfg.n_landmarks == 2000 and cfg.n_anchors == 9
        assert cfg.anchor_layout == "lattice" and cfg.lane_spacing is None
        assert cfg.family == "domain_k9"
        assert dataclasses.replace(cfg, family="") == dataclasses.replace(
            ScalingConfig(), n_landmarks=2000, side=cfg.side)

    def test_per_step_load_bounded_in_coverage_family_and_proportional_in_density(self):
        mean = {}
        for fam in ("coverage", "density", "domain_k9"):
            for M in (1000, 16000):
                cfg = scaling_family(fam, M)
                ds = scaling_scenario(cfg, rng=np.random.default_rng(12))
                n_mapped = len(ds.landmark_ids) - len(ds.anchor_ids)
                assert n_mapped == (M - 9 if fam == "domain_k9" else M)
                mean[fam, M] = ds.n_measurements / ds.n_steps
        assert 0.5 < mean["coverage", 16000] / mean["coverage", 1000] < 2.0
        assert 0.5 < mean["domain_k9", 16000] / mean["domain_k9", 1000] < 2.0
        # the density family's anchors are fixed in number: only the mapped part grows
        assert 0.8 * 16 < mean["density", 16000] / mean["density", 1000] < 1.15 * 16

    def test_hundred_thousand_landmarks(self):
        t0 = time.perf_counter()
        cfg = scaling_family("density", 100_000)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(13))
        elapsed = time.perf_counter() - t0
        print(f"100,000-landmark density-family dataset: {elapsed:.2f} s, "
              f"{ds.n_steps} steps, {ds.n_measurements} measurements")
        K = cfg.n_anchors  # the anchors come on top of the 100,000 mapped landmarks
        assert len(ds.landmark_ids) == 100_000 + K and ds.true_landmarks.shape == (100_000 + K, 2)
        assert ds.n_measurements > 1_000_000  # about 1,100 in view per step
        off = np.mod(ds.true_landmarks, cfg.cell_size)
        assert np.all(np.minimum(off, cfg.cell_size - off) >= cfg.boundary_margin)
        assert np.unique(ds.meas_ids).size == 100_000 + K  # the lawnmower covers the domain
