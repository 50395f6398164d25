"""EKF-SLAM: Monte Carlo checks of prediction and initialisation, a dense Joseph-form
reference, NEES consistency over Monte Carlo runs, invariants, bad input, range-only."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.ekf_slam import (
    EKFSLAM,
    EKFSLAMConfig,
    fuse_duplicates,
    symmetric_rank_downdate,
    symmetrize_inplace,
)
from hybrid.data import DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError, EstimationError
from hybrid.models import (
    compose,
    compose_jacobians,
    inverse_range_bearing,
    inverse_range_bearing_jacobians,
    range_bearing,
    range_bearing_jacobians,
    range_only,
    range_only_jacobians,
    wrap_angle,
)
from hybrid.ranging import RangingConfig
from tests._hyp import examples
from tests._simdata import circle_dataset

RB, RO = SensorKind.RANGE_BEARING, SensorKind.RANGE_ONLY


def _run(ds, config=None, n=None):
    f = EKFSLAM(ds.info, config)
    for step in ds.steps(0, n):
        f.step(step)
    return f


def _state(f):
    est = f.landmarks()
    return [f.state_mean(), f.full_covariance(), est.ids, est.mean, est.cov,
            f.pose().mean, f.pose().cov, dict(f.stats())]


def _assert_same_state(a, b):
    for x, y in zip(a[:-1], b[:-1], strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[-1] == b[-1]


def _step(index, u, Q, ids, z, R):
    return Step(index=index, odometry=np.asarray(u, float), odometry_cov=np.asarray(Q, float),
                landmark_ids=np.asarray(ids, dtype=np.int64),
                z=np.asarray(z, float), z_cov=np.asarray(R, float))


def _random_spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


# --------------------------------------------------------------------- configs
class TestConfig:
    @pytest.mark.parametrize("kw", [dict(anchor_std=0.0), dict(anchor_std=np.nan),
                                    dict(odometry_cov_scale=0.0),
                                    dict(initial_capacity=0), dict(chunk_rows=1.5),
                                    dict(symmetrize_every=0), dict(range_only=3)])
    def test_rejects(self, kw):
        with pytest.raises(ValueError):
            EKFSLAMConfig(**kw)

    def test_wrong_config_type(self):
        ds = circle_dataset(rng=np.random.default_rng(0), n_steps=2)
        with pytest.raises(TypeError):
            EKFSLAM(ds.info, RangingConfig())


# --------------------------------------------------------------------- helpers
class TestLinearAlgebraHelpers:
    def test_rank_downdate_matches_dense(self):
        rng = np.random.default_rng(0)
        cap, n = 50, 37
        P = np.zeros((cap, cap))
        P[:n, :n] = _random_spd(rng, n)
        Wt = rng.standard_normal((4, n)) * 0.1
        ref = P[:n, :n] - Wt.T @ Wt
        symmetric_rank_downdate(P, n, Wt, np.empty((8, cap)))
        np.testing.assert_allclose(P[:n, :n], ref, atol=1e-14)
        assert not P[n:].any() and not P[:, n:].any()

    def test_symmetrize_inplace(self):
        rng = np.random.default_rng(1)
        P = rng.standard_normal((30, 30))
        ref = 0.5 * (P[:23, :23] + P[:23, :23].T)
        outside = P[23:].copy()
        symmetrize_inplace(P, 23, chunk=5)
        np.testing.assert_array_equal(P[:23, :23], P[:23, :23].T)
        np.testing.assert_allclose(P[:23, :23], ref, atol=1e-15)
        np.testing.assert_array_equal(P[23:], outside)

    def test_fuse_duplicates_is_information_weighted(self):
        ids = np.array([5, 7, 5])
        z = np.array([[2.0, np.pi - 0.01], [1.0, 0.3], [2.2, -np.pi + 0.03]])
        R = np.array([np.diag([0.01, 0.001]), np.diag([0.02, 0.002]), np.diag([0.03, 0.003])])
        uid, zf, Rf = fuse_duplicates(ids, z, R, RB)
        np.testing.assert_array_equal(uid, [5, 7])
        np.testing.assert_array_equal(zf[1], z[1])
        np.testing.assert_array_equal(Rf[1], R[1])
        np.testing.assert_allclose(zf[0, 0], (2.0 / 0.01 + 2.2 / 0.03) / (1 / 0.01 + 1 / 0.03))
        b = (np.pi - 0.01) * 0.75 + (np.pi + 0.03) * 0.25   # unwrapped around the first
        np.testing.assert_allclose(zf[0, 1], wrap_angle(b))
        np.testing.assert_allclose(Rf[0], np.diag([1 / (100 + 1 / 0.03), 1 / (1000 + 1 / 0.003)]))

    def test_fuse_no_duplicates_is_identity(self):
        z = np.ones((2, 1))
        R = np.ones((2, 1, 1))
        uid, zf, Rf = fuse_duplicates(np.array([3, 1]), z, R, RO)
        np.testing.assert_array_equal(uid, [3, 1])
        assert zf is z or np.array_equal(zf, z)


# --------------------------------------------------------------------- Monte Carlo
class TestMonteCarlo:
    """Jacobian-independent checks: moments of the sampled generative model."""

    def _filter_with_landmarks(self):
        ds = circle_dataset(rng=np.random.default_rng(3), n_steps=20, n_landmarks=4,
                            odo_sigma=(0.02, 0.02, 0.01), initial_sigma=0.02,
                            max_range=6.0)
        f = _run(ds)
        assert f.stats()["landmarks"] >= 2
        return f

    def test_prediction_matches_monte_carlo(self):
        f = self._filter_with_landmarks()
        x, P = f.state_mean(), f.full_covariance()
        n = x.size
        u = np.array([0.5, 0.1, 0.2])
        Q = np.array([[4e-4, 1e-4, 0], [1e-4, 2e-4, 0], [0, 0, 1e-4]])
        f.step(_step(20, u, Q, [], np.zeros((0, 2)), np.zeros((0, 2, 2))))
        xp, Pp = f.state_mean(), f.full_covariance()
        rng = np.random.default_rng(11)
        N = 200_000
        X = rng.multivariate_normal(x, P, size=N, method="eigh")
        U = rng.multivariate_normal(u, Q, size=N)
        Y = X.copy()
        Y[:, :3] = compose(X[:, :3], U)
        d = Y - xp
        d[:, 2] = wrap_angle(d[:, 2])
        C = d.T @ d / N
        se = np.sqrt((np.outer(np.diag(C), np.diag(C)) + C ** 2) / N)
        # 6 standard errors of the sample moment, plus second-order (linearisation) slack
        tol = 6 * se + 0.02 * np.sqrt(np.outer(np.diag(C), np.diag(C)))
        assert np.all(np.abs(Pp - C) <= tol), np.max(np.abs(Pp - C) / tol)
        bias = np.abs(d.mean(axis=0))
        assert np.all(bias <= 6 * np.sqrt(np.diag(C) / N) + 0.02 * np.sqrt(np.diag(C))), bias
        assert n == xp.size

    def test_landmark_initialisation_matches_monte_carlo(self):
        f = self._filter_with_landmarks()
        x, P = f.state_mean(), f.full_covariance()
        n = x.size
        seen = set(f.landmarks().merged(f.anchors()).ids.tolist())
        new_id = next(i for i in f.info.landmark_ids if i not in seen)
        z = np.array([2.0, 0.4])
        R = np.diag([0.05 ** 2, 0.03 ** 2])
        zero = np.zeros((3, 3))
        f.step(_step(20, [0, 0, 0], zero, [new_id], z[None], R[None]))
        xa, Pa = f.state_mean(), f.full_covariance()
        assert xa.size == n + 2
        np.testing.assert_array_equal(xa[:n], x)  # nothing else changed
        np.testing.assert_allclose(Pa[:n, :n], P, atol=1e-15)
        rng = np.random.default_rng(12)
        N = 200_000
        X = rng.multivariate_normal(x, P, size=N, method="eigh")
        Z = rng.multivariate_normal(z, R, size=N)
        Lm = inverse_range_bearing(X[:, :3], Z)
        Y = np.column_stack([X, Lm])
        d = Y - xa
        d[:, 2] = wrap_angle(d[:, 2])
        C = d.T @ d / N
        scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
        se = np.sqrt((scale ** 2 + C ** 2) / N)
        tol = 6 * se + 0.02 * scale
        assert np.all(np.abs(Pa - C) <= tol), np.max(np.abs(Pa - C) / tol)


# --------------------------------------------------------------------- dense reference
def _dense_step(x, P, step, known_dims, sensor, new_order):
    """Dense EKF step: full F, full H, Joseph form, sequential augmentation."""
    n = x.size
    d = sensor.dim
    xp, F, G = compose_jacobians(x[:3], step.odometry)
    Ff = np.eye(n)
    Ff[:3, :3] = F
    Gf = np.zeros((n, 3))
    Gf[:3] = G
    x1 = x.copy()
    x1[:3] = xp
    P1 = Ff @ P @ Ff.T + Gf @ step.odometry_cov @ Gf.T
    rows = [i for i, lid in enumerate(step.landmark_ids) if int(lid) in known_dims]
    if rows:
        H = np.zeros((d * len(rows), n))
        nu = np.zeros(d * len(rows))
        Rb = np.zeros((d * len(rows),) * 2)
        jac = range_bearing_jacobians if d == 2 else range_only_jacobians
        for k, i in enumerate(rows):
            dims = known_dims[int(step.landmark_ids[i])]
            zh, Hx, Hl = jac(xp, x1[dims])
            H[k * d:(k + 1) * d, :3] = Hx
            H[k * d:(k + 1) * d, dims] = Hl
            e = step.z[i] - zh
            if d == 2:
                e[1] = wrap_angle(e[1])
            nu[k * d:(k + 1) * d] = e
            Rb[k * d:(k + 1) * d, k * d:(k + 1) * d] = step.z_cov[i]
        S = H @ P1 @ H.T + Rb
        K = P1 @ H.T @ np.linalg.inv(S)
        x1 = x1 + K @ nu
        x1[2] = wrap_angle(x1[2])
        IKH = np.eye(n) - K @ H
        P1 = IKH @ P1 @ IKH.T + K @ Rb @ K.T
    for lid in new_order:
        i = int(np.flatnonzero(step.landmark_ids == lid)[0])
        lm, Gx, Gz = inverse_range_bearing_jacobians(x1[:3], step.z[i])
        m = x1.size
        Gfull = np.zeros((2, m))
        Gfull[:, :3] = Gx
        Pl = Gfull @ P1 @ Gfull.T + Gz @ step.z_cov[i] @ Gz.T
        P1 = np.block([[P1, P1 @ Gfull.T], [Gfull @ P1, Pl]])
        x1 = np.concatenate([x1, lm])
    return x1, P1


class TestDenseReference:
    @pytest.mark.parametrize("sensor", [RB, RO])
    @pytest.mark.parametrize("duplicate", [False, True])
    def test_inplace_update_equals_dense_joseph(self, sensor, duplicate):
        ds = circle_dataset(rng=np.random.default_rng(8), n_steps=40, n_landmarks=7,
                            sensor=sensor, max_range=5.0)
        f = _run(ds, EKFSLAMConfig(chunk_rows=3))
        assert f.stats()["landmarks"] >= 3
        rng = np.random.default_rng(9)
        n = f.state_dim
        # a random problem: random SPD covariance on the existing state
        f._P[:n, :n] = _random_spd(rng, n, 0.01)
        x, P = f.state_mean(), f.full_covariance()
        est = f.landmarks()
        known_dims = {int(i): f.landmark_dims(int(i)) for i in est.ids}
        true = ds.true_poses[40]
        ids = list(est.ids[:3])
        new_order = []
        if sensor is RB:
            unseen = [i for i in ds.landmark_ids[:7] if i not in known_dims]
            assert unseen
            ids += unseen[:2]
            new_order = unseen[:2]
        if duplicate:
            ids.append(ids[0])
        lms = ds.true_landmark(ids)
        z = (range_bearing(true, lms) if sensor is RB else range_only(true, lms))
        z = z + rng.standard_normal(z.shape) * 0.02
        Rm = np.diag([0.03 ** 2, 0.02 ** 2])[:sensor.dim, :sensor.dim]
        R = np.stack([Rm * (1 + k) for k in range(len(ids))])
        u = ds.odometry[39] + [0.01, -0.01, 0.005]
        Q = np.diag([1e-3, 2e-3, 5e-4])
        step = _step(40, u, Q, ids, z, R)
        f.step(step)
        # with a repeated landmark the dense reference stacks both rows (no fusion)
        x_ref, P_ref = _dense_step(x, P, step, known_dims, sensor, new_order)
        np.testing.assert_allclose(f.state_mean(), x_ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(f.full_covariance(), P_ref, atol=1e-10, rtol=0)


# --------------------------------------------------------------------- consistency
def _nees_runs(n_runs, q_scale=1.0, sensor=RB, n_steps=150, initial_sigma=0.0):
    """Pose NEES per run and step, joint landmark NEES per run (2 M dof), M.

    The map frame is the (exactly known) initial pose, as usual in SLAM: with an
    uncertain start the global rotation is unobservable and EKF-SLAM is known to
    gain spurious information along it (Huang et al. 2010), which is not what this
    test is about (see test_uncertain_start_is_overconfident).
    """
    pose_nees = np.zeros((n_runs, n_steps))
    lm_nees = np.zeros(n_runs)
    lms = np.array([[2.0, 2.5], [5.0, 8.5], [8.0, 2.0], [6.5, 5.5], [3.0, 7.0]])
    for k in range(n_runs):
        ds = circle_dataset(rng=np.random.default_rng(1000 + k), n_steps=n_steps,
                            landmarks=lms, sensor=sensor, odo_sigma=(0.01, 0.01, 0.004),
                            sigma_r=0.05, sigma_b=0.01, max_range=4.5,
                            initial_sigma=initial_sigma)
        if q_scale != 1.0:
            ds = dataclasses.replace(ds, odometry_cov=ds.odometry_cov * q_scale)
        f = EKFSLAM(ds.info)
        for step in ds.steps():
            f.step(step)
            mean, cov = f.pose()
            e = mean - ds.true_poses[step.index + 1]
            e[2] = wrap_angle(e[2])
            pose_nees[k, step.index] = e @ np.linalg.solve(cov, e)
        est = f.landmarks().merged(f.anchors())  # the anchors are landmarks to EKF-SLAM
        dims = np.concatenate([f.landmark_dims(int(i)) for i in est.ids])
        e = (est.mean - ds.true_landmark(est.ids)).ravel()
        Pl = f.full_covariance()[np.ix_(dims, dims)]
        assert len(est.ids) == len(lms)
        lm_nees[k] = e @ np.linalg.solve(Pl, e)
    return pose_nees, lm_nees, len(lms)


class TestConsistency:
    R = 50

    def test_pose_nees_within_chi2_bounds(self):
        """Runs 1000-1049 (150 steps): pose NEES and the joint landmark NEES of the 5
        landmarks against chi-square, with levels that keep a false failure below 1e-3.

        Measured over runs 1000-1299 (per run): time-averaged pose NEES 3.07 +/- 1.45,
        landmark NEES 9.89 +/- 4.64 (chi-square(10): 10 +/- 4.47). Bootstrap over 50-run
        sets of those runs:
        * the average over runs and steps is 3.07 +/- 0.20 (one run's steps are strongly
          correlated, so a chi-square(3 R T) band would be far too narrow); [2.2, 4.0] is 4.3
          sd from it, P(outside) 3e-5;
        * every step's ANEES inside the chi-square(3 R) / R band at family-wise level 1e-5
          (Bonferroni over the 150 steps): P(some step outside) 1.1e-4. (The former check,
          90% of the steps inside the 95% band, failed for 20% of the 50-run sets, e.g. runs
          1050-1099: 83%: one run far out moves many steps);
        * the landmark NEES inside the two-sided 1e-4 chi-square(10 R) / R band: P(outside)
          2.1e-4 (the former 95% band: 6%).
        """
        R, T = self.R, 150
        nees, lm_nees, M = _nees_runs(R, n_steps=T)
        anees = nees.mean(axis=0)
        assert 2.2 <= anees.mean() <= 4.0, anees.mean()
        a = 1e-5 / T
        lo, hi = scipy.stats.chi2.ppf([a / 2, 1 - a / 2], 3 * R) / R
        assert np.all((anees >= lo) & (anees <= hi)), (anees.min(), anees.max(), lo, hi)
        # landmarks: joint NEES of all M landmarks per run (2M dof), averaged over runs
        lo_l, hi_l = scipy.stats.chi2.ppf([5e-5, 1 - 5e-5], 2 * M * R) / R
        assert lo_l <= lm_nees.mean() <= hi_l, (lm_nees.mean(), lo_l, hi_l)

    def test_overconfident_odometry_is_detected(self):
        """The check has teeth: odometry covariance understated 20 times fails it."""
        R = 20
        nees, _, _ = _nees_runs(R, q_scale=0.05, n_steps=100)
        hi = scipy.stats.chi2.ppf(0.975, 3 * R) / R
        assert np.mean(nees.mean(axis=0) > hi) > 0.5

    def test_uncertain_start_is_overconfident(self):
        """Documented EKF-SLAM behaviour, not a target: with an uncertain start pose (sd 0.2
        m / 0.2 rad) the unobservable global rotation gains spurious information and the
        filter, linearised about a wrong heading, is overconfident: runs 1000-1019, the
        ANEES over runs and steps is above 6, twice the consistent value.

        Measured over runs 1000-1059: time-averaged NEES per run 22.5 +/- 21.0 (median 13.7,
        min 0.5); bootstrap over 20-run sets 22.5 +/- 4.7, min 5.9, P(ANEES <= 6) 5e-6. A
        known start gives 3.07 +/- 0.32 over 20 runs (test_pose_nees_within_chi2_bounds).
        (The former start sd 0.01 against 3.3 was no check: 3.22 +/- 0.34 over 20-run sets,
        runs 1020-1099 gave 2.99-3.17, P(false failure) 0.6; the seeds 1000-1019, 3.9,
        passed.)
        """
        R = 20
        nees, _, _ = _nees_runs(R, initial_sigma=0.2)
        assert nees.mean() > 6.0, nees.mean()


# --------------------------------------------------------------------- invariants
class TestInvariants:
    def test_deterministic(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=80)
        a = _state(_run(ds))
        b = _state(_run(ds))
        _assert_same_state(a, b)

    def test_estimates_for_seen_only(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=80, extra_ids=2)
        f = _run(ds)
        est = f.landmarks().merged(f.anchors())
        seen = np.unique(ds.meas_ids)
        np.testing.assert_array_equal(est.ids, seen)
        assert est.cov.shape == (len(seen), 2, 2)
        assert not np.isin(f.landmarks().ids, ds.anchor_ids).any()
        never = ds.landmark_ids[-1]
        assert never not in est.ids and f.landmark_dims(int(never)) is None
        err = np.hypot(*(est.mean - ds.true_landmark(est.ids)).T)
        assert err.max() < 0.3

    def test_capacity_growth_gives_same_result(self):
        ds = circle_dataset(rng=np.random.default_rng(6), n_steps=120, n_landmarks=12)
        small = _run(ds, EKFSLAMConfig(initial_capacity=1, chunk_rows=4))
        big = _run(ds, EKFSLAMConfig(initial_capacity=64))
        assert small.stats()["grown"] >= 3 and big.stats()["grown"] == 0
        np.testing.assert_allclose(small.state_mean(), big.state_mean(), atol=1e-12)
        np.testing.assert_allclose(small.full_covariance(), big.full_covariance(), atol=1e-12)

    @settings(max_examples=examples(15), deadline=None)
    @given(seed=st.integers(0, 2 ** 31 - 1), sensor=st.sampled_from([RB, RO]))
    def test_random_sequences_keep_covariance_symmetric_psd(self, seed, sensor):
        rng = np.random.default_rng(seed)
        L = 6
        lms = rng.uniform(-5, 5, (L, 2))
        info = DatasetInfo(sensor=sensor, initial_pose=rng.uniform(-1, 1, 3),
                           initial_cov=np.diag(rng.uniform(0, 0.01, 3)),
                           landmark_ids=np.arange(L, dtype=np.int64),
                           anchor_ids=np.zeros(0, dtype=np.int64), anchor_positions=None,
                           domain=Grid(-10, -10, 10, 10, 4, 4))
        f = EKFSLAM(info, EKFSLAMConfig(symmetrize_every=7, chunk_rows=2,
                                        range_only=RangingConfig(min_spacing=0.1)))
        x = info.initial_pose.copy()
        for t in range(40):
            u = rng.normal([0.3, 0.0, 0.3], [0.2, 0.1, 0.3])
            A = rng.standard_normal((3, 2)) * rng.uniform(0.001, 0.1)
            x = compose(x, u)
            k = rng.integers(0, 4)
            ids = rng.choice(L, size=k, replace=True)
            d = sensor.dim
            z = (range_bearing(x, lms[ids]) if d == 2 else range_only(x, lms[ids])
                 ).reshape(k, d)
            z[:, 0] = np.abs(z[:, 0] + rng.normal(0, 0.05, k))
            R = np.array([_random_spd(rng, d, 0.01) for _ in range(k)]).reshape(k, d, d)
            f.step(_step(t, u, A @ A.T, ids, z, R))
            P = f.full_covariance()
            scale = np.abs(P).max()
            assert np.abs(P - P.T).max() <= 1e-12 * scale
            assert np.linalg.eigvalsh(P)[0] >= -1e-9 * scale
            _, pc = f.pose()
            np.testing.assert_array_equal(pc, pc.T)
            est = f.landmarks()
            if len(est):
                np.testing.assert_array_equal(est.cov, np.swapaxes(est.cov, 1, 2))
                assert np.all(np.linalg.eigvalsh(est.cov) > 0)

    def test_update_allocates_no_full_size_temporary(self):
        """Peak memory allocated inside one update step stays far below n^2 doubles."""
        import tracemalloc

        rng = np.random.default_rng(0)
        L = 500
        lms = rng.uniform(-20, 20, (L, 2))
        info = DatasetInfo(sensor=RB, initial_pose=np.zeros(3),
                           initial_cov=np.diag([1e-4, 1e-4, 1e-6]),
                           landmark_ids=np.arange(L, dtype=np.int64),
                           anchor_ids=np.zeros(0, dtype=np.int64), anchor_positions=None,
                           domain=Grid(-20, -20, 20, 20, 4, 4))
        f = EKFSLAM(info, EKFSLAMConfig(initial_capacity=L))
        Q, R = np.diag([1e-4, 1e-4, 1e-5]), np.diag([0.01, 1e-4])
        for t, a in enumerate(range(0, L, 100)):
            ids = np.arange(a, a + 100)
            z = range_bearing(f.pose().mean, lms[ids])
            f.step(_step(t, np.zeros(3), Q, ids, z, np.broadcast_to(R, (100, 2, 2)).copy()))
        n = f.state_dim
        ids = np.array([7, 300])
        z = range_bearing(f.pose().mean, lms[ids])
        step = _step(10, [0.1, 0, 0.01], Q, ids, z, np.stack([R, R]))
        tracemalloc.start()
        f.step(step)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert f.stats()["updates"] == 1 and n == 3 + 2 * L
        assert peak < 0.05 * n * n * 8, (peak, n * n * 8)   # measured: 0.19 MB vs 8 MB

    def test_odometry_cov_scale_equals_scaled_data(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=50)
        a = _run(ds, EKFSLAMConfig(odometry_cov_scale=4.0))
        b = _run(dataclasses.replace(ds, odometry_cov=4.0 * ds.odometry_cov))
        np.testing.assert_allclose(a.full_covariance(), b.full_covariance(), rtol=1e-12,
                                   atol=1e-18)
        np.testing.assert_allclose(a.state_mean(), b.state_mean(), atol=1e-12)

    def test_known_anchor_positions_option(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=30, n_anchors=2)
        f = EKFSLAM(ds.info, EKFSLAMConfig(use_anchor_positions=True, anchor_std=1e-3))
        # in the state from the start, reported by anchors() once measured
        dims = np.concatenate([f.landmark_dims(int(a)) for a in ds.anchor_ids])
        np.testing.assert_array_equal(f.state_mean()[dims], ds.anchor_positions.ravel())
        np.testing.assert_allclose(f.full_covariance()[np.ix_(dims, dims)], 1e-6 * np.eye(4))
        assert len(f.landmarks()) == 0 and len(f.anchors()) == 0
        default = EKFSLAM(ds.info)
        assert len(default.landmarks()) == 0
        for step in ds.steps():
            f.step(step)
        assert not np.isin(f.landmarks().ids, ds.anchor_ids).any()
        assert len(f.anchors()) == 0  # these 30 steps never measure the two anchors
        np.testing.assert_allclose(f.state_mean()[dims], ds.anchor_positions.ravel(), atol=1e-2)


# --------------------------------------------------------------------- bad input
class TestBadInput:
    @pytest.fixture
    def warm(self):
        ds = circle_dataset(rng=np.random.default_rng(4), n_steps=40)
        return ds, _run(ds, n=30)

    @pytest.mark.parametrize("kind", ["nan", "unknown", "negative", "odo_nan", "cov"])
    def test_data_error_leaves_state_unchanged(self, warm, kind):
        ds, f = warm
        good = ds.step(30)
        before = _state(f)
        ids = np.array(good.landmark_ids)
        z = np.array(good.z)
        R = np.array(good.z_cov)
        u = np.array(good.odometry)
        if kind == "nan":
            z[-1, 1] = np.nan
        elif kind == "unknown":
            ids[-1] = 12345
        elif kind == "negative":
            z[-1, 0] = -0.5
        elif kind == "odo_nan":
            u[0] = np.nan
        elif kind == "cov":
            R[-1] = np.diag([1.0, -1.0])
        bad = Step(index=30, odometry=u, odometry_cov=good.odometry_cov, landmark_ids=ids,
                   z=z, z_cov=R)
        with pytest.raises(DataError) as err:
            f.step(bad)
        assert "step 30" in str(err.value)
        if kind in ("nan", "unknown", "negative", "cov"):
            assert f"landmark {ids[-1]}" in str(err.value)
        _assert_same_state(before, _state(f))
        f.step(good)  # still usable

    def test_numerical_failure_leaves_state_unchanged(self):
        info = DatasetInfo(sensor=RB, initial_pose=np.zeros(3), initial_cov=np.zeros((3, 3)),
                           landmark_ids=np.array([1, 2], dtype=np.int64),
                           anchor_ids=np.array([1], dtype=np.int64),
                           anchor_positions=np.array([[1.0, 0.0]]),
                           domain=Grid(-5, -5, 5, 5, 2, 2))
        f = EKFSLAM(info, EKFSLAMConfig(use_anchor_positions=True))
        f.step(_step(0, [0.5, 0, 0], np.eye(3) * 1e-4, [2], [[1.0, 0.5]], [np.eye(2) * 1e-2]))
        before = _state(f)
        # the predicted pose lands exactly on the anchor's estimate: range zero
        x = f.state_mean()
        u = [1.0 - x[0], 0.0, 0.0] if abs(x[2]) < 1e-15 else None
        assert u is not None
        bad = _step(1, u, np.zeros((3, 3)), [1, 2], [[0.1, 0.0], [1.0, 0.3]],
                    [np.eye(2) * 1e-2] * 2)
        with pytest.raises(EstimationError) as err:
            f.step(bad)
        assert "step 1" in str(err.value) and "key 1" in str(err.value)
        _assert_same_state(before, _state(f))


# --------------------------------------------------------------------- range-only
class TestRangeOnly:
    def test_simulated_range_only_run(self):
        ds = circle_dataset(rng=np.random.default_rng(21), n_steps=300, n_landmarks=8,
                            sensor=RO, sigma_r=0.05, extra_ids=1)
        f = _run(ds)
        s = f.stats()
        est = f.landmarks().merged(f.anchors())
        seen = np.unique(ds.meas_ids)
        assert s["pending"] == 0 and s["initialised"] == len(seen)
        np.testing.assert_array_equal(est.ids, seen)
        assert f.state_dim == 3 + 2 * len(seen)          # every clone marginalised
        err = np.hypot(*(est.mean - ds.true_landmark(est.ids)).T)
        assert err.max() < 0.4, err
        assert s["clones"] > 0

    def test_range_only_pose_nees_reasonable(self):
        """Runs 1000-1019 (200 steps, range-only): the pose ANEES over the last 100 steps
        inside the two-sided 1e-3 chi-square(3 R) / R band [1.52, 5.14].

        Measured over runs 1000-1199, bootstrap over 20-run sets: 3.25 +/- 0.42 (max 5.6);
        the band is 4.2 sd below and 4.5 sd above, P(outside) 1.2e-4. (The former 95% band
        [2.02, 4.17] failed for 2.3% of the sets.)
        """
        nees, lm_nees, M = _nees_runs(20, sensor=RO, n_steps=200)
        lo, hi = scipy.stats.chi2.ppf([0.0005, 0.9995], 3 * 20) / 20
        anees = nees.mean(axis=0)
        assert lo <= anees[-100:].mean() <= hi, anees[-100:].mean()


# --------------------------------------------------------------------- real data
@pytest.mark.slow
def test_victoria_park_prefix_against_batch():
    """1000 steps; landmarks against batch LM (no ground truth). Measured: landmark RMSE
    1.10 m (max 2.65 m), pose RMSE 2.45 m."""
    from tests._simdata import errors_against_prefix_reference, victoria_prefix_reference

    ds = victoria_prefix_reference(1000)[0]
    f = EKFSLAM(ds.info)
    d, pe = errors_against_prefix_reference(f, 1000)
    assert np.sqrt(np.mean(d ** 2)) < 2.5, d
    assert np.sqrt(np.mean(pe ** 2)) < 4.0
    P = f.full_covariance()
    assert np.linalg.eigvalsh(P)[0] > -1e-9 * np.abs(P).max()


@pytest.mark.slow
def test_plaza1_prefix_against_ground_truth():
    """1000 steps of range-only data. Measured: all 4 beacons, errors 4.1 / 2.5 / 3.6 /
    2.5 m (raw ranges are 7 % long), pose RMSE 1.05 m, every clone marginalised."""
    from compare.data.datasets import plaza

    ds = plaza(1).truncated(1000)
    f = EKFSLAM(ds.info)
    poses = []
    for step in ds.steps():
        f.step(step)
        poses.append(f.pose().mean)
    est = f.landmarks().merged(f.anchors())  # the beacons / default trees are anchors
    np.testing.assert_array_equal(est.ids, ds.landmark_ids)
    assert f.state_dim == 3 + 2 * 4
    err = np.hypot(*(est.mean - ds.true_landmark(est.ids)).T)
    assert err.max() < 6.0, err
    pe = np.hypot(*(np.asarray(poses)[:, :2] - ds.true_poses[1:, :2]).T)
    assert np.sqrt(np.mean(pe ** 2)) < 2.0
