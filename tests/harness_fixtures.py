"""Test-only fixtures for the harness and the dead-reckoning baseline.

``tiny_dataset`` is a small, fully specified generative model (independent of
``compare.data.simulate``) so that the harness tests and the Monte Carlo checks of
the dead-reckoning covariances do not depend on another module's choices.
"""

from __future__ import annotations

import numpy as np

from hybrid.data import Dataset, Grid, SensorKind
from hybrid.models import compose, range_bearing, range_only


def tiny_dataset(rng: np.random.Generator, *, n_steps: int = 30, n_landmarks: int = 6,
                 sensor: str = "range_bearing", odo_sigma=(0.03, 0.01, 0.01),
                 z_sigma=(0.05, 0.02), init_sigma=(0.01, 0.01, 0.005), radius: float = 3.0,
                 step_length: float = 0.4, max_range: float = float("inf"),
                 n_anchors: int = 1, noise_free: bool = False,
                 duplicate_first: bool = False, size: int | None = None,
                 family: str | None = None) -> Dataset:
    """A robot on a circle of ``radius`` around (5, 5) seeing landmarks within ``max_range``.

    The true path is the commanded increment plus Gaussian noise with the
    covariance the dataset declares; measurements are the noise-free model
    plus Gaussian noise of the declared covariance; the true initial pose is
    drawn from the declared initial covariance. ``noise_free`` keeps the
    declared covariances but draws no noise. ``duplicate_first`` repeats each
    step's first measurement (with fresh noise), to exercise repeated sightings.
    ``size`` (if given) replaces ``n_landmarks`` and ``family`` is only a label, so that
    the harness's scaling-sweep logic can be tested on this generator.
    """
    if size is not None:
        n_landmarks = int(size)
    sk = SensorKind(sensor)
    d = sk.dim
    init_cov = np.diag(np.square(init_sigma))
    Q = np.diag(np.square(odo_sigma))
    R = np.diag(np.square(z_sigma[:d]))
    scale = 0.0 if noise_free else 1.0
    pose0 = np.array([5.0 + radius, 5.0, np.pi / 2])
    u = np.array([step_length, 0.0, step_length / radius])
    ang = rng.uniform(0, 2 * np.pi, n_landmarks)
    rad = rng.uniform(0.3 * radius, 1.4 * radius, n_landmarks)
    landmarks = np.stack([5 + rad * np.cos(ang), 5 + rad * np.sin(ang)], axis=1)
    ids = np.arange(10, 10 + n_landmarks, dtype=np.int64)
    truth = np.empty((n_steps + 1, 3))
    truth[0] = pose0 + scale * rng.multivariate_normal(np.zeros(3), init_cov)
    noise = scale * rng.multivariate_normal(np.zeros(3), Q, size=n_steps)
    for t in range(n_steps):
        truth[t + 1] = compose(truth[t], u + noise[t])
    off, mid, mz = [0], [], []
    for t in range(n_steps):
        p = truth[t + 1]
        zz = (range_bearing(p, landmarks) if sk is SensorKind.RANGE_BEARING
              else range_only(p, landmarks))
        seen = np.flatnonzero(zz[:, 0] <= max_range)
        if duplicate_first and len(seen):
            seen = np.concatenate([seen[:1], seen])
        z = zz[seen] + scale * rng.multivariate_normal(np.zeros(d), R, size=len(seen))
        z[:, 0] = np.abs(z[:, 0])
        mid.append(ids[seen])
        mz.append(z)
        off.append(off[-1] + len(seen))
    N = off[-1]
    return Dataset(
        name=f"tiny_{sk.value}", sensor=sk, initial_pose=pose0, initial_cov=init_cov,
        odometry=np.tile(u, (n_steps, 1)), odometry_cov=np.tile(Q, (n_steps, 1, 1)),
        meas_offsets=np.asarray(off, dtype=np.int64),
        meas_ids=np.concatenate(mid).astype(np.int64) if mid else np.zeros(0, np.int64),
        meas_z=np.concatenate(mz).reshape(N, d) if mz else np.zeros((0, d)),
        meas_cov=np.tile(R, (N, 1, 1)), landmark_ids=ids, anchor_ids=ids[:n_anchors],
        domain=Grid(0.0, 0.0, 10.0, 10.0, 20, 20), max_range=max_range,
        times=0.1 * np.arange(n_steps + 1), true_poses=truth, true_landmarks=landmarks,
        meta={"generator": "tests.harness_fixtures.tiny_dataset", "n_steps": n_steps,
              "family": family or ""},
    )
