"""GTSAM baselines: factor conventions, iSAM2 against batch LM, contract, failures, real data."""

from __future__ import annotations

import importlib.util
import time
import warnings

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.gtsam_smoothers import (
    BatchConfig,
    BatchMapper,
    ConvergenceWarning,
    GraphConfig,
    ISAM2Config,
    ISAM2Mapper,
    batch_reference,
    landmark_key,
    pose_key,
    pose_noise_cov,
)
from hybrid import models
from hybrid.data import Dataset, Grid, SensorKind, Step
from hybrid.errors import DataError, EstimationError
from tests._hyp import examples

HAVE_DATASETS = importlib.util.find_spec("compare.data.datasets") is not None
HAVE_SIMULATE = importlib.util.find_spec("compare.data.simulate") is not None


# --------------------------------------------------------------------------- tiny simulator
def simulate(rng: np.random.Generator, n_steps: int = 200, n_landmarks: int = 12,
             sensor: SensorKind = SensorKind.RANGE_BEARING, max_range: float = 6.0,
             odo_sigma=(0.01, 0.005, 0.004), z_sigma=(0.05, 0.01),
             known_anchors: bool = False, unseen: int = 0) -> Dataset:
    """Circle of radius 4 about (5, 5) in [0, 10]^2 with noisy odometry and measurements.

    ``unseen`` extra landmarks are placed far outside the domain (never in range).
    """
    T = n_steps
    dtheta = 2 * np.pi / 100
    ang = np.pi + dtheta * np.arange(T + 1)  # start at (1, 5) heading down -> counter-clockwise
    true = np.stack([5 + 4 * np.cos(ang), 5 + 4 * np.sin(ang),
                     models.wrap_angle(ang + np.pi / 2)], axis=1)
    lm = np.column_stack([rng.uniform(0.5, 9.5, n_landmarks), rng.uniform(0.5, 9.5, n_landmarks)])
    if unseen:
        lm = np.vstack([lm, np.column_stack([np.full(unseen, 1e3), np.arange(unseen) * 10.0])])
    L = len(lm)
    Q = np.diag(np.asarray(odo_sigma) ** 2)
    u_true = models.between(true[:-1], true[1:])
    odo = u_true + rng.multivariate_normal(np.zeros(3), Q, size=T)
    d = sensor.dim
    R = np.diag(np.asarray(z_sigma[:d]) ** 2)
    offs, ids, zs = [0], [], []
    for t in range(T):
        x = true[t + 1]
        rb = models.range_bearing(x, lm)
        vis = np.flatnonzero((rb[:, 0] < max_range) & (rb[:, 0] > 0.5))
        if sensor is SensorKind.RANGE_BEARING:
            z = rb[vis] + rng.multivariate_normal(np.zeros(2), R, size=len(vis))
            z[:, 1] = models.wrap_angle(z[:, 1])
        else:
            z = rb[vis, :1] + rng.normal(0.0, z_sigma[0], size=(len(vis), 1))
        ids.append(vis)
        zs.append(z)
        offs.append(offs[-1] + len(vis))
    N = offs[-1]
    anchors = np.array([0, 1, 2], dtype=np.int64)
    return Dataset(
        name="tiny", sensor=sensor, initial_pose=true[0].copy(),
        initial_cov=np.diag([1e-6, 1e-6, 1e-8]), odometry=odo,
        odometry_cov=np.tile(Q, (T, 1, 1)), meas_offsets=np.array(offs, dtype=np.int64),
        meas_ids=np.concatenate(ids).astype(np.int64) if N else np.zeros(0, np.int64),
        meas_z=np.concatenate(zs).reshape(N, d), meas_cov=np.tile(R, (N, 1, 1)),
        landmark_ids=np.arange(L, dtype=np.int64), anchor_ids=anchors,
        domain=Grid(0, 0, 10, 10, 20, 20), max_range=max_range, true_poses=true,
        true_landmarks=lm, anchor_positions=lm[anchors].copy() if known_anchors else None)


def run(mapper, dataset: Dataset, finish: bool = True):
    for s in dataset.steps():
        mapper.step(s)
    if finish:
        mapper.finish()
    return mapper


@pytest.fixture(scope="module")
def small_rb() -> Dataset:
    return simulate(np.random.default_rng(1), n_steps=150)


# --------------------------------------------------------------------------- conventions
coord = st.floats(-20, 20, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)


@settings(max_examples=examples(60), deadline=None)
@given(coord, coord, angle, coord, coord)
def test_bearing_range_factor_zero_at_truth(x, y, phi, lx, ly):
    """Our noise-free (range, bearing) built into the factor has zero error at the truth."""
    pose = np.array([x, y, phi])
    lm = np.array([lx, ly])
    if np.hypot(lx - x, ly - y) < 0.1:
        return
    z = models.range_bearing(pose, lm)
    f = gtsam.BearingRangeFactor2D(pose_key(0), landmark_key(7), gtsam.Rot2(z[1]), z[0],
                                   gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.1]))
    v = gtsam.Values()
    v.insert(pose_key(0), gtsam.Pose2(*pose))
    v.insert(landmark_key(7), lm)
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-9)
    fr = gtsam.RangeFactor2D(pose_key(0), landmark_key(7), float(models.range_only(pose, lm)[0]),
                             gtsam.noiseModel.Isotropic.Sigma(1, 0.1))
    np.testing.assert_allclose(fr.unwhitenedError(v), 0.0, atol=1e-9)
    # and the error is not zero for a perturbed measurement: the bearing error is the
    # measured-minus-predicted difference with the sign gtsam uses (predicted - measured)
    f2 = gtsam.BearingRangeFactor2D(pose_key(0), landmark_key(7), gtsam.Rot2(z[1] + 0.01),
                                    z[0] + 0.02, gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.1]))
    np.testing.assert_allclose(f2.unwhitenedError(v), [-0.01, -0.02], atol=1e-9)


@settings(max_examples=examples(40), deadline=None)
@given(angle, st.integers(0, 2**32 - 1))
def test_pose_noise_frame_round_trip(a, seed):
    """The factor-frame covariance rotated back is the original (floors off), PSD always."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    C = A @ A.T + 1e-3 * np.eye(3)
    cfg = GraphConfig(cov_floor_rel=0.0, cov_floor_abs=1e-300)
    out = pose_noise_cov(C, a, cfg)
    J = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(J @ out @ J.T, C, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(pose_noise_cov(C, a, GraphConfig()))[0] > 0


def test_measurement_noise_order_is_bearing_then_range():
    """The mapper's factor whitens a bearing error with the bearing sigma."""
    info = simulate(np.random.default_rng(0), n_steps=1).info
    m = BatchMapper(info)
    R = np.diag([0.5 ** 2, 0.01 ** 2])  # ours: (range, bearing)
    step = Step(0, np.array([0.1, 0, 0]), np.eye(3) * 1e-4, np.array([3]),
                np.array([[2.0, 0.3]]), R[None])
    m.step(step)
    g = m.graph
    f = next(g.at(i) for i in range(g.size()) if isinstance(g.at(i), gtsam.BearingRangeFactor2D))
    sig = np.sqrt(np.diag(np.linalg.inv(f.noiseModel().information() if hasattr(
        f.noiseModel(), "information") else f.noiseModel().R().T @ f.noiseModel().R())))
    np.testing.assert_allclose(sig, [0.01, 0.5], rtol=1e-9)


def test_pose_frames_prior_and_odometry_covariance():
    """Prior alone returns the world-frame initial covariance at a rotated pose, and one step
    gives the linearised propagation J P J^T + J_u Q J_u^T (frame conversions both ways)."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    P0 = A @ A.T * 1e-2 + np.eye(3) * 1e-3
    B = rng.normal(size=(3, 3))
    Q = B @ B.T * 1e-3 + np.eye(3) * 1e-4
    x0 = np.array([1.0, 2.0, 1.1])
    info = simulate(np.random.default_rng(0), n_steps=1).info
    info = type(info)(sensor=info.sensor, initial_pose=x0, initial_cov=P0,
                      landmark_ids=info.landmark_ids, anchor_ids=info.anchor_ids,
                      anchor_positions=None, domain=info.domain)
    u = np.array([0.7, -0.2, 0.9])
    step = Step(0, u, Q, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    for cls, cfg in ((ISAM2Mapper, ISAM2Config(cov_floor_rel=0.0, cov_floor_abs=1e-300)),
                     (BatchMapper, BatchConfig(cov_floor_rel=0.0, cov_floor_abs=1e-300))):
        m = cls(info, cfg)
        m.step(step)
        m.finish()
        new, Jx, Ju = models.compose_jacobians(x0, u)
        expect = Jx @ P0 @ Jx.T + Ju @ Q @ Ju.T
        mean, cov = m.pose()
        np.testing.assert_allclose(mean, new, atol=1e-12)
        np.testing.assert_allclose(cov, expect, rtol=1e-8, atol=1e-14)
        # the pose-0 marginal is the prior itself
        if cls is ISAM2Mapper:
            body = m.isam.marginalCovariance(pose_key(0))
        else:
            body = m._marginals.marginalCovariance(pose_key(0))
        G = np.array([[np.cos(x0[2]), -np.sin(x0[2]), 0], [np.sin(x0[2]), np.cos(x0[2]), 0],
                      [0, 0, 1]])
        np.testing.assert_allclose(G @ body @ G.T, P0, rtol=1e-8, atol=1e-14)


def test_covariance_floor_only_inflates_and_handles_rank_one():
    cfg = GraphConfig()
    v = np.array([[0.1], [0.0], [0.02]])
    rank_one = v @ v.T
    out = pose_noise_cov(rank_one, 0.0, cfg)
    w = np.linalg.eigvalsh(out)
    assert w[0] >= cfg.cov_floor_rel * w[-1] * (1 - 1e-9)
    assert np.all(np.linalg.eigvalsh(out - rank_one) >= -1e-15)
    np.testing.assert_allclose(out, out.T)
    gtsam.noiseModel.Gaussian.Covariance(out)  # does not raise
    np.testing.assert_allclose(pose_noise_cov(np.zeros((3, 3)), 0.3, cfg),
                               np.eye(3) * cfg.cov_floor_abs)


def _agreement(dataset: Dataset):
    isam = run(ISAM2Mapper(dataset.info), dataset)
    batch = run(BatchMapper(dataset.info, BatchConfig(init="dead_reckoning",
                                                      pose_covariance=False,
                                                      landmark_covariance=False)), dataset)
    ti, tb = isam.trajectory(), batch.trajectory()
    li, lb = isam.landmarks(), batch.landmarks()
    np.testing.assert_array_equal(li.ids, lb.ids)
    dpos = np.abs(ti[:, :2] - tb[:, :2]).max()
    dphi = np.abs(models.wrap_angle(ti[:, 2] - tb[:, 2])).max()
    dlm = np.abs(li.mean - lb.mean).max()
    return dpos, dphi, dlm, isam, batch


def test_isam2_after_final_relinearisation_matches_batch(small_rb):
    """Both minimise the same nonlinear least squares; after iSAM2's final relinearisation
    (threshold 1e-6) its linearisation point is within 1e-6 of a stationary point, so a
    Gauss-Newton step from it lands within ~(1e-6)^2 * curvature of the batch optimum.
    The tolerance 1e-3 of the 10 m scene size (1 cm; 1e-3 rad) leaves a wide margin; the
    differences measured here are ~3e-8 (and 3e-4 with the
    per-step threshold 0.01, i.e. without the fine final relinearisation)."""
    dpos, dphi, dlm, isam, batch = _agreement(small_rb)
    scene = 10.0
    assert dpos < 1e-3 * scene and dlm < 1e-3 * scene and dphi < 1e-3, (dpos, dphi, dlm)
    assert isam.stats()["finish_updates"] >= 1
    assert batch.stats()["lm_converged"] == 1.0
    # not trivially equal to dead reckoning: optimisation moved the estimate
    dr = BatchMapper(small_rb.info, BatchConfig(init="dead_reckoning"))
    run(dr, small_rb, finish=False)
    assert np.abs(dr.trajectory()[:, :2] - batch.trajectory()[:, :2]).max() > 1e-3


def test_isam2_without_finish_is_close_but_finish_tightens(small_rb):
    ds = small_rb
    isam = run(ISAM2Mapper(ds.info), ds, finish=False)
    batch = run(BatchMapper(ds.info, BatchConfig(pose_covariance=False,
                                                 landmark_covariance=False)), ds)
    before = np.abs(isam.trajectory()[:, :2] - batch.trajectory()[:, :2]).max()
    isam.finish()
    after = np.abs(isam.trajectory()[:, :2] - batch.trajectory()[:, :2]).max()
    assert after < 1e-2 * before
    assert before < 0.05  # incremental estimate is already close (threshold 0.01)


@pytest.mark.skipif(not HAVE_SIMULATE, reason="compare.data.simulate not available yet")
def test_isam2_matches_batch_on_paper_scenario_k3():
    from compare.data.simulate import PaperScenarioConfig, paper_scenario
    ds = paper_scenario(PaperScenarioConfig(n_anchors=3, n_steps=300),
                        rng=np.random.default_rng(0))
    dpos, dphi, dlm, _, _ = _agreement(ds)
    assert dpos < 1e-2 and dlm < 1e-2 and dphi < 1e-3, (dpos, dphi, dlm)


def test_batch_init_from_isam2_reaches_same_optimum(small_rb):
    ds = small_rb
    a = run(BatchMapper(ds.info, BatchConfig(init="dead_reckoning", landmark_covariance=False)),
            ds)
    b = run(BatchMapper(ds.info, BatchConfig(init="isam2", landmark_covariance=False)), ds)
    np.testing.assert_allclose(a.trajectory(), b.trajectory(), atol=1e-6)
    np.testing.assert_allclose(a.landmarks().mean, b.landmarks().mean, atol=1e-6)
    assert b.stats()["lm_initial_error"] < a.stats()["lm_initial_error"]
    np.testing.assert_allclose(a.pose().cov, b.pose().cov, rtol=1e-5, atol=1e-12)


def test_estimates_are_accurate_against_truth(small_rb):
    ds = small_rb
    m = run(ISAM2Mapper(ds.info), ds)
    est = m.landmarks()
    err = np.linalg.norm(est.mean - ds.true_landmark(est.ids), axis=1)
    # measurement noise 5 cm / 0.01 rad at a few metres, many sightings: errors of a few cm
    assert np.sqrt(np.mean(err ** 2)) < 0.1
    # errors are consistent with the marginal covariances (NEES of 2-D points ~ chi2(2))
    d = est.mean - ds.true_landmark(est.ids)
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(est.cov), d)
    assert nees.mean() < 2 * 3.0


def test_known_anchors_are_held_and_not_reported():
    ds = simulate(np.random.default_rng(2), n_steps=120, known_anchors=True)
    m = run(ISAM2Mapper(ds.info), ds)
    est = m.landmarks()
    assert not np.isin(ds.anchor_ids, est.ids).any()
    vals = m.estimate_values()
    for a, pos in zip(ds.anchor_ids, ds.anchor_positions, strict=True):
        np.testing.assert_allclose(vals.atPoint2(landmark_key(int(a))), pos, atol=1e-3)


def test_isam2_options_qr_and_extra_updates_reach_the_same_optimum(small_rb):
    ds = small_rb.truncated(60)
    ref = run(ISAM2Mapper(ds.info), ds).trajectory()
    for cfg in (ISAM2Config(factorization="QR"), ISAM2Config(extra_updates=2),
                ISAM2Config(relinearize_threshold=0.01, relinearize_skip=1)):
        m = run(ISAM2Mapper(ds.info, cfg), ds)
        np.testing.assert_allclose(m.trajectory(), ref, atol=1e-6)
    assert m.stats()["updates"] == ds.n_steps


def test_batch_before_finish_returns_initial_values_and_warm_starts(small_rb):
    ds = small_rb.truncated(40)
    m = run(BatchMapper(ds.info, BatchConfig(init="dead_reckoning")), ds, finish=False)
    dr = [ds.initial_pose]
    P = ds.initial_cov
    for s in ds.steps():
        new, Jx, Ju = models.compose_jacobians(dr[-1], s.odometry)
        P = Jx @ P @ Jx.T + Ju @ s.odometry_cov @ Ju.T
        dr.append(new)
    dr = np.array(dr)
    np.testing.assert_allclose(m.trajectory(), dr, atol=1e-12)
    mean, cov = m.pose()
    np.testing.assert_allclose(mean, dr[-1], atol=1e-12)
    np.testing.assert_allclose(cov, P, rtol=1e-10)
    est = m.landmarks()
    assert est.cov is None
    first = {}
    for s in ds.steps():
        for lid, z in zip(s.landmark_ids, s.z, strict=True):
            first.setdefault(int(lid), models.inverse_range_bearing(dr[s.index + 1], z))
    np.testing.assert_allclose(est.mean, [first[int(i)] for i in est.ids], atol=1e-12)
    m.finish()
    opt = m.landmarks().mean
    m.step(small_rb.step(40))  # back to initial values, with the optimum kept for old ones
    again = m.landmarks()
    np.testing.assert_allclose(again.mean[np.isin(again.ids, est.ids)], opt, atol=1e-12)
    m.finish()
    full = run(BatchMapper(ds.info, BatchConfig(init="dead_reckoning")), small_rb.truncated(41))
    np.testing.assert_allclose(m.trajectory(), full.trajectory(), atol=1e-6)


# --------------------------------------------------------------------------- contract
@pytest.mark.parametrize("cls", [ISAM2Mapper, BatchMapper])
def test_contract_determinism_psd_and_seen_landmarks(cls):
    ds = simulate(np.random.default_rng(5), n_steps=80, unseen=2)
    outs = []
    for _ in range(2):
        m = run(cls(ds.info, rng=np.random.default_rng(0)), ds)
        assert not np.isin(m.landmarks().ids, ds.anchor_ids).any()
        outs.append((m.pose(), m.landmarks().merged(m.anchors()), m.trajectory()))
    (p1, l1, t1), (p2, l2, t2) = outs
    np.testing.assert_array_equal(p1.mean, p2.mean)
    np.testing.assert_array_equal(p1.cov, p2.cov)
    np.testing.assert_array_equal(l1.mean, l2.mean)
    np.testing.assert_array_equal(l1.cov, l2.cov)
    np.testing.assert_array_equal(t1, t2)
    seen = np.unique(ds.meas_ids)
    np.testing.assert_array_equal(l1.ids, seen)
    assert not np.isin(ds.landmark_ids[-2:], l1.ids).any()  # the unseen ones
    assert t1.shape == (ds.n_steps + 1, 3)
    for c in [p1.cov, *l1.cov]:
        np.testing.assert_array_equal(c, c.T)
        assert np.linalg.eigvalsh(c)[0] > 0
    assert np.all(np.abs(t1[:, 2]) <= np.pi)


def _bad_steps(ds: Dataset):
    s = ds.step(0)
    assert len(s.landmark_ids) > 0
    z = s.z.copy()
    z[0, 0] = np.nan
    yield "not finite", Step(0, s.odometry, s.odometry_cov, s.landmark_ids, z, s.z_cov)
    ids = s.landmark_ids.copy()
    ids[0] = 999
    yield "unknown landmark", Step(0, s.odometry, s.odometry_cov, ids, s.z, s.z_cov)
    z = s.z.copy()
    z[0, 0] = -1.0
    yield "negative range", Step(0, s.odometry, s.odometry_cov, s.landmark_ids, z, s.z_cov)
    q = s.odometry_cov.copy()
    q[0, 0] = -1.0
    yield "odometry covariance", Step(0, s.odometry, q, s.landmark_ids, s.z, s.z_cov)
    yield "out of order", ds.step(1)


@pytest.mark.parametrize("cls", [ISAM2Mapper, BatchMapper])
def test_bad_input_raises_and_leaves_state(cls):
    ds = simulate(np.random.default_rng(6), n_steps=20)
    m = cls(ds.info)
    for what, bad in _bad_steps(ds):
        with pytest.raises(DataError, match=r"step \d+") as e:
            m.step(bad)
        if what in ("not finite", "unknown landmark", "negative range"):
            assert "landmark" in str(e.value)
    assert len(m.landmarks()) == 0
    if cls is ISAM2Mapper:
        assert m.isam.size() == 0
    else:
        assert m.graph.size() == (1 if m.config.init == "dead_reckoning" else 0)  # the prior
    run(m, ds)  # still usable and gives the same answer as a fresh mapper
    fresh = run(cls(ds.info), ds)
    np.testing.assert_array_equal(m.trajectory(), fresh.trajectory())


def test_config_validation():
    with pytest.raises(ValueError, match="relinearize_skip"):
        ISAM2Config(relinearize_skip=0)
    with pytest.raises(ValueError, match="factorization"):
        ISAM2Config(factorization="LU")
    with pytest.raises(ValueError, match="init"):
        BatchConfig(init="zero")
    with pytest.raises(ValueError, match="range_only"):
        BatchConfig(range_only=3)
    with pytest.raises(ValueError, match="anchor_std"):
        BatchConfig(anchor_std=0.0)
    with pytest.raises(TypeError, match="ISAM2Config"):
        ISAM2Mapper(simulate(np.random.default_rng(0), n_steps=1).info, BatchConfig())


# --------------------------------------------------------------------------- failures
def test_gtsam_failure_becomes_estimation_error_with_step_and_key():
    """Range-only with immediate initialisation: a landmark seen once is under-determined."""
    ds = simulate(np.random.default_rng(0), n_steps=30, sensor=SensorKind.RANGE_ONLY)
    m = ISAM2Mapper(ds.info, ISAM2Config(range_only_init="immediate"))
    first = int(np.flatnonzero(np.diff(ds.meas_offsets) > 0)[0])
    for s in ds.steps(0, first):
        m.step(s)
    with pytest.raises(EstimationError) as e:
        m.step(ds.step(first))
    assert e.value.step == first
    lids = ds.step(first).landmark_ids
    assert e.value.key in {f"l{i}" for i in lids}
    assert f"step {first}" in str(e.value) and "Indeterminate" in str(e.value)
    with pytest.raises(EstimationError, match="unusable"):
        m.pose()


def test_batch_marginals_failure_names_key():
    """LM damps an under-determined system without complaint; the marginals cannot."""
    ds = simulate(np.random.default_rng(0), n_steps=30, sensor=SensorKind.RANGE_ONLY)
    first = int(np.flatnonzero(np.diff(ds.meas_offsets) > 0)[0])
    ds = ds.truncated(first + 1)  # the first sighting of each landmark is its only one
    m = run(BatchMapper(ds.info, BatchConfig(init="dead_reckoning", range_only_init="immediate")),
            ds, finish=False)
    with pytest.raises(EstimationError) as e:
        m.finish()
    assert e.value.step == first
    assert e.value.key is not None and e.value.key[0] in "lx"


# --------------------------------------------------------------------------- range-only
def test_range_only_delayed_initialisation():
    ds = simulate(np.random.default_rng(4), n_steps=200, sensor=SensorKind.RANGE_ONLY,
                  z_sigma=(0.05,))
    isam = run(ISAM2Mapper(ds.info), ds)
    batch = run(BatchMapper(ds.info), ds)
    for m in (isam, batch):
        est = m.landmarks().merged(m.anchors())
        assert len(est) >= 10
        err = np.linalg.norm(est.mean - ds.true_landmark(est.ids), axis=1)
        assert err.max() < 0.2, err
        ate = np.sqrt(np.mean(np.sum((m.trajectory()[:, :2] - ds.true_poses[:, :2]) ** 2, 1)))
        assert ate < 0.2
        # every landmark seen enough (and from a spread) is estimated, others pending
        assert m.stats()["landmarks"] + m.stats()["pending_landmarks"] == len(
            np.unique(ds.meas_ids))
    np.testing.assert_allclose(isam.trajectory(), batch.trajectory(), atol=1e-4)


# --------------------------------------------------------------------------- real data
def _victoria() -> Dataset:
    if HAVE_DATASETS:
        from compare.data.datasets import victoria_park
        return victoria_park()
    pytest.skip("compare.data.datasets not available yet")


@pytest.mark.skipif(not HAVE_DATASETS, reason="compare.data.datasets not available yet")
def test_real_data_prefixes_isam2_equals_batch():
    """Shortened prefixes for CI: Victoria Park (300 steps) and Plaza1 (600 steps)."""
    from compare.data.datasets import plaza, victoria_park
    for ds in (victoria_park().truncated(300), plaza(1, calibrate_ranges=True).truncated(600)):
        isam = run(ISAM2Mapper(ds.info), ds)
        batch = run(BatchMapper(ds.info, BatchConfig(landmark_covariance=False)), ds)
        # Plaza's beacons are all anchors: compare the map and the anchors
        li, lb = isam.landmarks().merged(isam.anchors()), batch.landmarks().merged(batch.anchors())
        assert len(li) > 0
        np.testing.assert_array_equal(li.ids, lb.ids)
        assert np.abs(isam.trajectory()[:, :2] - batch.trajectory()[:, :2]).max() < 1e-4
        assert np.abs(li.mean - lb.mean).max() < 1e-4
        for c in li.cov:
            assert np.linalg.eigvalsh(c)[0] > 0


@pytest.mark.slow
def test_victoria_park_batch_full_and_isam2_prefix():
    """Full Victoria Park: batch LM from its default start, iSAM2's estimate (the
    reference), converges to the optimum in a few iterations (measured: 3, error 3,126 ->
    2,339; from dead reckoning LM stops at its 100 iterations at 105,114) and improves on
    iSAM2's own estimate; on a 1000-step prefix, iSAM2 and LM from dead reckoning
    (independent routes) reach the same optimum."""
    ds = _victoria()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)  # converged: no warning
        m = run(BatchMapper(ds.info, BatchConfig(pose_covariance=False,
                                                 landmark_covariance=False)), ds)
    seconds = time.perf_counter() - start
    st = m.stats()
    assert m.config.init == "isam2"
    assert st["lm_iterations"] <= 10 and st["lm_final_error"] < 2400, st
    est = m.landmarks().merged(m.anchors())  # every tree: the map and the 4 anchors
    traj, ids = m.trajectory(), est.ids
    assert traj.shape == (ds.n_steps + 1, 3)
    np.testing.assert_array_equal(ids, np.unique(ds.meas_ids))
    assert st["lm_converged"] == 1.0 and st["lm_final_error"] <= st["lm_initial_error"]
    # the graph is the one gtsam.load2D builds from the file: same error at the optimum
    import gtsam

    from compare.data.datasets import example_data_file
    g, _ = gtsam.load2D(str(example_data_file("victoria_park.txt")))
    v = gtsam.Values()
    for t, pid in enumerate(ds.pose_ids):
        v.insert(int(pid), gtsam.Pose2(*traj[t]))
    for lid, p in zip(est.ids, est.mean, strict=True):
        v.insert(landmark_key(int(lid)), p)
    prior_free = st["lm_final_error"] - m.graph.at(0).error(m._result)
    assert abs(g.error(v) - prior_free) < 1e-3 * prior_free, (g.error(v), prior_free)

    pre = ds.truncated(1000)
    isam = run(ISAM2Mapper(pre.info, ISAM2Config(landmark_covariance=False)), pre)
    tb, ib, pb = batch_reference(pre, BatchConfig(init="dead_reckoning", pose_covariance=False,
                                                  landmark_covariance=False))
    li = isam.landmarks().merged(isam.anchors())
    np.testing.assert_array_equal(li.ids, ib)
    assert np.abs(isam.trajectory()[:, :2] - tb[:, :2]).max() < 1e-3
    assert np.abs(li.mean - pb).max() < 1e-3
    print(f"victoria batch (isam2 init) {seconds:.1f} s total, LM {st['lm_seconds']:.1f} s, "
          f"{st['lm_iterations']:.0f} it, error {st['lm_initial_error']:.1f} -> "
          f"{st['lm_final_error']:.1f}")


@pytest.mark.slow
def test_plaza1_range_only_against_ground_truth():
    """Plaza1 with RangeFactor2D. With the raw ranges (7 % scale error, see
    compare.data.datasets.plaza) the smoother can only do a little better than dead reckoning;
    with the scale-calibrated ranges it must be clearly better, and iSAM2 on a prefix must
    agree with batch LM on that prefix."""
    if not HAVE_DATASETS:
        pytest.skip("compare.data.datasets not available yet")
    from compare.data.datasets import plaza
    from hybrid.models import compose_chain as dead_reckoning

    def ate(traj, truth):
        return float(np.sqrt(np.mean(np.sum((traj[:, :2] - truth[:, :2]) ** 2, axis=1))))

    out = {}
    for cal in (False, True):
        ds = plaza(1, calibrate_ranges=cal)
        assert ds.sensor is SensorKind.RANGE_ONLY
        # from dead reckoning: on Plaza it reaches the optimum of the iSAM2 start (error
        # 135.609 on Plaza1 either way) in a tenth of the time
        batch = run(BatchMapper(ds.info, BatchConfig(landmark_covariance=False,
                                                     init="dead_reckoning")), ds)
        assert batch.stats()["lm_converged"] == 1.0
        est = batch.landmarks().merged(batch.anchors())  # Plaza's beacons are anchors
        assert len(est) == 4
        out[cal] = (ate(batch.trajectory(), ds.true_poses),
                    np.linalg.norm(est.mean - ds.true_landmark(est.ids), axis=1),
                    ate(dead_reckoning(ds.initial_pose, ds.odometry), ds.true_poses))
    (a_raw, b_raw, dr), (a_cal, b_cal, _) = out[False], out[True]
    assert a_raw < dr
    assert a_cal < 0.5 * dr and a_cal < 1.0 and b_cal.max() < 1.5, (a_cal, b_cal)
    pre = plaza(1, calibrate_ranges=True).truncated(3000)
    isam = run(ISAM2Mapper(pre.info, ISAM2Config(landmark_covariance=False)), pre)
    tb, _, _ = batch_reference(pre, BatchConfig(pose_covariance=False,
                                                landmark_covariance=False))
    assert np.abs(isam.trajectory()[:, :2] - tb[:, :2]).max() < 1e-3
    print(f"plaza1 DR ATE {dr:.3f} m; batch raw ranges ATE {a_raw:.3f} m beacons {b_raw}; "
          f"calibrated ATE {a_cal:.3f} m beacons {b_cal}; "
          f"isam2 prefix ATE {ate(isam.trajectory(), pre.true_poses):.3f} m")
