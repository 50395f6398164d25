"""A small self-contained simulator for the EKF-SLAM / FastSLAM tests only.

It follows exactly the generative model the filters assume, so that
consistency tests can be exact:

* true body-frame increment ``u_true`` along a circle (constant per step),
  odometry handed to the mapper ``u = u_true + N(0, Q)``;
* ``x_{t+1} = compose(x_t, u_true)``;
* at pose ``t + 1``, every landmark within ``max_range`` is measured,
  ``z = h(x_{t+1}, l) + N(0, R)`` (bearing wrapped); range-only ranges are
  ``|l - p| + N(0, sigma_r^2)`` (clipped at 0, which the noise levels used
  never reach).
"""

from __future__ import annotations

import functools

import numpy as np

from hybrid.data import Dataset, Grid, SensorKind
from hybrid.models import compose, range_bearing, range_only, wrap_angle


def circle_dataset(*, rng: np.random.Generator, n_steps: int = 150,
                   landmarks: np.ndarray | None = None, n_landmarks: int = 8,
                   sensor: SensorKind = SensorKind.RANGE_BEARING,
                   radius: float = 4.0, centre: tuple[float, float] = (5.0, 5.0),
                   step_length: float = 0.2, odo_sigma: tuple[float, float, float] = (
                       0.01, 0.01, 0.005),
                   sigma_r: float = 0.05, sigma_b: float = 0.01, max_range: float = 4.0,
                   initial_sigma: float = 0.0, n_anchors: int = 1,
                   landmark_ids: np.ndarray | None = None,
                   extra_ids: int = 1) -> Dataset:
    """A counter-clockwise circle around ``centre`` starting at its left-most point.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_steps : int
    landmarks : ndarray, shape (L, 2), optional
        Landmark positions; drawn uniformly in [0.5, 9.5]^2 when omitted.
    n_landmarks : int
        Number drawn when ``landmarks`` is omitted.
    sensor : SensorKind
    step_length : float
        Arc length per step.
    odo_sigma : (float, float, float)
        Odometry noise standard deviations ``(dx, dy, dphi)``.
    sigma_r, sigma_b : float
        Range and bearing noise.
    max_range : float
    initial_sigma : float
        Initial pose standard deviation (position and heading); the true
        start is drawn from it.
    n_anchors : int
        The first ``n_anchors`` landmarks are anchors.
    landmark_ids : ndarray, optional
        Ids of the landmarks (default 10, 20, 30, ...).
    extra_ids : int
        Additional ids that exist but are never placed (never seen).
    """
    if landmarks is None:
        landmarks = rng.uniform(0.5, 9.5, size=(n_landmarks, 2))
    landmarks = np.asarray(landmarks, dtype=float)
    L = len(landmarks)
    if landmark_ids is None:
        landmark_ids = 10 * (np.arange(L + extra_ids) + 1)
    landmark_ids = np.asarray(landmark_ids, dtype=np.int64)
    dth = step_length / radius
    u_true = np.array([radius * np.sin(dth), radius * (1 - np.cos(dth)), dth])
    start = np.array([centre[0] - radius, centre[1], -np.pi / 2])
    P0 = np.diag([initial_sigma ** 2] * 3)
    x = start + (rng.standard_normal(3) * initial_sigma if initial_sigma > 0 else 0.0)
    Q = np.diag(np.square(odo_sigma))
    poses = [x]
    odo = np.empty((n_steps, 3))
    offsets = [0]
    ids, zs, covs = [], [], []
    d = sensor.dim
    Rm = np.diag([sigma_r ** 2, sigma_b ** 2])[:d, :d]
    for t in range(n_steps):
        odo[t] = u_true + rng.standard_normal(3) * np.asarray(odo_sigma)
        x = compose(x, u_true)
        poses.append(x)
        dist = np.hypot(*(landmarks - x[:2]).T)
        vis = np.flatnonzero(dist <= max_range)
        if sensor is SensorKind.RANGE_BEARING:
            zz = range_bearing(x, landmarks[vis]) if vis.size else np.zeros((0, 2))
            zz = zz + rng.standard_normal(zz.shape) * np.array([sigma_r, sigma_b])
            zz[:, 1] = wrap_angle(zz[:, 1])
        else:
            zz = range_only(x, landmarks[vis]) if vis.size else np.zeros((0, 1))
            zz = zz + rng.standard_normal(zz.shape) * sigma_r
        zz[:, 0] = np.abs(zz[:, 0])
        ids.append(landmark_ids[vis])
        zs.append(zz)
        covs.append(np.broadcast_to(Rm, (vis.size, d, d)))
        offsets.append(offsets[-1] + vis.size)
    true_lm = np.full((len(landmark_ids), 2), np.nan)
    true_lm[:L] = landmarks
    return Dataset(
        name="test-circle", sensor=sensor, initial_pose=start.copy(), initial_cov=P0,
        odometry=odo, odometry_cov=np.broadcast_to(Q, (n_steps, 3, 3)).copy(),
        meas_offsets=np.asarray(offsets, dtype=np.int64),
        meas_ids=np.concatenate(ids).astype(np.int64),
        meas_z=np.concatenate(zs).reshape(-1, d), meas_cov=np.concatenate(covs).reshape(-1, d, d),
        landmark_ids=landmark_ids, anchor_ids=landmark_ids[:n_anchors],
        domain=Grid(0.0, 0.0, 10.0, 10.0, 20, 20), max_range=max_range,
        true_poses=np.asarray(poses), true_landmarks=true_lm,
        anchor_positions=landmarks[:n_anchors].copy(),
    )


@functools.lru_cache(maxsize=2)
def victoria_prefix_reference(n_steps: int):
    """Victoria Park's first ``n_steps`` steps and their batch-LM reference (cached).

    Returns
    -------
    dataset, trajectory (T + 1, 3), landmark ids (n,), landmark positions (n, 2)
    """
    from baselines.gtsam_smoothers import batch_reference
    from compare.data.datasets import victoria_park

    ds = victoria_park().truncated(n_steps)
    traj, ids, pos = batch_reference(ds)
    return ds, traj, ids, pos


def errors_against_prefix_reference(mapper, n_steps: int):
    """Run ``mapper`` (constructed on :func:`victoria_prefix_reference`'s dataset) over it;
    the landmark errors (map and anchors, every reference tree, in id order) and the
    per-step position errors against the batch reference, shapes (n,) and (T,)."""
    ds, traj, ids, pos = victoria_prefix_reference(n_steps)
    poses = []
    for step in ds.steps():
        mapper.step(step)
        poses.append(mapper.pose().mean)
    est = mapper.landmarks().merged(mapper.anchors())  # the default trees are anchors
    np.testing.assert_array_equal(est.ids, ids)
    d = np.hypot(*(est.mean - pos).T)
    pe = np.hypot(*(np.asarray(poses)[:, :2] - traj[1:, :2]).T)
    return d, pe
