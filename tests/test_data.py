"""The shared data model: Grid geometry, Dataset validation, Step checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hybrid.data import Dataset, Grid, SensorKind, Step, check_covariance
from hybrid.errors import DataError


def tiny_dataset(**overrides) -> Dataset:
    """Three steps, two landmarks, range-bearing; overrides replace fields."""
    T = 3
    fields = dict(
        name="tiny", sensor=SensorKind.RANGE_BEARING,
        initial_pose=np.zeros(3), initial_cov=np.eye(3) * 1e-4,
        odometry=np.tile([0.1, 0.0, 0.01], (T, 1)),
        odometry_cov=np.tile(np.eye(3) * 1e-4, (T, 1, 1)),
        meas_offsets=np.array([0, 1, 3, 4]),
        meas_ids=np.array([3, 3, 7, 7]),
        meas_z=np.array([[2.0, 0.1], [2.1, 0.2], [3.0, -1.0], [2.9, -1.1]]),
        meas_cov=np.tile(np.diag([0.01, 0.001]), (4, 1, 1)),
        landmark_ids=np.array([3, 7]), anchor_ids=np.array([3]),
        domain=Grid(-5, -5, 5, 5, 20, 20),
        times=np.arange(T + 1) * 0.1,
    )
    fields.update(overrides)
    return Dataset(**fields)


class TestGrid:
    def test_cell_index_and_centres(self):
        g = Grid(0, 0, 10, 10, 20, 20)
        assert g.cell_size == (0.5, 0.5)
        assert g.cell_index([0.1, 0.1]) == 0
        assert g.cell_index([0.6, 0.1]) == 1
        assert g.cell_index([0.1, 0.6]) == 20
        assert g.cell_index([10.0, 10.0]) == 399  # the outer boundary belongs to the last cell
        assert g.cell_index([-0.01, 5]) == -1 and g.cell_index([5, 10.01]) == -1
        assert g.cell_index([np.nan, 5]) == -1
        np.testing.assert_allclose(g.centres([0, 21]), [[0.25, 0.25], [0.75, 0.75]])

    @given(st.floats(0, 10), st.floats(0, 10))
    def test_centre_of_cell_contains_point(self, x, y):
        g = Grid(0, 0, 10, 10, 20, 20)
        c = g.centres(g.cell_index([x, y]))
        assert abs(c[0] - x) <= 0.25 + 1e-12 and abs(c[1] - y) <= 0.25 + 1e-12

    def test_refine_and_roundtrip(self):
        g = Grid(0, 0, 10, 10, 20, 20).refine(2)
        assert (g.nx, g.ny) == (40, 40)
        assert Grid.from_array(g.as_array()) == g
        with pytest.raises(DataError):
            g.refine(0)

    @pytest.mark.parametrize("args", [(0, 0, 0, 1, 1, 1), (0, 0, 1, 1, 0, 1),
                                      (0, 0, np.inf, 1, 1, 1), (0, 0, 1, 1, 1.5, 1)])
    def test_bad_grid(self, args):
        with pytest.raises(DataError):
            Grid(*args)


class TestCovariance:
    def test_accepts_psd_and_singular(self):
        check_covariance(np.diag([1.0, 0.0]), "c")
        with pytest.raises(DataError, match="positive definite"):
            check_covariance(np.diag([1.0, 0.0]), "c", allow_singular=False)

    @pytest.mark.parametrize("c, msg", [
        (np.array([[1.0, 0.5], [0.4, 1.0]]), "not symmetric"),
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "not positive semi-definite"),
        (np.array([[np.nan, 0.0], [0.0, 1.0]]), "non-finite"),
    ])
    def test_rejects(self, c, msg):
        with pytest.raises(DataError, match=msg):
            check_covariance(c, "c", step=4, landmark=9)
        with pytest.raises(DataError, match="step 4, landmark 9"):
            check_covariance(c, "c", step=4, landmark=9)


class TestDataset:
    def test_valid_and_steps(self):
        ds = tiny_dataset()
        assert ds.n_steps == 3 and ds.n_measurements == 4
        steps = list(ds.steps())
        assert [len(s.landmark_ids) for s in steps] == [1, 2, 1]
        assert steps[1].landmark_ids.tolist() == [3, 7]
        assert steps[2].time == pytest.approx(0.3)
        assert ds.step_of(0) == 0 and ds.step_of(2) == 1 and ds.step_of(3) == 2
        short = ds.truncated(2)
        assert short.n_steps == 2 and short.n_measurements == 3

    def test_nan_measurement_names_step_and_landmark(self):
        z = tiny_dataset().meas_z.copy()
        z[2, 1] = np.nan
        with pytest.raises(DataError, match="step 1, landmark 7: measurement is not finite"):
            tiny_dataset(meas_z=z)

    def test_infinite_odometry(self):
        u = tiny_dataset().odometry.copy()
        u[2, 0] = np.inf
        with pytest.raises(DataError, match="step 2: odometry is not finite"):
            tiny_dataset(odometry=u)

    def test_negative_range(self):
        z = tiny_dataset().meas_z.copy()
        z[3, 0] = -1.0
        with pytest.raises(DataError, match="step 2, landmark 7: negative range"):
            tiny_dataset(meas_z=z)

    def test_unknown_landmark(self):
        with pytest.raises(DataError, match="step 1, landmark 5: unknown landmark id"):
            tiny_dataset(meas_ids=np.array([3, 5, 7, 7]))

    def test_steps_out_of_order(self):
        with pytest.raises(DataError, match="step 1: steps out of order"):
            tiny_dataset(times=np.array([0.0, 0.2, 0.1, 0.3]))

    def test_bad_covariances(self):
        c = tiny_dataset().odometry_cov.copy()
        c[1, 0, 0] = -1.0
        with pytest.raises(DataError, match="step 1: odometry covariance"):
            tiny_dataset(odometry_cov=c)
        r = tiny_dataset().meas_cov.copy()
        r[3] = np.zeros((2, 2))
        with pytest.raises(DataError, match="step 2, landmark 7: measurement covariance"):
            tiny_dataset(meas_cov=r)

    def test_anchor_must_be_landmark(self):
        with pytest.raises(DataError, match="landmark 4: anchor id"):
            tiny_dataset(anchor_ids=np.array([4]))

    def test_shape_mismatch(self):
        with pytest.raises(DataError, match="measurement arrays"):
            tiny_dataset(meas_z=np.zeros((4, 1)) + 1.0)

    def test_true_landmark_lookup(self):
        ds = tiny_dataset(true_landmarks=np.array([[1.0, 2.0], [3.0, 4.0]]))
        np.testing.assert_array_equal(ds.true_landmark([7, 3]), [[3.0, 4.0], [1.0, 2.0]])
        with pytest.raises(DataError, match="landmark 5"):
            ds.true_landmark([5])


class TestCheckStep:
    def _step(self, **kw):
        fields = dict(index=11, odometry=np.array([0.1, 0, 0]), odometry_cov=np.eye(3) * 1e-3,
                      landmark_ids=np.array([3, 7]), z=np.array([[1.0, 0.1], [2.0, 0.2]]),
                      z_cov=np.tile(np.eye(2) * 0.01, (2, 1, 1)))
        fields.update(kw)
        return Step(**fields)

    def test_ok(self):
        tiny_dataset().info.check_step(self._step())

    @pytest.mark.parametrize("kw, msg", [
        (dict(landmark_ids=np.array([3, 8])), "step 11, landmark 8: unknown landmark id"),
        (dict(z=np.array([[1.0, np.nan], [2.0, 0.2]])), "step 11, landmark 3: measurement is not"),
        (dict(z=np.array([[1.0, 0.1], [-2.0, 0.2]])), "step 11, landmark 7: negative range"),
        (dict(odometry=np.array([np.nan, 0, 0])), "step 11: odometry is not finite"),
        (dict(odometry_cov=-np.eye(3)), "step 11: odometry covariance"),
        (dict(z_cov=np.tile(np.array([[1.0, 2.0], [2.0, 1.0]]), (2, 1, 1))),
         "step 11, landmark 3: measurement covariance"),
        (dict(z=np.zeros((2, 3))), "step 11: measurement arrays disagree"),
    ])
    def test_rejects(self, kw, msg):
        with pytest.raises(DataError, match=msg):
            tiny_dataset().info.check_step(self._step(**kw))
