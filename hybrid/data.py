"""The data model every method and the harness share (design section 4).

A :class:`Dataset` holds a whole run as flat arrays (struct of arrays, so that a
100,000-landmark run stays cheap), and hands it to a mapper one :class:`Step`
at a time.

Step convention: step ``t`` (0-based, ``t < n_steps``) carries the odometry
increment from pose ``t`` to pose ``t + 1`` and the measurements taken *at*
pose ``t + 1``. A dataset with ``T`` steps therefore has ``T + 1`` poses.

This module does no I/O; saving and loading live in :mod:`compare.io`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid.errors import DataError

__all__ = ["SensorKind", "Grid", "Step", "DatasetInfo", "Dataset", "check_covariance",
           "symmetric_part"]


class SensorKind(StrEnum):
    """Which measurement model the dataset's ``z`` follows."""

    RANGE_BEARING = "range_bearing"  # z = (range, bearing), shape (2,)
    RANGE_ONLY = "range_only"  # z = (range,), shape (1,)

    @property
    def dim(self) -> int:
        """Dimension of one measurement."""
        return 2 if self is SensorKind.RANGE_BEARING else 1


@dataclass(frozen=True)
class Grid:
    """Uniform axis-aligned grid over the rectangle ``[x_min, x_max] x [y_min, y_max]``.

    Cells are numbered row-major from the lower-left corner:
    ``flat = iy * nx + ix``.

    Parameters
    ----------
    x_min, y_min, x_max, y_max : float
        Rectangle corners, world units.
    nx, ny : int
        Number of cells along x and y.
    """

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        vals = (self.x_min, self.y_min, self.x_max, self.y_max)
        if not all(np.isfinite(vals)):
            raise DataError(f"grid corners must be finite, got {vals}")
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise DataError(f"grid must have positive extent, got {vals}")
        if int(self.nx) != self.nx or int(self.ny) != self.ny or self.nx < 1 or self.ny < 1:
            raise DataError(f"grid needs positive integer cell counts, got nx={self.nx}, "
                            f"ny={self.ny}")

    @property
    def n_cells(self) -> int:
        """Number of cells, ``nx * ny``."""
        return int(self.nx * self.ny)

    @property
    def cell_size(self) -> tuple[float, float]:
        """Cell width and height."""
        return ((self.x_max - self.x_min) / self.nx, (self.y_max - self.y_min) / self.ny)

    @property
    def edges_x(self) -> NDArray[np.float64]:
        """Cell edges along x, shape (nx + 1,)."""
        return np.linspace(self.x_min, self.x_max, self.nx + 1)

    @property
    def edges_y(self) -> NDArray[np.float64]:
        """Cell edges along y, shape (ny + 1,)."""
        return np.linspace(self.y_min, self.y_max, self.ny + 1)

    def cell_ij(self, xy: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Column and row index of the cell holding each point; -1 outside the grid.

        Parameters
        ----------
        xy : array_like, shape (..., 2)

        Returns
        -------
        ix, iy : ndarray of int, shape (...,)
        """
        xy = np.asarray(xy, dtype=float)
        w, h = self.cell_size
        fx = (xy[..., 0] - self.x_min) / w
        fy = (xy[..., 1] - self.y_min) / h
        inside = (fx >= 0) & (fx <= self.nx) & (fy >= 0) & (fy <= self.ny)
        # outside points (NaN included) are zeroed before the cast, then set to -1
        ix = np.minimum(np.floor(np.where(inside, fx, 0.0)), self.nx - 1).astype(np.int64)
        iy = np.minimum(np.floor(np.where(inside, fy, 0.0)), self.ny - 1).astype(np.int64)
        return np.where(inside, ix, -1), np.where(inside, iy, -1)

    def cell_index(self, xy: ArrayLike) -> NDArray[np.int64]:
        """Flat index of the cell holding each point; -1 outside the grid.

        Points on the outer boundary belong to the boundary cell.

        Parameters
        ----------
        xy : array_like, shape (..., 2)

        Returns
        -------
        ndarray of int, shape (...,)
        """
        ix, iy = self.cell_ij(xy)
        return np.where(ix >= 0, iy * self.nx + ix, -1)

    def centres(self, flat: ArrayLike | None = None) -> NDArray[np.float64]:
        """Cell centres.

        Parameters
        ----------
        flat : array_like of int, optional
            Flat cell indices; all cells when omitted.

        Returns
        -------
        ndarray, shape (..., 2)
        """
        if flat is None:
            flat = np.arange(self.n_cells)
        flat = np.asarray(flat, dtype=np.int64)
        if np.any((flat < 0) | (flat >= self.n_cells)):
            raise DataError(f"cell index out of range [0, {self.n_cells})")
        w, h = self.cell_size
        iy, ix = np.divmod(flat, self.nx)
        return np.stack([self.x_min + (ix + 0.5) * w, self.y_min + (iy + 0.5) * h], axis=-1)

    def refine(self, factor: int) -> Grid:
        """The same rectangle with every cell split ``factor x factor`` times."""
        if int(factor) != factor or factor < 1:
            raise DataError(f"refinement factor must be a positive integer, got {factor}")
        return Grid(self.x_min, self.y_min, self.x_max, self.y_max,
                    self.nx * int(factor), self.ny * int(factor))

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Whether each point lies in the closed rectangle, shape (...,)."""
        xy = np.asarray(xy, dtype=float)
        return ((xy[..., 0] >= self.x_min) & (xy[..., 0] <= self.x_max)
                & (xy[..., 1] >= self.y_min) & (xy[..., 1] <= self.y_max))

    def as_array(self) -> NDArray[np.float64]:
        """``(x_min, y_min, x_max, y_max, nx, ny)`` as floats, for storage."""
        return np.array([self.x_min, self.y_min, self.x_max, self.y_max, self.nx, self.ny],
                        dtype=float)

    @classmethod
    def from_array(cls, a: ArrayLike) -> Grid:
        """Inverse of :meth:`as_array`."""
        a = np.asarray(a, dtype=float)
        if a.shape != (6,):
            raise DataError(f"grid array must have shape (6,), got {a.shape}")
        return cls(float(a[0]), float(a[1]), float(a[2]), float(a[3]), int(a[4]), int(a[5]))


def symmetric_part(a: ArrayLike) -> NDArray[np.float64]:
    """``(a + a^T) / 2`` over the last two axes, shape (..., n, n)."""
    a = np.asarray(a, dtype=float)
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def check_covariance(cov: ArrayLike, what: str, *, step: int | None = None,
                     landmark: int | None = None, allow_singular: bool = True,
                     rtol: float = 1e-9) -> NDArray[np.float64]:
    """Check that ``cov`` (shape (..., n, n)) is finite, symmetric and PSD.

    Parameters
    ----------
    cov : array_like, shape (..., n, n)
    what : str
        Name used in the error message.
    allow_singular : bool
        When False the matrices must be positive definite.
    rtol : float
        Relative tolerance for symmetry and for negative eigenvalues.

    Returns
    -------
    ndarray
        ``cov`` as a float array.

    Raises
    ------
    DataError
        Naming ``what``, the step and the landmark, and the first offending index.
    """
    c = np.asarray(cov, dtype=float)
    if c.ndim < 2 or c.shape[-1] != c.shape[-2]:
        raise DataError(f"{what} must be square, got shape {c.shape}", step=step,
                        landmark=landmark)
    if not np.all(np.isfinite(c)):
        raise DataError(f"{what} has non-finite entries", step=step, landmark=landmark)
    scale = np.maximum(np.abs(c).max(axis=(-1, -2), initial=0.0), 1e-300)
    asym = np.abs(c - np.swapaxes(c, -1, -2)).max(axis=(-1, -2), initial=0.0)
    bad = np.atleast_1d(asym > rtol * scale + 1e-300)
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        raise DataError(f"{what} is not symmetric (entry {i}, asymmetry "
                        f"{np.atleast_1d(asym).ravel()[i]:.3g})", step=step, landmark=landmark)
    eig = np.linalg.eigvalsh(0.5 * (c + np.swapaxes(c, -1, -2)))
    lo = eig[..., 0]
    limit = -rtol * scale if allow_singular else rtol * scale
    bad = np.atleast_1d(lo < limit) if allow_singular else np.atleast_1d(lo <= limit)
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        kind = "positive semi-definite" if allow_singular else "positive definite"
        raise DataError(f"{what} is not {kind} (entry {i}, smallest eigenvalue "
                        f"{np.atleast_1d(lo).ravel()[i]:.3g})", step=step, landmark=landmark)
    return c


@dataclass(frozen=True, eq=False)
class Step:
    """One step: an odometry increment, then the measurements at the new pose.

    Attributes
    ----------
    index : int
        0-based step index; moves from pose ``index`` to pose ``index + 1``.
    odometry : ndarray, shape (3,)
        ``body_t_next = (dx, dy, dphi)`` in the body frame of pose ``index``.
    odometry_cov : ndarray, shape (3, 3)
        Covariance of ``odometry``.
    landmark_ids : ndarray of int64, shape (n,)
        Landmark ids measured at pose ``index + 1`` (known data association).
    z : ndarray, shape (n, d)
        Measurements; ``d = 2`` (range, bearing) or ``d = 1`` (range).
    z_cov : ndarray, shape (n, d, d)
        Measurement noise covariances.
    time : float
        Time stamp of pose ``index + 1`` in seconds (NaN when unknown).
    """

    index: int
    odometry: NDArray[np.float64]
    odometry_cov: NDArray[np.float64]
    landmark_ids: NDArray[np.int64]
    z: NDArray[np.float64]
    z_cov: NDArray[np.float64]
    time: float = float("nan")


@dataclass(frozen=True, eq=False)
class DatasetInfo:
    """What a mapper may know before the run starts (no ground truth).

    Attributes
    ----------
    sensor : SensorKind
    initial_pose : ndarray, shape (3,)
    initial_cov : ndarray, shape (3, 3)
    landmark_ids : ndarray of int64, shape (L,)
        Every id that may appear in a measurement, sorted.
    anchor_ids : ndarray of int64, shape (K,)
        Localization landmarks (the paper's Theta), a subset of ``landmark_ids``.
    anchor_positions : ndarray, shape (K, 2) or None
        A priori anchor positions when known; None means estimate them jointly.
    domain : Grid
        The mapped domain and its pose grid (paper: 20 x 20 over [0, 10]^2).
    max_range : float
        Sensor range limit (inf when unknown).
    """

    sensor: SensorKind
    initial_pose: NDArray[np.float64]
    initial_cov: NDArray[np.float64]
    landmark_ids: NDArray[np.int64]
    anchor_ids: NDArray[np.int64]
    anchor_positions: NDArray[np.float64] | None
    domain: Grid
    max_range: float = float("inf")

    def check_step(self, step: Step) -> None:
        """Validate a step against this information; raise :class:`DataError` naming it.

        Checks shapes, finiteness, non-negative ranges, known landmark ids,
        and symmetric PSD covariances.
        """
        t = step.index
        u = np.asarray(step.odometry)
        if u.shape != (3,):
            raise DataError(f"odometry must have shape (3,), got {u.shape}", step=t)
        if not np.all(np.isfinite(u)):
            raise DataError(f"odometry is not finite: {u}", step=t)
        check_covariance(step.odometry_cov, "odometry covariance", step=t)
        ids = np.asarray(step.landmark_ids)
        z = np.asarray(step.z)
        d = self.sensor.dim
        n = ids.shape[0] if ids.ndim == 1 else -1
        if ids.ndim != 1 or z.shape != (n, d) or np.shape(step.z_cov) != (n, d, d):
            raise DataError(f"measurement arrays disagree: ids {ids.shape}, z {z.shape}, "
                            f"z_cov {np.shape(step.z_cov)}, expected (n,), (n, {d}), "
                            f"(n, {d}, {d})", step=t)
        if n == 0:
            return
        pos = np.searchsorted(self.landmark_ids, ids)
        pos_c = np.minimum(pos, len(self.landmark_ids) - 1)
        unknown = (len(self.landmark_ids) == 0) | (self.landmark_ids[pos_c] != ids)
        if np.any(unknown):
            raise DataError("unknown landmark id", step=t, landmark=int(ids[np.argmax(unknown)]))
        bad = ~np.all(np.isfinite(z), axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"measurement is not finite: {z[i]}", step=t, landmark=int(ids[i]))
        neg = z[:, 0] < 0
        if neg.any():
            i = int(np.argmax(neg))
            raise DataError(f"negative range {z[i, 0]}", step=t, landmark=int(ids[i]))
        zc = np.asarray(step.z_cov)
        if d == 1:
            badc = ~(np.isfinite(zc[:, 0, 0]) & (zc[:, 0, 0] > 0))
        else:
            a, b, c = zc[:, 0, 0], zc[:, 1, 1], zc[:, 0, 1]
            badc = ~(np.isfinite(zc).all(axis=(1, 2)) & (a > 0) & (b > 0)
                     & (a * b - c * c > 0) & np.isclose(zc[:, 0, 1], zc[:, 1, 0]))
        if badc.any():
            i = int(np.argmax(badc))
            raise DataError(f"measurement covariance is not symmetric positive definite: "
                            f"{zc[i].tolist()}", step=t, landmark=int(ids[i]))


def _first_bad(mask: ArrayLike) -> int:
    return int(np.flatnonzero(mask)[0])


@dataclass(frozen=True, eq=False)
class Dataset:
    """A whole run, simulated or real, as flat arrays.

    Attributes
    ----------
    name : str
        Human-readable name (scenario or file).
    sensor : SensorKind
    initial_pose : ndarray, shape (3,)
    initial_cov : ndarray, shape (3, 3)
    odometry : ndarray, shape (T, 3)
        Body-frame increments ``(dx, dy, dphi)``.
    odometry_cov : ndarray, shape (T, 3, 3)
    meas_offsets : ndarray of int64, shape (T + 1,)
        Measurements of step ``t`` are rows ``meas_offsets[t]:meas_offsets[t+1]``.
    meas_ids : ndarray of int64, shape (N,)
    meas_z : ndarray, shape (N, d)
    meas_cov : ndarray, shape (N, d, d)
    landmark_ids : ndarray of int64, shape (L,)
        Sorted unique ids of every landmark (measured or not).
    anchor_ids : ndarray of int64, shape (K,)
    domain : Grid
    max_range : float
    times : ndarray, shape (T + 1,) or None
        Pose time stamps in seconds, non-decreasing.
    true_poses : ndarray, shape (T + 1, 3) or None
    true_landmarks : ndarray, shape (L, 2) or None
        Rows aligned with ``landmark_ids``; NaN rows where unknown.
    anchor_positions : ndarray, shape (K, 2) or None
        A priori anchor positions handed to the mappers (None: estimate them).
    pose_ids : ndarray of int64, shape (T + 1,) or None
        Original pose ids of a real dataset (e.g. Victoria Park's numbering).
    meta : dict
        Scenario parameters (str/float/int values), saved with the dataset.
    """

    name: str
    sensor: SensorKind
    initial_pose: NDArray[np.float64]
    initial_cov: NDArray[np.float64]
    odometry: NDArray[np.float64]
    odometry_cov: NDArray[np.float64]
    meas_offsets: NDArray[np.int64]
    meas_ids: NDArray[np.int64]
    meas_z: NDArray[np.float64]
    meas_cov: NDArray[np.float64]
    landmark_ids: NDArray[np.int64]
    anchor_ids: NDArray[np.int64]
    domain: Grid
    max_range: float = float("inf")
    times: NDArray[np.float64] | None = None
    true_poses: NDArray[np.float64] | None = None
    true_landmarks: NDArray[np.float64] | None = None
    anchor_positions: NDArray[np.float64] | None = None
    pose_ids: NDArray[np.int64] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Check shapes, finiteness, id consistency and ordering.

        Raises
        ------
        DataError
            Naming the first offending step and landmark.
        """
        sensor = SensorKind(self.sensor)
        object.__setattr__(self, "sensor", sensor)
        d = sensor.dim
        T = self.odometry.shape[0] if np.ndim(self.odometry) == 2 else -1
        if np.shape(self.odometry) != (T, 3) or T < 0:
            raise DataError(f"odometry must have shape (T, 3), got {np.shape(self.odometry)}")
        if np.shape(self.odometry_cov) != (T, 3, 3):
            raise DataError(f"odometry_cov must have shape ({T}, 3, 3), got "
                            f"{np.shape(self.odometry_cov)}")
        if np.shape(self.initial_pose) != (3,) or not np.all(np.isfinite(self.initial_pose)):
            raise DataError(f"initial_pose must be finite with shape (3,), got "
                            f"{self.initial_pose}")
        check_covariance(self.initial_cov, "initial pose covariance")
        bad = ~np.isfinite(self.odometry).all(axis=1)
        if bad.any():
            raise DataError("odometry is not finite", step=_first_bad(bad))
        for t in _bad_cov_steps(self.odometry_cov):
            check_covariance(self.odometry_cov[t], "odometry covariance", step=int(t))
        off = self.meas_offsets
        if np.shape(off) != (T + 1,) or off[0] != 0 or np.any(np.diff(off) < 0):
            raise DataError(f"meas_offsets must be non-decreasing, shape ({T + 1},), from 0")
        N = int(off[-1])
        if np.shape(self.meas_ids) != (N,) or np.shape(self.meas_z) != (N, d) or \
                np.shape(self.meas_cov) != (N, d, d):
            raise DataError(f"measurement arrays must have shapes ({N},), ({N}, {d}), "
                            f"({N}, {d}, {d}); got {np.shape(self.meas_ids)}, "
                            f"{np.shape(self.meas_z)}, {np.shape(self.meas_cov)}")
        lids = self.landmark_ids
        if lids.ndim != 1 or np.any(np.diff(lids) <= 0):
            raise DataError("landmark_ids must be sorted and unique")
        if N:
            pos = np.minimum(np.searchsorted(lids, self.meas_ids), max(len(lids) - 1, 0))
            unknown = (len(lids) == 0) | (lids[pos] != self.meas_ids)
            if np.any(unknown):
                i = _first_bad(unknown)
                raise DataError("unknown landmark id", step=self.step_of(i),
                                landmark=int(self.meas_ids[i]))
            bad = ~np.isfinite(self.meas_z).all(axis=1)
            if bad.any():
                i = _first_bad(bad)
                raise DataError(f"measurement is not finite: {self.meas_z[i]}",
                                step=self.step_of(i), landmark=int(self.meas_ids[i]))
            bad = self.meas_z[:, 0] < 0
            if bad.any():
                i = _first_bad(bad)
                raise DataError(f"negative range {self.meas_z[i, 0]}", step=self.step_of(i),
                                landmark=int(self.meas_ids[i]))
            for i in _bad_cov_steps(self.meas_cov, definite=True):
                check_covariance(self.meas_cov[i], "measurement covariance",
                                 step=self.step_of(int(i)), landmark=int(self.meas_ids[i]),
                                 allow_singular=False)
        if not np.all(np.isin(self.anchor_ids, lids)):
            bad_id = self.anchor_ids[~np.isin(self.anchor_ids, lids)][0]
            raise DataError("anchor id is not a landmark id", landmark=int(bad_id))
        if len(np.unique(self.anchor_ids)) != len(self.anchor_ids):
            raise DataError("anchor ids repeat")
        if self.times is not None:
            if np.shape(self.times) != (T + 1,):
                raise DataError(f"times must have shape ({T + 1},)")
            bad = ~np.isfinite(self.times)
            if bad.any():
                raise DataError("time stamp is not finite", step=max(_first_bad(bad) - 1, 0))
            back = np.diff(self.times) < 0
            if back.any():
                raise DataError("steps out of order: time stamp decreases",
                                step=_first_bad(back))
        if self.true_poses is not None and np.shape(self.true_poses) != (T + 1, 3):
            raise DataError(f"true_poses must have shape ({T + 1}, 3)")
        if self.true_landmarks is not None and np.shape(self.true_landmarks) != (len(lids), 2):
            raise DataError(f"true_landmarks must have shape ({len(lids)}, 2)")
        if self.anchor_positions is not None:
            ap = self.anchor_positions
            if np.shape(ap) != (len(self.anchor_ids), 2) or not np.all(np.isfinite(ap)):
                raise DataError(f"anchor_positions must be finite with shape "
                                f"({len(self.anchor_ids)}, 2)")
        if self.pose_ids is not None and np.shape(self.pose_ids) != (T + 1,):
            raise DataError(f"pose_ids must have shape ({T + 1},)")
        if not (self.max_range > 0):
            raise DataError(f"max_range must be positive, got {self.max_range}")

    # ------------------------------------------------------------------ access
    @property
    def n_steps(self) -> int:
        """Number of steps T (there are T + 1 poses)."""
        return int(self.odometry.shape[0])

    @property
    def n_measurements(self) -> int:
        """Total number of measurements N."""
        return int(self.meas_offsets[-1])

    @property
    def has_ground_truth(self) -> bool:
        """Whether true poses and landmark positions are known."""
        return self.true_poses is not None and self.true_landmarks is not None

    def step_of(self, measurement: int) -> int:
        """Step index a measurement row belongs to."""
        return int(np.searchsorted(self.meas_offsets, measurement, side="right") - 1)

    @property
    def info(self) -> DatasetInfo:
        """The static information handed to a mapper's constructor (no ground truth)."""
        return DatasetInfo(
            sensor=self.sensor,
            initial_pose=np.array(self.initial_pose, dtype=float),
            initial_cov=np.array(self.initial_cov, dtype=float),
            landmark_ids=np.array(self.landmark_ids, dtype=np.int64),
            anchor_ids=np.array(self.anchor_ids, dtype=np.int64),
            anchor_positions=None if self.anchor_positions is None
            else np.array(self.anchor_positions, dtype=float),
            domain=self.domain,
            max_range=float(self.max_range),
        )

    def step(self, t: int) -> Step:
        """Step ``t`` as a :class:`Step` (views into the dataset's arrays)."""
        if not 0 <= t < self.n_steps:
            raise IndexError(f"step {t} out of range [0, {self.n_steps})")
        a, b = int(self.meas_offsets[t]), int(self.meas_offsets[t + 1])
        return Step(
            index=t,
            odometry=self.odometry[t],
            odometry_cov=self.odometry_cov[t],
            landmark_ids=self.meas_ids[a:b],
            z=self.meas_z[a:b],
            z_cov=self.meas_cov[a:b],
            time=float(self.times[t + 1]) if self.times is not None else float("nan"),
        )

    def steps(self, start: int = 0, stop: int | None = None) -> Iterator[Step]:
        """Iterate over steps ``start .. stop - 1``."""
        stop = self.n_steps if stop is None else min(stop, self.n_steps)
        for t in range(start, stop):
            yield self.step(t)

    def truncated(self, n_steps: int) -> Dataset:
        """The first ``n_steps`` steps as a new dataset (same landmarks and anchors)."""
        n = max(0, min(int(n_steps), self.n_steps))
        m = int(self.meas_offsets[n])
        return Dataset(
            name=f"{self.name}[:{n}]", sensor=self.sensor,
            initial_pose=self.initial_pose, initial_cov=self.initial_cov,
            odometry=self.odometry[:n], odometry_cov=self.odometry_cov[:n],
            meas_offsets=self.meas_offsets[:n + 1], meas_ids=self.meas_ids[:m],
            meas_z=self.meas_z[:m], meas_cov=self.meas_cov[:m],
            landmark_ids=self.landmark_ids, anchor_ids=self.anchor_ids, domain=self.domain,
            max_range=self.max_range,
            times=None if self.times is None else self.times[:n + 1],
            true_poses=None if self.true_poses is None else self.true_poses[:n + 1],
            true_landmarks=self.true_landmarks, anchor_positions=self.anchor_positions,
            pose_ids=None if self.pose_ids is None else self.pose_ids[:n + 1],
            meta=dict(self.meta),
        )

    def true_landmark(self, ids: ArrayLike) -> NDArray[np.float64]:
        """True positions of the given landmark ids, shape (n, 2) (requires ground truth)."""
        if self.true_landmarks is None:
            raise DataError(f"dataset {self.name!r} has no ground-truth landmarks")
        ids = np.asarray(ids, dtype=np.int64)
        pos = np.searchsorted(self.landmark_ids, ids)
        pos = np.minimum(pos, len(self.landmark_ids) - 1)
        if np.any(self.landmark_ids[pos] != ids):
            raise DataError("unknown landmark id",
                            landmark=int(ids[self.landmark_ids[pos] != ids][0]))
        return self.true_landmarks[pos]


def _bad_cov_steps(cov: NDArray[np.float64], definite: bool = False) -> NDArray[np.int64]:
    """Indices of the matrices in a stack (shape (n, d, d)) that are not symmetric PSD
    (PD when ``definite``). Closed form for d <= 2, batched eigenvalues otherwise."""
    c = np.asarray(cov, dtype=float)
    if c.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    fin = np.isfinite(c).all(axis=(1, 2))
    c = np.where(fin[:, None, None], c, 0.0)
    scale = np.maximum(np.abs(c).max(axis=(1, 2)), 1e-300)
    d = c.shape[1]
    if d == 1:
        lo = c[:, 0, 0]
        sym = np.ones(len(c), dtype=bool)
    elif d == 2:
        a, b, e = c[:, 0, 0], 0.5 * (c[:, 0, 1] + c[:, 1, 0]), c[:, 1, 1]
        sym = np.abs(c[:, 0, 1] - c[:, 1, 0]) <= 1e-9 * scale
        half_tr, det = 0.5 * (a + e), a * e - b * b
        lo = half_tr - np.sqrt(np.maximum(half_tr * half_tr - det, 0.0))  # smaller eigenvalue
    else:
        sym = (np.abs(c - np.swapaxes(c, 1, 2)).max(axis=(1, 2)) <= 1e-9 * scale)
        lo = np.linalg.eigvalsh(0.5 * (c + np.swapaxes(c, 1, 2)))[:, 0]
    psd = lo > 1e-9 * scale if definite else lo >= -1e-9 * scale
    return np.flatnonzero(~(fin & sym & psd))
