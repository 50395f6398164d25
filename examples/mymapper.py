"""A complete mapper of one's own, plugged into the harness without registering it.

Dead reckoning for the pose (odometry composed from the initial pose, covariance
propagated through the motion Jacobians) and, per landmark, the running mean of the
world-frame projections of its range-bearing sightings from the dead-reckoned poses.
Anchors are never put in the map (the contract); range-only data places no landmark.

Run it against the registered methods from the repository root::

    splam compare --scenario paper --methods examples.mymapper:MyMapper dead_reckoning
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, SensorKind, Step, symmetric_part
from hybrid.models import compose_jacobians, inverse_range_bearing, wrap_angle


class MyMapper(Mapper):
    """Dead-reckoned pose; landmarks at the mean of their sightings' projections."""

    name: ClassVar[str] = "mymapper"

    def __init__(self, info: DatasetInfo, config: None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)   # validates config (none here), keeps info
        self._mean = np.array(info.initial_pose, dtype=float)
        self._mean[2] = wrap_angle(self._mean[2])
        self._cov = np.array(info.initial_cov, dtype=float)
        self._ids = np.asarray(info.landmark_ids, dtype=np.int64)   # sorted
        self._sum = np.zeros((len(self._ids), 2))
        self._count = np.zeros(len(self._ids), dtype=np.int64)
        self._mappable = ~np.isin(self._ids, info.anchor_ids)

    def _update(self, step: Step) -> None:
        """Integrate the odometry, then add the projections of the step's sightings."""
        new, J_x, J_u = compose_jacobians(self._mean, step.odometry)
        Q = np.asarray(step.odometry_cov, dtype=float)
        cov = symmetric_part(J_x @ self._cov @ J_x.T + J_u @ Q @ J_u.T)
        self._mean, self._cov = new, cov
        if len(step.landmark_ids) and self.info.sensor is SensorKind.RANGE_BEARING:
            idx = np.searchsorted(self._ids, np.asarray(step.landmark_ids, dtype=np.int64))
            proj = np.asarray(inverse_range_bearing(new, step.z), dtype=float).reshape(-1, 2)
            np.add.at(self._sum, idx, proj)
            np.add.at(self._count, idx, 1)

    def pose(self) -> PoseEstimate:
        return PoseEstimate(self._mean.copy(), self._cov.copy())

    def landmarks(self) -> LandmarkEstimates:
        sel = np.flatnonzero((self._count > 0) & self._mappable)
        mean = self._sum[sel] / self._count[sel, None]
        return LandmarkEstimates(ids=self._ids[sel].copy(), mean=mean)
