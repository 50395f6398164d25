"""Deliberately broken mappers: the harness must record them as failed and go on.

Used through the method spec ``"tests.failing_mapper:FailingMapper"``.
"""

from __future__ import annotations

import os

import numpy as np

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import Step
from hybrid.models import compose


class FailingMapper(Mapper):
    """Raises inside ``_update`` at step ``fail_at`` (3 by default): the harness must record it."""

    name = "failing"

    def __init__(self, info, config=None, *, rng=None):
        super().__init__(info, config, rng=rng)
        self._pose = np.array(info.initial_pose, dtype=float)

    def _update(self, step: Step) -> None:
        if step.index >= 3:
            raise RuntimeError(f"deliberate failure at step {step.index}")
        self._pose = compose(self._pose, step.odometry)

    def pose(self) -> PoseEstimate:
        return PoseEstimate(self._pose.copy(), None)

    def landmarks(self) -> LandmarkEstimates:
        return LandmarkEstimates(ids=np.zeros(0, np.int64), mean=np.zeros((0, 2)))


class CrashingMapper(FailingMapper):
    """Kills its own process in ``_update`` (as an out-of-memory kill would)."""

    name = "crashing"

    def _update(self, step: Step) -> None:
        if step.index >= 2:
            os._exit(3)
        super()._update(step)


class WarningMapper(FailingMapper):
    """Never fails; warns once at construction (a diagnostic the report must show)."""

    name = "warning"

    def __init__(self, info, config=None, *, rng=None):
        import warnings

        super().__init__(info, config, rng=rng)
        warnings.warn("test diagnostic: only one anchor", UserWarning, stacklevel=2)

    def _update(self, step: Step) -> None:
        self._pose = compose(self._pose, step.odometry)


class SlowMapper(WarningMapper):
    """Sleeps ``SPLAM_TEST_SLEEP`` seconds (default 0.05) per step; writes its process id to
    ``SPLAM_TEST_PIDFILE`` when that is set (for the orphaned-worker test)."""

    name = "slow"

    def __init__(self, info, config=None, *, rng=None):
        super().__init__(info, config, rng=rng)
        path = os.environ.get("SPLAM_TEST_PIDFILE")
        if path:
            with open(path, "w") as f:
                f.write(str(os.getpid()))

    def _update(self, step: Step) -> None:
        import time

        time.sleep(float(os.environ.get("SPLAM_TEST_SLEEP", "0.05")))
        super()._update(step)


class CountingMapper(WarningMapper):
    """Counts the contract calls the harness makes (``stats()`` reports them)."""

    name = "counting"

    def __init__(self, info, config=None, *, rng=None):
        super().__init__(info, config, rng=rng)
        self.calls = {"landmarks": 0, "landmark_means": 0, "pose": 0, "pose_mean": 0}

    def pose(self) -> PoseEstimate:
        self.calls["pose"] += 1
        return PoseEstimate(self._pose.copy(), np.eye(3) * 1e-2)

    def pose_mean(self):
        self.calls["pose_mean"] += 1
        return self._pose.copy()

    def landmarks(self) -> LandmarkEstimates:
        self.calls["landmarks"] += 1
        return super().landmarks()

    def landmark_means(self) -> LandmarkEstimates:
        self.calls["landmark_means"] += 1
        return super().landmarks()

    def stats(self) -> dict[str, float]:
        return {f"calls_{k}": float(v) for k, v in self.calls.items()}
