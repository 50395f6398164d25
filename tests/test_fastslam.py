"""FastSLAM 1.0: proposal and weights against the generative model, exact agreement with
EKF-SLAM when the pose is known, resampling, accuracy against EKF-SLAM on the paper
scenario, invariants and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.ekf_slam import EKFSLAM, EKFSLAMConfig
from baselines.fastslam import FastSLAM, FastSLAMConfig, psd_factor, systematic_resample
from hybrid.data import DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError, EstimationError
from hybrid.models import compose, range_bearing, wrap_angle
from hybrid.ranging import RangingConfig
from tests._hyp import examples
from tests._simdata import circle_dataset

RB, RO = SensorKind.RANGE_BEARING, SensorKind.RANGE_ONLY


def _step(index, u, Q, ids, z, R):
    return Step(index=index, odometry=np.asarray(u, float), odometry_cov=np.asarray(Q, float),
                landmark_ids=np.asarray(ids, dtype=np.int64), z=np.asarray(z, float),
                z_cov=np.asarray(R, float))


def _run(ds, seed=0, config=None, n=None):
    f = FastSLAM(ds.info, config, rng=np.random.default_rng(seed))
    for step in ds.steps(0, n):
        f.step(step)
    return f


def _state(f):
    est = f.landmarks()
    return [f.particle_poses(), f.weights(), f._mu.copy(), f._Sig.copy(), est.ids, est.mean,
            est.cov, f.pose().mean, f.pose().cov, dict(f.stats()),
            f.rng.bit_generator.state]


def _assert_same(a, b):
    for x, y in zip(a[:-2], b[:-2], strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[-2] == b[-2] and a[-1] == b[-1]


def _info(sensor, L=3, anchors=None, pose=(0.0, 0.0, 0.0), cov=None):
    return DatasetInfo(sensor=sensor, initial_pose=np.asarray(pose, float),
                       initial_cov=np.zeros((3, 3)) if cov is None else np.asarray(cov),
                       landmark_ids=np.arange(L, dtype=np.int64),
                       anchor_ids=np.arange(0 if anchors is None else len(anchors),
                                            dtype=np.int64),
                       anchor_positions=None if anchors is None else np.asarray(anchors, float),
                       domain=Grid(-10, -10, 10, 10, 4, 4))


def _rmse(f, ds):
    est = f.landmarks()
    return float(np.sqrt(np.mean(np.sum((est.mean - ds.true_landmark(est.ids)) ** 2, axis=1))))


class TestConfig:
    @pytest.mark.parametrize("kw", [dict(n_particles=0), dict(n_particles=2.5),
                                    dict(resample_threshold=0.0),
                                    dict(resample_threshold=1.5), dict(anchor_std=-1.0),
                                    dict(initial_capacity=0), dict(range_only=None),
                                    dict(odometry_cov_scale=np.inf)])
    def test_rejects(self, kw):
        with pytest.raises(ValueError):
            FastSLAMConfig(**kw)

    def test_wrong_config_type(self):
        with pytest.raises(TypeError):
            FastSLAM(_info(RB), EKFSLAMConfig())


class TestSamplingHelpers:
    @pytest.mark.parametrize("Q", [np.diag([1e-2, 4e-3, 1e-3]),
                                   np.outer([0.1, 0.02, 0.05], [0.1, 0.02, 0.05]),
                                   np.zeros((3, 3))])
    def test_psd_factor(self, Q):
        F = psd_factor(Q)
        np.testing.assert_allclose(F @ F.T, Q, atol=1e-15)
        assert np.all(np.isfinite(F))

    @settings(max_examples=examples(60), deadline=None)
    @given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=60), st.integers(0, 1000))
    def test_systematic_resample_counts(self, raw, seed):
        w = np.asarray(raw) + 1e-12
        w = w / w.sum()
        N = w.size
        idx = systematic_resample(w, np.random.default_rng(seed))
        assert idx.shape == (N,) and np.all(np.diff(idx) >= 0)
        counts = np.bincount(idx, minlength=N)
        assert np.all(counts >= np.floor(N * w - 1e-9)) and np.all(counts <= np.ceil(N * w + 1e-9))
        np.testing.assert_array_equal(idx, systematic_resample(w, np.random.default_rng(seed)))

    def test_proposal_matches_motion_model(self):
        """Particle poses after one step follow compose(x0, N(u, Q)) (Monte Carlo moments)."""
        N = 40_000
        x0, P0 = np.array([1.0, 2.0, 0.3]), np.diag([1e-3, 2e-3, 4e-3])
        f = FastSLAM(_info(RB, cov=P0, pose=x0), FastSLAMConfig(n_particles=N),
                     rng=np.random.default_rng(1))
        u = np.array([0.8, 0.1, 0.4])
        Q = np.outer([0.05, 0.01, 0.03], [0.05, 0.01, 0.03]) + np.diag([1e-4, 0, 0])  # singular
        f.step(_step(0, u, Q, [], np.zeros((0, 2)), np.zeros((0, 2, 2))))
        p = f.particle_poses()
        rng = np.random.default_rng(2)
        ref = compose(rng.multivariate_normal(x0, P0, N), rng.multivariate_normal(u, Q, N))
        h0 = np.arctan2(np.sin(ref[:, 2]).mean(), np.cos(ref[:, 2]).mean())
        mean, cov = f.pose()
        assert abs(wrap_angle(mean[2] - h0)) < 8 * np.sqrt(np.var(ref[:, 2]) / N)
        for a in (p, ref):
            a[:, 2] = wrap_angle(a[:, 2] - h0)
        C, Cr = np.cov(p.T), np.cov(ref.T)
        sd = np.sqrt(np.outer(np.diag(Cr), np.diag(Cr)))
        assert np.all(np.abs(C - Cr) <= 8 * sd / np.sqrt(N))
        assert np.all(np.abs(p.mean(0) - ref.mean(0)) <= 8 * np.sqrt(np.diag(Cr) / N))
        # the estimate is the particles' moments (heading about their circular mean)
        p[:, 2] = wrap_angle(p[:, 2] - wrap_angle(mean[2] - h0))
        np.testing.assert_allclose(cov, np.cov(p.T, bias=True), rtol=1e-9, atol=1e-15)


class TestWeights:
    def test_importance_weights_are_measurement_likelihoods(self):
        """Known-pose particles: w_i proportional to N(z; h(x_i, l), H Sigma H^T + R)."""
        lm = np.array([3.0, 1.0])
        f = FastSLAM(_info(RB, L=1, anchors=[lm]),
                     FastSLAMConfig(n_particles=4, use_anchor_positions=True, anchor_std=0.05,
                                    resample_threshold=1e-6),
                     rng=np.random.default_rng(0))
        poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.05], [0.0, -0.2, -0.1],
                          [0.3, 0.1, 0.2]])
        f._poses = poses.copy()                       # white-box: place the particles
        z = np.array([[3.05, 0.30]])
        R = np.diag([0.04, 0.01])[None]
        f.step(_step(0, [0, 0, 0], np.zeros((3, 3)), [0], z, R))
        S0 = 0.05 ** 2 * np.eye(2)
        expect = []
        for x in poses:
            zh = range_bearing(x, lm)
            d = lm - x[:2]
            q = d @ d
            H = np.array([[d[0], d[1]] / np.sqrt(q), [-d[1] / q, d[0] / q]])
            nu = z[0] - zh
            nu[1] = wrap_angle(nu[1])
            expect.append(scipy.stats.multivariate_normal(np.zeros(2), H @ S0 @ H.T + R[0])
                          .pdf(nu))
        expect = np.asarray(expect) / np.sum(expect)
        np.testing.assert_allclose(f.weights(), expect, rtol=1e-10)
        assert f.stats()["resamples"] == 0

    def test_log_weights_survive_extreme_likelihoods(self):
        lm = np.array([3.0, 1.0])
        f = FastSLAM(_info(RB, L=1, anchors=[lm], cov=np.diag([1.0, 1.0, 0.1])),
                     FastSLAMConfig(n_particles=200, use_anchor_positions=True,
                                    anchor_std=1e-6, resample_threshold=1e-9),
                     rng=np.random.default_rng(0))
        z = range_bearing([0, 0, 0], lm)[None]
        f.step(_step(0, [0, 0, 0], np.zeros((3, 3)), [0], z, np.diag([1e-10, 1e-12])[None]))
        w = f.weights()
        assert np.all(np.isfinite(w)) and abs(w.sum() - 1) < 1e-12
        assert np.all(np.isfinite(f._logw))
        # linear-space weights would all underflow to zero here
        assert np.max(f._logw + 0) - np.min(f._logw) > 745


class TestAgreesWithEKFWhenPoseIsKnown:
    """With no motion or initial uncertainty every particle carries the true path, and
    FastSLAM's landmark filters must reproduce EKF-SLAM's landmark marginals exactly."""

    @pytest.mark.parametrize("sensor", [RB, RO])
    def test_exact_agreement(self, sensor):
        ds = circle_dataset(rng=np.random.default_rng(3), n_steps=150, n_landmarks=6,
                            sensor=sensor, odo_sigma=(0, 0, 0), initial_sigma=0.0)
        ro = RangingConfig(min_spacing=0.3)
        f = _run(ds, config=FastSLAMConfig(n_particles=5, range_only=ro))
        e = EKFSLAM(ds.info, EKFSLAMConfig(range_only=ro))
        for step in ds.steps():
            e.step(step)
        a, b = f.landmarks(), e.landmarks()
        assert len(a) >= 4
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.mean, b.mean, atol=1e-9)
        np.testing.assert_allclose(a.cov, b.cov, atol=1e-12, rtol=1e-7)
        np.testing.assert_allclose(f.pose().mean, e.pose().mean, atol=1e-12)
        assert f.stats()["resamples"] == 0


@pytest.fixture(scope="module")
def run():
    ds = circle_dataset(rng=np.random.default_rng(5), n_steps=60, n_landmarks=6)
    return ds, _run(ds, seed=3, config=FastSLAMConfig(n_particles=50))


class TestResampling:
    def test_resampling_happens_on_low_ess(self, run):
        ds, f = run
        s = f.stats()
        assert s["resamples"] > 0 and s["min_ess"] < 0.5 * 50

    def test_no_shared_memory_after_resampling(self, run):
        ds, _ = run
        # threshold 1: resample whenever the weights are unequal (every step with a sighting)
        g = FastSLAM(ds.info, FastSLAMConfig(n_particles=50, resample_threshold=1.0),
                     rng=np.random.default_rng(3))
        for step in ds.steps(0, 40):
            g.step(step)
        old = (g._poses, g._mu, g._Sig)
        n_before = g.stats()["resamples"]
        g.step(ds.step(40))
        assert g.stats()["resamples"] == n_before + 1
        new = (g._poses, g._mu, g._Sig)
        for a in new:
            for b in old:
                assert not np.shares_memory(a, b)
        # ancestors were duplicated: find two particles with identical maps
        k = g._n_slots
        mu = g._mu[:, :k].reshape(50, -1)
        dup = [(i, j) for i in range(50) for j in range(i + 1, 50)
               if np.array_equal(mu[i], mu[j])]
        assert dup, "expected duplicated particles after resampling"
        i, j = dup[0]
        before = g._mu[j].copy(), g._Sig[j].copy(), g._poses[j].copy()
        g._mu[i] += 1.0
        g._Sig[i] *= 2.0
        g._poses[i] += 1.0
        np.testing.assert_array_equal(g._mu[j], before[0])
        np.testing.assert_array_equal(g._Sig[j], before[1])
        np.testing.assert_array_equal(g._poses[j], before[2])


class TestInvariants:
    def test_deterministic_per_seed(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=60)
        a, b = _state(_run(ds, 7)), _state(_run(ds, 7))
        _assert_same(a, b)
        c = _run(ds, 8)
        assert not np.array_equal(a[0], c.particle_poses())

    def test_estimates_for_seen_only_and_psd(self):
        """Seen landmarks only, symmetric PSD covariances (particle seed 0); accuracy: the
        largest landmark error, averaged over particle seeds 0-4, below 0.5 m.

        A single particle draw does not reproduce across processors. Measured on this data
        over particle seeds 0-39: largest error 0.22 +/- 0.10 m (max 0.60; the former bound
        0.3 m on seed 0, which gave 0.293, fails for 12% of the draws); the mean of 5 draws
        is 0.22 +/- 0.045, the bound is 6 sd away (bootstrap P(> 0.5) < 1e-5).
        """
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=80, extra_ids=2)
        f = _run(ds)
        est = f.landmarks().merged(f.anchors())  # the anchors are landmarks to FastSLAM
        assert not np.isin(f.landmarks().ids, ds.anchor_ids).any()
        np.testing.assert_array_equal(est.ids, np.unique(ds.meas_ids))
        assert ds.landmark_ids[-1] not in est.ids
        assert f.particle_landmarks(int(ds.landmark_ids[-1])) is None
        np.testing.assert_array_equal(est.cov, np.swapaxes(est.cov, 1, 2))
        assert np.all(np.linalg.eigvalsh(est.cov) > 0)
        _, cov = f.pose()
        np.testing.assert_array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov)[0] >= -1e-15
        worst = []
        for seed in range(5):
            g = f if seed == 0 else _run(ds, seed)
            e = g.landmarks().merged(g.anchors())
            worst.append(np.hypot(*(e.mean - ds.true_landmark(e.ids)).T).max())
        assert np.mean(worst) < 0.5, worst

    def test_mixture_moments(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=30)
        f = _run(ds)
        est = f.landmarks()
        lid = int(est.ids[0])
        mu, Sig = f.particle_landmarks(lid)
        w = f.weights()
        m = w @ mu
        d = mu - m
        np.testing.assert_allclose(est.mean[0], m, atol=1e-14)
        np.testing.assert_allclose(est.cov[0], np.einsum("n,nij->ij", w, Sig)
                                   + (d * w[:, None]).T @ d, atol=1e-15)

    def test_capacity_growth(self):
        ds = circle_dataset(rng=np.random.default_rng(6), n_steps=100, n_landmarks=12)
        a = _run(ds, 1, FastSLAMConfig(initial_capacity=1, n_particles=30))
        b = _run(ds, 1, FastSLAMConfig(initial_capacity=64, n_particles=30))
        assert a.stats()["grown"] >= 3
        np.testing.assert_array_equal(a.landmarks().mean, b.landmarks().mean)

    def test_odometry_cov_scale_equals_scaled_data(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=50)
        a = _run(ds, 3, FastSLAMConfig(odometry_cov_scale=4.0, n_particles=20))
        b = _run(dataclasses.replace(ds, odometry_cov=4.0 * ds.odometry_cov), 3,
                 FastSLAMConfig(n_particles=20))
        np.testing.assert_allclose(a.particle_poses(), b.particle_poses(), atol=1e-12)

    def test_known_anchor_option(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=30, n_anchors=2)
        f = FastSLAM(ds.info, FastSLAMConfig(use_anchor_positions=True),
                     rng=np.random.default_rng(0))
        # every particle holds the anchors from the start; anchors() reports them once measured
        for a, pos in zip(ds.anchor_ids, ds.anchor_positions, strict=True):
            np.testing.assert_allclose(f.particle_landmarks(int(a))[0], np.broadcast_to(pos, (
                f.config.n_particles, 2)))
        assert len(f.landmarks()) == 0 and len(f.anchors()) == 0
        assert len(FastSLAM(ds.info, rng=np.random.default_rng(0)).landmarks()) == 0
        for step in ds.steps():
            f.step(step)
        assert len(f.anchors()) == 0  # these 30 steps never measure the two anchors
        assert not np.isin(f.landmarks().ids, ds.anchor_ids).any()


class TestBadInput:
    @pytest.mark.parametrize("kind", ["nan", "unknown", "negative"])
    def test_data_error_leaves_state_and_rng_unchanged(self, kind):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=40)
        f = _run(ds, n=30)
        good = ds.step(30)
        ids, z = np.array(good.landmark_ids), np.array(good.z)
        if kind == "nan":
            z[0, 0] = np.nan
        elif kind == "unknown":
            ids[0] = 999
        else:
            z[0, 0] = -1.0
        before = _state(f)
        with pytest.raises(DataError) as err:
            f.step(Step(30, good.odometry, good.odometry_cov, ids, z, good.z_cov))
        assert "step 30" in str(err.value) and f"landmark {ids[0]}" in str(err.value)
        _assert_same(before, _state(f))
        f.step(good)
        ref = _run(ds, n=31)
        np.testing.assert_array_equal(f.particle_poses(), ref.particle_poses())

    def test_numerical_failure_restores_state_and_rng(self):
        f = FastSLAM(_info(RB, L=2, anchors=[[1.0, 0.0]]),
                     FastSLAMConfig(n_particles=10, use_anchor_positions=True),
                     rng=np.random.default_rng(0))
        before = _state(f)
        bad = _step(0, [1.0, 0.0, 0.0], np.zeros((3, 3)), [0], [[0.1, 0.0]],
                    [np.eye(2) * 1e-2])
        with pytest.raises(EstimationError) as err:
            f.step(bad)
        assert "step 0" in str(err.value) and "key 0" in str(err.value)
        _assert_same(before, _state(f))


class TestRangeOnly:
    def test_simulated_range_only_run(self):
        """Range-only, 50 particles, particle seeds 0-4: every run initialises at least 5 of
        the 6 landmarks, and the largest landmark error averaged over the 5 runs is below
        0.6 m.

        Measured on this data over particle seeds 0-39: all 6 initialised every time;
        largest error 0.29 +/- 0.13 m (max 0.54; the former bound 0.4 m on one seed fails
        for 20% of the draws); the mean of 5 draws is 0.29 +/- 0.06, the bound is 5.3 sd
        away (bootstrap P(> 0.55) < 3e-6).
        """
        ds = circle_dataset(rng=np.random.default_rng(21), n_steps=300, n_landmarks=6,
                            sensor=RO, sigma_r=0.05)
        worst = []
        for seed in range(5):
            f = _run(ds, seed, FastSLAMConfig(n_particles=50))
            est = f.landmarks().merged(f.anchors())
            assert f.stats()["initialised"] == len(est) >= 5
            worst.append(np.hypot(*(est.mean - ds.true_landmark(est.ids)).T).max())
        assert np.mean(worst) < 0.6, worst

    def test_buffered_positions_follow_resampling(self):
        ds = circle_dataset(rng=np.random.default_rng(22), n_steps=80, n_landmarks=6,
                            sensor=RO, sigma_r=0.05)
        f = FastSLAM(ds.info, FastSLAMConfig(n_particles=20, resample_threshold=1.0),
                     rng=np.random.default_rng(0))
        for step in ds.steps():
            f.step(step)
            for entry in f._pending.values():
                assert entry["pos"].shape == (20, entry["r"].size, 2)
                # the newest buffered position of each particle is on its own path
                assert np.all(np.isfinite(entry["pos"]))
        assert f.stats()["resamples"] > 0


# ----------------------------------------------------------------- paper scenario
def _paper(seed, n_steps=None):
    from compare.data.simulate import PaperScenarioConfig, paper_scenario

    ds = paper_scenario(PaperScenarioConfig(n_anchors=3), rng=np.random.default_rng(seed))
    return ds if n_steps is None else ds.truncated(n_steps)


def _compare(seeds, n_steps):
    """Landmark RMSE of FastSLAM(100) (particle seed = dataset seed) and of EKF-SLAM on the
    paper scenario (K = 3) for each dataset seed."""
    fr, er = [], []
    for seed in seeds:
        ds = _paper(seed, n_steps)
        e = EKFSLAM(ds.info)
        for step in ds.steps():
            e.step(step)
        f = _run(ds, seed, FastSLAMConfig(n_particles=100))
        assert f.stats()["resamples"] > 0
        fr.append(_rmse(f, ds))
        er.append(_rmse(e, ds))
    return np.array(fr), np.array(er)


#: seeds and bound of the one-lap accuracy comparison (docstring below)
LAP_SEEDS = range(16)
LAP_FACTOR = 2.5
FULL_SEEDS, FULL_FACTOR = range(12), 3.0


class TestPaperScenario:
    def test_fastslam_rmse_within_factor_of_ekf_one_lap(self):
        """FastSLAM(100)'s landmark RMSE after one lap (252 steps), averaged over the dataset
        seeds 0-15, is at most LAP_FACTOR = 2.5 times EKF-SLAM's averaged over the same seeds.

        A per-seed FastSLAM result is not reproducible across processors (round-off changes
        the resampling and the run diverges), so the bound is sized for a fresh particle draw
        on every seed. Measured over dataset seeds 0-39, each with two particle seeds: per
        seed EKF-SLAM 0.020 +/- 0.012 m, FastSLAM 0.026 +/- 0.015 m (max 0.075 m); FastSLAM's
        error is almost uncorrelated with EKF-SLAM's (r = 0.27) and with the same data's
        other particle seed (r = 0.01). The ratio of the 16-seed means is 1.30 +/- 0.23
        (bootstrap over those runs; max per-seed ratio 6.0): 2.5 is 5.3 sd away, the bootstrap
        P(ratio > 2.5) is 5e-5. (The former test, 3 seeds against a factor 2, fails with
        probability 0.13 on a fresh draw: 0.0255 m against 2 x 0.0125 m on another machine.)
        """
        fr, er = _compare(LAP_SEEDS, 252)
        assert fr.mean() <= LAP_FACTOR * er.mean(), (fr.mean() / er.mean(), fr, er)

    @pytest.mark.slow
    def test_fastslam_rmse_within_factor_of_ekf_full_run(self):
        """As the one-lap test over the full run (about 4 laps): dataset seeds 0-11, FastSLAM's
        mean landmark RMSE at most FULL_FACTOR = 3 times EKF-SLAM's.

        Measured over dataset seeds 0-19, each with two particle seeds: per seed EKF-SLAM
        0.018 +/- 0.011 m, FastSLAM 0.023 +/- 0.016 m (max 0.067 m), correlation with
        EKF-SLAM's -0.12, with the other particle seed 0.16. The ratio of the 12-seed means
        is 1.32 +/- 0.34 (bootstrap): 3 is 4.9 sd away, bootstrap P(ratio > 3) 2.5e-5. (The
        former 4 seeds against 2 fail with probability 0.15 on a fresh particle draw.)
        """
        fr, er = _compare(FULL_SEEDS, None)
        assert fr.mean() <= FULL_FACTOR * er.mean(), (fr.mean() / er.mean(), fr, er)

    def test_deterministic_on_paper_scenario(self):
        ds = _paper(0, 40)
        _assert_same(_state(_run(ds, 5)), _state(_run(ds, 5)))


# ----------------------------------------------------------------- real data
@pytest.mark.slow
def test_victoria_park_prefix_against_batch():
    """1000 steps; landmarks against batch LM (no ground truth), with odometry_cov_scale = 10
    (the file's odometry covariance is far too small for a motion-only proposal: 26 m with
    1). Particle seeds 0-4: every run maps every landmark, and the landmark / pose RMSE
    averaged over the 5 runs are below 6 / 5 m.

    Measured over particle seeds 0-19: landmark RMSE 3.5 +/- 1.1 m (max 5.7 m: the former
    single-draw bound 6 m was 2.3 sd away), pose RMSE 2.8 +/- 0.5 m (max 4.0 m). Means of
    5 draws: 3.5 +/- 0.48 and 2.8 +/- 0.24, the bounds are 5.2 and 9 sd away.
    """
    from tests._simdata import errors_against_prefix_reference, victoria_prefix_reference

    ds = victoria_prefix_reference(1000)[0]
    lm_rmse, pose_rmse = [], []
    for seed in range(5):
        f = FastSLAM(ds.info, FastSLAMConfig(odometry_cov_scale=10.0),
                     rng=np.random.default_rng(seed))
        d, pe = errors_against_prefix_reference(f, 1000)
        lm_rmse.append(np.sqrt(np.mean(d ** 2)))
        pose_rmse.append(np.sqrt(np.mean(pe ** 2)))
    assert np.mean(lm_rmse) < 6.0, lm_rmse
    assert np.mean(pose_rmse) < 5.0, pose_rmse


@pytest.mark.slow
def test_plaza1_prefix_against_ground_truth():
    """1000 steps of range-only data. Measured: all 4 beacons, errors 4.2 / 2.5 / 3.5 /
    2.4 m (raw ranges are 7 % long, see compare.data.datasets.plaza), pose RMSE 1.1 m. Over
    particle seeds 0-19: largest beacon error 4.20 +/- 0.13 m (max 4.43; the bound 6 m is
    14 sd away), pose RMSE 1.11 +/- 0.04 m (bound 2 m: 21 sd)."""
    from compare.data.datasets import plaza

    ds = plaza(1).truncated(1000)
    f = FastSLAM(ds.info, FastSLAMConfig(n_particles=100), rng=np.random.default_rng(0))
    poses = []
    for step in ds.steps():
        f.step(step)
        poses.append(f.pose().mean)
    est = f.landmarks().merged(f.anchors())  # the beacons / default trees are anchors
    np.testing.assert_array_equal(est.ids, ds.landmark_ids)
    err = np.hypot(*(est.mean - ds.true_landmark(est.ids)).T)
    assert err.max() < 6.0, err
    pe = np.hypot(*(np.asarray(poses)[:, :2] - ds.true_poses[1:, :2]).T)
    assert np.sqrt(np.mean(pe ** 2)) < 2.0
