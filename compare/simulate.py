"""Simulated datasets: the paper's section 3 scenario and a scalable generator.

Both generators return a :class:`hybrid.data.Dataset` that every method consumes
unchanged, and both are deterministic: the same seeded ``numpy.random.Generator``
gives the same dataset bit for bit.

The paper's scenario (:func:`paper_scenario`)
---------------------------------------------
Chakravorty & Saha, section 3, as written: domain (0, 0)-(10, 10) with a 20 x 20
pose grid; the vehicle starts at (1, 5) and drives counter-clockwise circles of
radius 4 about (5, 5) (initial heading -pi/2) with the dynamics of eq. 17,
``xdot = V cos phi, ydot = V sin phi, phidot = V / r``, ``V = u + w_v``; thirteen
landmarks of which the central one (id 0, at (5, 5)) localizes the vehicle;
range-bearing sensing (eq. 18) with Gaussian range and bearing noise.

With ``V`` held constant over a step of length ``dt`` the exact solution of
eq. 17 is an arc of the same circle: the heading turns by ``a = V dt / r`` and
the body-frame increment is ``(r sin a, r (1 - cos a), a)``. The true path is
the composition of these exact increments for ``V_t = u + w_v,t``; it therefore
never leaves the circle. The odometry handed to the methods is the *commanded*
increment (``V = u``) with the covariance the velocity noise induces to first
order, ``J sigma_v^2 J^T`` with ``J = d(increment)/dV = dt (cos a, sin a, 1/r)``.
That matrix has rank one (every ``V`` stays on the same circle), so a small
diagonal floor ``odometry_cov_floor`` is added to make it invertible for
information-form methods (gtsam); the floor also covers the second-order
(curvature) part of the increment's spread, which is below 2e-10 in variance
for the defaults.

Values the paper leaves open, as chosen here (:class:`PaperScenarioConfig`
defaults; lengths in the paper's "units", call them metres):

==========================  =================================================
dt                          0.1 s
u (commanded speed)         1.0 m/s  (0.1 m and 0.025 rad per step)
sigma_v (velocity noise)    0.1 m/s  (0.01 m along-track std per step)
n_laps                      4 laps -> 1006 steps (100.6 s)
sigma_range                 0.1 m
sigma_bearing               1 deg = 0.01745 rad
max_range                   6.0 m, 360 deg field of view
initial covariance          diag(1e-3^2, 1e-3^2, 1e-3^2) (m^2, m^2, rad^2)
odometry_cov_floor          1e-8 added to each diagonal element
anchor (n_anchors = 1)      id 0 at (5, 5) (the paper)
anchors (n_anchors = 3)     ids 0, 1, 6: (5, 5), (3.25, 6.75), (4.75, 2.20)
landmarks, ids 1..12        (3.25, 6.75) (6.80, 3.20) (7.25, 6.30) (2.70, 3.75)
                            (5.30, 7.70) (4.75, 2.20) (0.75, 0.80) (9.20, 1.30)
                            (9.30, 8.75) (1.25, 9.20) (5.25, 0.30) (9.70, 5.20)
==========================  =================================================

The twelve mapped landmarks lie 0.2 to 0.25 from the nearest 0.5-cell boundary
(never within 0.15), six inside the circle (2.5-2.8 from the centre) and six
outside it (0.7-2.0 beyond it), each within range of part of the path. The
three-anchor variant adds two inner landmarks about 130 deg apart as seen from
the centre, so that at least two anchors are always in view (design 2.10: with
one anchor, rotation about it is unobservable).

The scalable generator (:func:`scaling_scenario`)
-------------------------------------------------
M landmarks (ids ``0..M-1``) uniformly placed in a square of side L, each kept at
least ``boundary_margin`` from the pose-grid cell boundaries; K anchors spread
over the domain on a regular sub-lattice (ids ``0..K-1``, each at a cell centre)
or by farthest-point sampling among the landmarks the trajectory sees. A
unicycle follows waypoints (``circle``, ``lawnmower`` coverage, or
``random_waypoints``) with a saturated heading controller acting on the true
pose; each step's command ``(v, omega)`` is integrated exactly (an arc, or a
straight segment when ``omega = 0``). The true increment is the commanded one
plus Gaussian noise with the full-rank covariance ``Q = diag(odometry_sigma)^2``,
which is what the methods are told. Visibility is computed for all poses at
once with a k-d tree pair search (``scipy.spatial.cKDTree.sparse_distance_matrix``).
:func:`scaling_family` builds the two scaling families of design section 5.

Measurement noise: range ``N(0, sigma_range^2)`` truncated so that the range
stays non-negative (a negative draw is redrawn; with the default minimum range
of 5 sigma this touches fewer than 3e-7 of the readings and none in the paper
scenario, whose closest approach is 7 sigma); bearing ``N(0, sigma_bearing^2)``,
wrapped to (-pi, pi].
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from hybrid.data import Dataset, Grid, SensorKind
from hybrid.models import range_bearing, range_only, wrap_angle

__all__ = [
    "PAPER_LANDMARKS",
    "PAPER_THREE_ANCHORS",
    "PaperScenarioConfig",
    "paper_scenario",
    "arc_increment",
    "arc_increment_jacobian",
    "ScalingConfig",
    "scaling_scenario",
    "scaling_family",
    "SCALING_FAMILIES",
    "TRAJECTORIES",
]

#: The thirteen landmark positions of the paper scenario, id = index; id 0 is the anchor.
PAPER_LANDMARKS: tuple[tuple[float, float], ...] = (
    (5.00, 5.00),  # 0: the central landmark, localization anchor
    (3.25, 6.75),  # 1 (anchor in the three-anchor variant)
    (6.80, 3.20),  # 2
    (7.25, 6.30),  # 3
    (2.70, 3.75),  # 4
    (5.30, 7.70),  # 5
    (4.75, 2.20),  # 6 (anchor in the three-anchor variant)
    (0.75, 0.80),  # 7
    (9.20, 1.30),  # 8
    (9.30, 8.75),  # 9
    (1.25, 9.20),  # 10
    (5.25, 0.30),  # 11
    (9.70, 5.20),  # 12
)

#: Anchor ids of the three-anchor variant (``n_anchors = 3``).
PAPER_THREE_ANCHORS: tuple[int, int, int] = (0, 1, 6)

#: The paper's domain and pose grid: (0, 0)-(10, 10), 20 x 20 cells.
PAPER_GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)

#: Trajectory families of the scalable generator.
TRAJECTORIES = ("circle", "lawnmower", "random_waypoints")

#: Scaling families accepted by :func:`scaling_family`.
SCALING_FAMILIES = ("domain", "density")

_FULL_FOV = 2.0 * math.pi


# --------------------------------------------------------------------------- helpers
def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")


def _meta_from_config(config: object, **extra: object) -> dict:
    """JSON-able scalars describing a config: tuples become JSON strings."""
    meta: dict = {}
    for f in dataclasses.fields(config):  # type: ignore[arg-type]
        v = getattr(config, f.name)
        if isinstance(v, tuple):
            meta[f.name] = json.dumps(v)
        elif v is None or isinstance(v, bool | int | float | str):
            meta[f.name] = v
        else:
            meta[f.name] = str(v)
    meta.update(extra)
    return meta


def _child_rngs(rng: np.random.Generator, n: int) -> list[np.random.Generator]:
    """Independent child generators drawn from ``rng`` (deterministic per its state)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    seeds = rng.integers(0, 2**63 - 1, size=n, dtype=np.int64)
    return [np.random.default_rng(int(s)) for s in seeds]


def arc_increment(speed: float | NDArray[np.float64], omega: float | NDArray[np.float64],
                  dt: float) -> NDArray[np.float64]:
    """Exact body-frame increment of a unicycle with constant speed and turn rate.

    Parameters
    ----------
    speed : float or ndarray, shape (n,)
        Forward speed ``v`` (m/s).
    omega : float or ndarray, shape (n,)
        Turn rate (rad/s); zero gives a straight segment.
    dt : float
        Duration of the step (s).

    Returns
    -------
    ndarray, shape (..., 3)
        ``(dx, dy, dphi) = (v dt sin(a)/a, v dt (1 - cos a)/a, a)`` with ``a = omega dt``,
        evaluated without cancellation near ``a = 0``.
    """
    v = np.asarray(speed, dtype=float)
    a = np.asarray(omega, dtype=float) * dt
    v, a = np.broadcast_arrays(v, a)
    out = np.empty(v.shape + (3,))
    # sin(a)/a = sinc(a/pi); (1 - cos a)/a = sin(a/2) * sin(a/2)/(a/2)
    out[..., 0] = v * dt * np.sinc(a / np.pi)
    out[..., 1] = v * dt * np.sin(0.5 * a) * np.sinc(a / (2.0 * np.pi))
    out[..., 2] = a
    return out


def arc_increment_jacobian(speed: float, radius: float, dt: float) -> NDArray[np.float64]:
    """``d(increment)/dV`` of the paper's circular motion (eq. 17 over one step).

    The increment for speed ``V`` on a circle of radius ``r`` is
    ``(r sin a, r (1 - cos a), a)`` with ``a = V dt / r``.

    Returns
    -------
    ndarray, shape (3,)
        ``dt * (cos a, sin a, 1 / r)``.
    """
    a = speed * dt / radius
    return dt * np.array([math.cos(a), math.sin(a), 1.0 / radius])


def _compose_chain(start: NDArray[np.float64], inc: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses ``x_0 = start, x_{t+1} = x_t (+) inc_t`` (vectorised), shape (T + 1, 3).

    Uses ``phi_t = phi_0 + sum_{s<t} dphi_s`` and
    ``p_{t+1} = p_t + R(phi_t) (dx_t, dy_t)``, identical to repeated composition.
    """
    T = inc.shape[0]
    phi = np.empty(T + 1)
    phi[0] = start[2]
    np.cumsum(inc[:, 2], out=phi[1:])
    phi[1:] += start[2]
    c, s = np.cos(phi[:-1]), np.sin(phi[:-1])
    out = np.empty((T + 1, 3))
    out[0, :2] = start[:2]
    out[1:, 0] = c * inc[:, 0] - s * inc[:, 1]
    out[1:, 1] = s * inc[:, 0] + c * inc[:, 1]
    out[:, 0] = np.cumsum(out[:, 0])
    out[:, 1] = np.cumsum(out[:, 1])
    out[:, 2] = wrap_angle(phi)
    return out


def _measure(poses: NDArray[np.float64], landmarks: NDArray[np.float64],
             ids: NDArray[np.int64], *, sensor: SensorKind, max_range: float,
             min_range: float, fov: float, sigma_range: float, sigma_bearing: float,
             max_per_step: int | None, rng: np.random.Generator
             ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64],
                        NDArray[np.float64]]:
    """Noisy measurements of every visible landmark from each pose, vectorised.

    Parameters
    ----------
    poses : ndarray, shape (T, 3)
        True poses the measurements are taken at (pose ``t + 1`` for step ``t``).
    landmarks : ndarray, shape (M, 2)
        True landmark positions, rows aligned with ``ids``.
    ids : ndarray of int64, shape (M,)
        Landmark ids, sorted ascending.

    Returns
    -------
    offsets : ndarray of int64, shape (T + 1,)
    meas_ids : ndarray of int64, shape (N,)
        Sorted by step, then landmark id.
    z : ndarray, shape (N, d)
    cov : ndarray, shape (N, d, d)
    """
    T = poses.shape[0]
    if T and landmarks.shape[0]:
        pairs = cKDTree(poses[:, :2]).sparse_distance_matrix(
            cKDTree(landmarks), max_range, output_type="ndarray")
        pi, lj = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    else:
        pi = lj = np.zeros(0, dtype=np.int64)
    d = landmarks[lj] - poses[pi, :2]
    dist = np.hypot(d[:, 0], d[:, 1])
    keep = (dist <= max_range) & (dist >= min_range) & (dist > 0)
    if fov < _FULL_FOV:
        bearing = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[pi, 2])
        keep &= np.abs(bearing) <= 0.5 * fov
    pi, lj, dist = pi[keep], lj[keep], dist[keep]
    M = landmarks.shape[0]
    if max_per_step is not None:  # closest first within each step
        order = np.argsort(pi + dist / (1.0 + 1e-9) / max_range, kind="stable")
        pi, lj = pi[order], lj[order]
        counts = np.bincount(pi, minlength=T)
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        rank = np.arange(pi.size) - starts[pi]
        sel = rank < max_per_step
        pi, lj = pi[sel], lj[sel]
    order = np.argsort(pi * M + lj, kind="stable")  # by step, then id (ids are sorted)
    pi, lj = pi[order], lj[order]
    offsets = np.zeros(T + 1, dtype=np.int64)
    np.cumsum(np.bincount(pi, minlength=T), out=offsets[1:])
    meas_ids = ids[lj].astype(np.int64)
    n = pi.size
    if sensor is SensorKind.RANGE_BEARING:
        z = range_bearing(poses[pi], landmarks[lj]) if n else np.zeros((0, 2))
        noise = rng.standard_normal((n, 2)) * np.array([sigma_range, sigma_bearing])
        z = z + noise
        _redraw_negative_ranges(z, noise, sigma_range, rng)
        z[:, 1] = wrap_angle(z[:, 1])
        cov = np.zeros((n, 2, 2))
        cov[:, 0, 0] = sigma_range**2
        cov[:, 1, 1] = sigma_bearing**2
    else:
        z = range_only(poses[pi], landmarks[lj]) if n else np.zeros((0, 1))
        noise = rng.standard_normal((n, 1)) * sigma_range
        z = z + noise
        _redraw_negative_ranges(z, noise, sigma_range, rng)
        cov = np.full((n, 1, 1), sigma_range**2)
    return offsets, meas_ids, z, cov


def _redraw_negative_ranges(z: NDArray[np.float64], noise: NDArray[np.float64],
                            sigma: float, rng: np.random.Generator) -> None:
    """Redraw the range noise of readings that came out negative (truncated Gaussian)."""
    neg = np.flatnonzero(z[:, 0] < 0)
    while neg.size:
        true = z[neg, 0] - noise[neg, 0]
        new = rng.standard_normal(neg.size) * sigma
        noise[neg, 0] = new
        z[neg, 0] = true + new
        neg = neg[z[neg, 0] < 0]


# --------------------------------------------------------------------------- paper
@dataclass(frozen=True)
class PaperScenarioConfig:
    """Parameters of the paper's section 3 scenario (defaults: see the module table).

    Attributes
    ----------
    dt : float
        Step length (s); the speed is held constant over a step.
    u : float
        Commanded speed (m/s), the velocity input of eq. 17.
    sigma_v : float
        Standard deviation of the velocity noise ``w_v`` (m/s).
    radius : float
        Radius ``r`` of the circle (m); the paper uses 4.
    centre : tuple of float
        Centre of the circle (m); the paper uses (5, 5). The vehicle starts at
        ``centre - (radius, 0)`` with heading -pi/2 (counter-clockwise travel).
    n_laps : float
        Length of the run in laps; ``run_steps = ceil(n_laps 2 pi r / (u dt))``.
    n_steps : int or None
        Number of steps; when given it replaces ``n_laps``.
    sigma_range : float
        Range noise standard deviation (m).
    sigma_bearing : float
        Bearing noise standard deviation (rad).
    max_range : float
        Sensor range (m); every landmark within it is measured.
    fov : float
        Field of view (rad), centred on the heading; ``2 pi`` is a 360 deg sensor.
    landmarks : tuple of (float, float)
        Landmark positions (m), id = index; id 0 is the localization anchor.
    n_anchors : int
        1 (the paper: id 0 only) or 3 (ids :data:`PAPER_THREE_ANCHORS`).
    anchors_known : bool
        True: anchors are "fixed a priori" and their true positions are handed to
        the methods; False: ``anchor_positions`` is None (estimate them jointly).
    initial_sigma_xy : float
        Standard deviation of the initial position (m) given to the methods.
    initial_sigma_phi : float
        Standard deviation of the initial heading (rad) given to the methods.
    odometry_cov_floor : float
        Variance added to each diagonal entry of the rank-one odometry covariance
        (m^2, m^2, rad^2) so that it is invertible.
    """

    dt: float = 0.1
    u: float = 1.0
    sigma_v: float = 0.1
    radius: float = 4.0
    centre: tuple[float, float] = (5.0, 5.0)
    n_laps: float = 4.0
    n_steps: int | None = None
    sigma_range: float = 0.1
    sigma_bearing: float = math.radians(1.0)
    max_range: float = 6.0
    fov: float = _FULL_FOV
    landmarks: tuple[tuple[float, float], ...] = PAPER_LANDMARKS
    n_anchors: int = 1
    anchors_known: bool = True
    initial_sigma_xy: float = 1e-3
    initial_sigma_phi: float = 1e-3
    odometry_cov_floor: float = 1e-8

    def __post_init__(self) -> None:
        for name in ("dt", "u", "sigma_v", "radius", "n_laps", "sigma_range", "sigma_bearing",
                     "max_range", "fov", "initial_sigma_xy", "initial_sigma_phi",
                     "odometry_cov_floor"):
            _positive(name, getattr(self, name))
        if self.fov > _FULL_FOV + 1e-12:
            raise ValueError(f"fov must be at most 2 pi, got {self.fov}")
        if self.n_steps is not None and (not isinstance(self.n_steps, int | np.integer)
                                         or isinstance(self.n_steps, bool)
                                         or self.n_steps < 0):
            raise ValueError(f"n_steps must be None or a non-negative integer, got "
                             f"{self.n_steps!r}")
        if self.n_anchors not in (1, 3):
            raise ValueError(f"n_anchors must be 1 (the paper) or 3, got {self.n_anchors}")
        lm = np.asarray(self.landmarks, dtype=float)
        if lm.ndim != 2 or lm.shape[1] != 2 or lm.shape[0] < 1:
            raise ValueError(f"landmarks must be a non-empty sequence of (x, y) pairs, "
                             f"got shape {lm.shape}")
        need = max(PAPER_THREE_ANCHORS) + 1 if self.n_anchors == 3 else 1
        if lm.shape[0] < need:
            raise ValueError(f"n_anchors = {self.n_anchors} needs at least {need} landmarks, "
                             f"got {lm.shape[0]}")
        if not PAPER_GRID.contains(lm).all():
            raise ValueError("every landmark must lie in the domain (0, 0)-(10, 10)")
        c = np.asarray(self.centre, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"centre must be a finite (x, y) pair, got {self.centre!r}")
        if (c - self.radius < 0).any() or (c + self.radius > 10).any():
            raise ValueError(f"the circle (centre {self.centre}, radius {self.radius}) must "
                             f"lie in the domain (0, 0)-(10, 10)")
        gap = np.abs(np.hypot(*(lm - c).T) - self.radius)
        if gap.min() < 1e-6:
            raise ValueError(f"landmark {int(np.argmin(gap))} lies on the path: the range "
                             f"would reach zero")

    @property
    def run_steps(self) -> int:
        """Number of steps: ``n_steps`` if given, else ``ceil(n_laps * 2 pi r / (u dt))``."""
        if self.n_steps is not None:
            return int(self.n_steps)
        return int(math.ceil(self.n_laps * 2.0 * math.pi * self.radius / (self.u * self.dt)
                             - 1e-9))

    @property
    def anchor_ids(self) -> tuple[int, ...]:
        """Ids of the localization landmarks."""
        return (0,) if self.n_anchors == 1 else PAPER_THREE_ANCHORS

    def odometry_increment(self, speed: float | None = None) -> NDArray[np.float64]:
        """Exact body-frame increment for a speed held over one step (default: ``u``).

        Returns
        -------
        ndarray, shape (3,)
            ``(r sin a, r (1 - cos a), a)``, ``a = V dt / r``.
        """
        v = self.u if speed is None else speed
        return arc_increment(v, v / self.radius, self.dt)

    def odometry_covariance(self) -> NDArray[np.float64]:
        """``J sigma_v^2 J^T + odometry_cov_floor * I``, shape (3, 3)."""
        J = arc_increment_jacobian(self.u, self.radius, self.dt)
        return self.sigma_v**2 * np.outer(J, J) + self.odometry_cov_floor * np.eye(3)


def paper_scenario(config: PaperScenarioConfig | None = None, *,
                   rng: np.random.Generator) -> Dataset:
    """The paper's section 3 scenario (see the module docstring for every value).

    Parameters
    ----------
    config : PaperScenarioConfig, optional
        Defaults reproduce the paper with the values chosen in the module table.
    rng : numpy.random.Generator
        Source of the velocity noise and the measurement noise.

    Returns
    -------
    Dataset
        ``n_steps`` steps of commanded odometry with the induced covariance, the
        range-bearing measurements at pose ``t + 1`` of every landmark within
        range, the true path (``true_poses``) and landmarks (``true_landmarks``).
    """
    cfg = PaperScenarioConfig() if config is None else config
    rng_v, rng_z = _child_rngs(rng, 2)
    T = cfg.run_steps
    r = cfg.radius
    centre = np.asarray(cfg.centre, dtype=float)
    start = np.array([centre[0] - r, centre[1], -0.5 * math.pi])

    # eq. 17 with V_t = u + w_v,t held over each step: an exact arc of the circle
    V = cfg.u + cfg.sigma_v * rng_v.standard_normal(T)
    true_inc = arc_increment(V, V / r, cfg.dt)
    true_poses = _compose_chain(start, true_inc)

    odo = np.tile(cfg.odometry_increment(), (T, 1))
    odo_cov = np.tile(cfg.odometry_covariance(), (T, 1, 1))

    lm = np.asarray(cfg.landmarks, dtype=float)
    ids = np.arange(lm.shape[0], dtype=np.int64)
    offsets, mids, z, zcov = _measure(
        true_poses[1:], lm, ids, sensor=SensorKind.RANGE_BEARING, max_range=cfg.max_range,
        min_range=0.0, fov=cfg.fov, sigma_range=cfg.sigma_range,
        sigma_bearing=cfg.sigma_bearing, max_per_step=None, rng=rng_z)

    anchors = np.array(cfg.anchor_ids, dtype=np.int64)
    init_cov = np.diag([cfg.initial_sigma_xy**2, cfg.initial_sigma_xy**2,
                        cfg.initial_sigma_phi**2])
    return Dataset(
        name=f"paper(K={cfg.n_anchors})", sensor=SensorKind.RANGE_BEARING,
        initial_pose=start.copy(), initial_cov=init_cov,
        odometry=odo, odometry_cov=odo_cov,
        meas_offsets=offsets, meas_ids=mids, meas_z=z, meas_cov=zcov,
        landmark_ids=ids, anchor_ids=anchors, domain=PAPER_GRID,
        max_range=float(cfg.max_range), times=np.arange(T + 1) * cfg.dt,
        true_poses=true_poses, true_landmarks=lm.copy(),
        anchor_positions=lm[anchors].copy() if cfg.anchors_known else None,
        meta=_meta_from_config(cfg, scenario="paper", n_steps_run=T),
    )


# --------------------------------------------------------------------------- scaling
@dataclass(frozen=True)
class ScalingConfig:
    """Parameters of the scalable generator.

    Attributes
    ----------
    n_landmarks : int
        Number of landmarks M (ids ``0..M-1``), anchors included.
    side : float
        Side L of the square domain ``[0, L]^2`` (m); a multiple of ``cell_size``.
    cell_size : float
        Pose-grid cell size (m); the dataset's ``domain`` grid has ``L / cell_size``
        cells per side.
    boundary_margin : float
        Minimum distance (m) of every landmark from a pose-grid cell boundary,
        in ``[0, cell_size / 2)``.
    n_anchors : int
        Number K of localization landmarks (>= 1, <= M).
    anchor_layout : str
        ``"lattice"``: ids ``0..K-1`` at the cell centres nearest a regular
        ``ceil(sqrt K)``-wide sub-lattice over the domain; ``"farthest"``:
        farthest-point sampling among the landmarks the trajectory sees.
    anchors_known : bool
        Whether the true anchor positions are handed to the methods.
    trajectory : str
        ``"circle"``, ``"lawnmower"`` (coverage) or ``"random_waypoints"``.
    n_steps : int or None
        Number of steps; None runs one pass of the trajectory (one lap, one full
        coverage, one closed waypoint tour). With a number the waypoints repeat
        (the circle and tour cyclically, the lawnmower back and forth).
    dt : float
        Step length (s).
    speed : float
        Commanded forward speed (m/s).
    min_turn_radius : float
        Smallest turning radius (m): the turn rate saturates at ``speed / min_turn_radius``.
    heading_gain : float
        Proportional heading-controller gain (1/s); ``heading_gain * dt`` in (0, 2).
    waypoint_tolerance : float
        A waypoint counts as reached within this distance (m); at least
        ``min_turn_radius`` so that the controller cannot orbit a waypoint.
    lane_spacing : float or None
        Lawnmower lane spacing (m) and inset of every trajectory from the domain
        edge (half of it); None means ``max_range``.
    circle_radius : float or None
        Radius (m) of the circle trajectory about the domain centre; None means
        ``0.35 * side``.
    n_waypoints : int
        Number of random waypoints (>= 2).
    odometry_sigma : tuple of float
        Standard deviations of the per-step increment noise ``(dx, dy, dphi)``
        (m, m, rad); ``Q = diag(odometry_sigma)^2``.
    sensor : str
        ``"range_bearing"`` or ``"range_only"``.
    max_range : float
        Sensor range (m).
    min_range : float
        Landmarks closer than this (m) are not reported.
    fov : float
        Field of view (rad) centred on the heading; ``2 pi`` is omnidirectional.
    sigma_range : float
        Range noise standard deviation (m).
    sigma_bearing : float
        Bearing noise standard deviation (rad), unused for range-only.
    max_per_step : int or None
        Keep at most this many (closest) measurements per step.
    initial_sigma_xy : float
        Standard deviation of the initial position (m) given to the methods.
    initial_sigma_phi : float
        Standard deviation of the initial heading (rad) given to the methods.
    """

    n_landmarks: int = 1000
    side: float = 100.0
    cell_size: float = 0.5
    boundary_margin: float = 0.1
    n_anchors: int = 9
    anchor_layout: str = "lattice"
    anchors_known: bool = True
    trajectory: str = "lawnmower"
    n_steps: int | None = None
    dt: float = 1.0
    speed: float = 1.0
    min_turn_radius: float = 2.0
    heading_gain: float = 1.0
    waypoint_tolerance: float = 2.0
    lane_spacing: float | None = None
    circle_radius: float | None = None
    n_waypoints: int = 20
    odometry_sigma: tuple[float, float, float] = (0.02, 0.01, 0.005)
    sensor: str = "range_bearing"
    max_range: float = 6.0
    min_range: float = 0.5
    fov: float = _FULL_FOV
    sigma_range: float = 0.1
    sigma_bearing: float = math.radians(1.0)
    max_per_step: int | None = None
    initial_sigma_xy: float = 1e-3
    initial_sigma_phi: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("side", "cell_size", "dt", "speed", "min_turn_radius", "heading_gain",
                     "waypoint_tolerance", "max_range", "fov", "sigma_range", "sigma_bearing",
                     "initial_sigma_xy", "initial_sigma_phi"):
            _positive(name, getattr(self, name))
        _non_negative("boundary_margin", self.boundary_margin)
        _non_negative("min_range", self.min_range)
        for name in ("n_landmarks", "n_anchors", "n_waypoints"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.n_anchors > self.n_landmarks:
            raise ValueError(f"n_anchors ({self.n_anchors}) must not exceed n_landmarks "
                             f"({self.n_landmarks})")
        if self.n_waypoints < 2:
            raise ValueError(f"n_waypoints must be at least 2, got {self.n_waypoints}")
        n = self.side / self.cell_size
        if abs(n - round(n)) > 1e-9 * max(n, 1.0):
            raise ValueError(f"side ({self.side}) must be a whole multiple of cell_size "
                             f"({self.cell_size})")
        if self.boundary_margin >= 0.5 * self.cell_size:
            raise ValueError(f"boundary_margin must be below cell_size / 2 = "
                             f"{0.5 * self.cell_size}, got {self.boundary_margin}")
        if self.anchor_layout not in ("lattice", "farthest"):
            raise ValueError(f"anchor_layout must be 'lattice' or 'farthest', got "
                             f"{self.anchor_layout!r}")
        if self.anchor_layout == "lattice" and self.n_anchors > self.grid.n_cells:
            raise ValueError(f"{self.n_anchors} lattice anchors do not fit in "
                             f"{self.grid.n_cells} cells")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"trajectory must be one of {TRAJECTORIES}, got "
                             f"{self.trajectory!r}")
        if self.n_steps is not None and (not isinstance(self.n_steps, int | np.integer)
                                         or isinstance(self.n_steps, bool)
                                         or self.n_steps < 0):
            raise ValueError(f"n_steps must be None or a non-negative integer, got "
                             f"{self.n_steps!r}")
        if not 0 < self.heading_gain * self.dt < 2:
            raise ValueError(f"heading_gain * dt must lie in (0, 2) for a stable heading "
                             f"loop, got {self.heading_gain * self.dt}")
        if self.waypoint_tolerance < self.min_turn_radius:
            raise ValueError(f"waypoint_tolerance ({self.waypoint_tolerance}) must be at least "
                             f"min_turn_radius ({self.min_turn_radius})")
        if self.lane_spacing is not None:
            _positive("lane_spacing", self.lane_spacing)
        if self.circle_radius is not None:
            _positive("circle_radius", self.circle_radius)
            if self.circle_radius > 0.5 * self.side:
                raise ValueError(f"circle_radius ({self.circle_radius}) must not exceed "
                                 f"side / 2 ({0.5 * self.side})")
        sig = np.asarray(self.odometry_sigma, dtype=float)
        if sig.shape != (3,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError(f"odometry_sigma must be three positive numbers (full-rank Q), "
                             f"got {self.odometry_sigma!r}")
        try:
            SensorKind(self.sensor)
        except ValueError:
            raise ValueError(f"sensor must be one of {[k.value for k in SensorKind]}, got "
                             f"{self.sensor!r}") from None
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range "
                             f"({self.max_range})")
        if self.fov > _FULL_FOV + 1e-12:
            raise ValueError(f"fov must be at most 2 pi, got {self.fov}")
        if self.max_per_step is not None and (not isinstance(self.max_per_step, int | np.integer)
                                              or self.max_per_step < 1):
            raise ValueError(f"max_per_step must be None or a positive integer, got "
                             f"{self.max_per_step!r}")

    @property
    def grid(self) -> Grid:
        """The domain ``[0, side]^2`` with cells of ``cell_size``."""
        n = int(round(self.side / self.cell_size))
        return Grid(0.0, 0.0, float(self.side), float(self.side), n, n)

    @property
    def odometry_covariance(self) -> NDArray[np.float64]:
        """``Q = diag(odometry_sigma)^2``, shape (3, 3)."""
        return np.diag(np.asarray(self.odometry_sigma, dtype=float) ** 2)

    @property
    def density(self) -> float:
        """Landmarks per square metre."""
        return self.n_landmarks / self.side**2

    def waypoints(self, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        """The trajectory's waypoints, shape (W, 2); ``rng`` only for random waypoints."""
        L = float(self.side)
        spacing = self.max_range if self.lane_spacing is None else self.lane_spacing
        inset = min(0.5 * spacing, 0.25 * L)
        if self.trajectory == "circle":
            R = 0.35 * L if self.circle_radius is None else self.circle_radius
            n = max(8, int(2 * math.pi * R // (2.0 * self.waypoint_tolerance)))
            ang = math.pi + 2 * math.pi * np.arange(n) / n  # start on the left, go ccw
            return np.stack([0.5 * L + R * np.cos(ang), 0.5 * L + R * np.sin(ang)], axis=1)
        if self.trajectory == "lawnmower":
            n_lanes = int(math.floor((L - 2 * inset) / spacing + 1e-9)) + 1
            y = inset + spacing * np.arange(n_lanes)
            x0 = np.where(np.arange(n_lanes) % 2 == 0, inset, L - inset)
            x1 = np.where(np.arange(n_lanes) % 2 == 0, L - inset, inset)
            return np.stack([np.stack([x0, y], 1), np.stack([x1, y], 1)], 1).reshape(-1, 2)
        if rng is None:
            raise ValueError("random_waypoints needs an rng")
        return rng.uniform(inset, L - inset, size=(self.n_waypoints, 2))


def _lattice_anchors(cfg: ScalingConfig) -> NDArray[np.float64]:
    """K anchor positions on a regular sub-lattice, snapped to cell centres, shape (K, 2)."""
    K = cfg.n_anchors
    nxa = int(math.ceil(math.sqrt(K)))
    nya = int(math.ceil(K / nxa))
    j, i = np.divmod(np.arange(K), nxa)
    pts = np.stack([(i + 0.5) * cfg.side / nxa, (j + 0.5) * cfg.side / nya], axis=1)
    return cfg.grid.centres(cfg.grid.cell_index(pts))


def _random_landmarks(cfg: ScalingConfig, n: int, rng: np.random.Generator
                      ) -> NDArray[np.float64]:
    """``n`` positions uniform over the domain minus the cell-boundary margins, shape (n, 2)."""
    g = cfg.grid
    cells = rng.integers(0, g.n_cells, size=n)
    frac = rng.uniform(cfg.boundary_margin, cfg.cell_size - cfg.boundary_margin, size=(n, 2))
    iy, ix = np.divmod(cells, g.nx)
    return np.stack([ix * cfg.cell_size, iy * cfg.cell_size], axis=1) + frac


def _farthest_point(points: NDArray[np.float64], k: int) -> NDArray[np.int64]:
    """Indices of ``k`` points chosen by farthest-point sampling (start: nearest the centroid)."""
    first = int(np.argmin(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))
    chosen = [first]
    dmin = np.hypot(*(points - points[first]).T)
    for _ in range(k - 1):  # loop over anchors (K is small), vectorised over points
        nxt = int(np.argmax(dmin))
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.hypot(*(points - points[nxt]).T))
    return np.array(chosen, dtype=np.int64)


def _follow(cfg: ScalingConfig, wp: NDArray[np.float64], rng: np.random.Generator
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Drive the unicycle along the waypoints; return commanded increments and true poses.

    The heading controller acts on the true pose:
    ``omega = clip(heading_gain * wrap(bearing_to_target - phi), +-speed/min_turn_radius)``;
    each step's ``(speed, omega)`` is integrated exactly (:func:`arc_increment`) and the
    true increment is the commanded one plus ``N(0, Q)``.

    Returns
    -------
    commanded : ndarray, shape (T, 3)
    true_poses : ndarray, shape (T + 1, 3)
    """
    W = wp.shape[0]
    closed = cfg.trajectory != "lawnmower"
    period = W if closed else 2 * (W - 1)
    end_ordinal = W if closed else W - 1  # one pass: back to the start / last lane end
    step_len = cfg.speed * cfg.dt
    seg = np.hypot(*np.diff(np.vstack([wp, wp[:1]]) if closed else wp, axis=0).T)
    if cfg.n_steps is None:
        one_pass = True
        cap = int(math.ceil(4.0 * seg.sum() / step_len)) + 1000
    else:
        one_pass = False
        cap = int(cfg.n_steps)
    sig = np.asarray(cfg.odometry_sigma, dtype=float)
    # noise is drawn in chunks as the run needs it (flat Python floats: the loop is scalar)
    chunk = min(cap, int(math.ceil(1.2 * seg.sum() / step_len)) + 64) if one_pass else cap
    noise: list[float] = []
    heading0 = math.atan2(wp[1, 1] - wp[0, 1], wp[1, 0] - wp[0, 0])
    x, y, phi = float(wp[0, 0]), float(wp[0, 1]), heading0
    wpl = wp.tolist()
    tol2 = cfg.waypoint_tolerance**2
    om_max = cfg.speed / cfg.min_turn_radius
    gain, dt, v = cfg.heading_gain, cfg.dt, cfg.speed
    two_pi, pi = 2.0 * math.pi, math.pi
    sin, cos, atan2 = math.sin, math.cos, math.atan2

    def target(j: int) -> list[float]:
        m = j % period
        return wpl[m if (closed or m < W) else period - m]

    ordinal = 1
    tx, ty = target(ordinal)
    cmd: list[float] = []
    poses: list[float] = [x, y, phi]
    done = False
    for t in range(cap):
        if 3 * t >= len(noise):
            noise.extend((rng.standard_normal((min(chunk, cap - t), 3)) * sig).ravel().tolist())
        ddx, ddy = tx - x, ty - y
        while ddx * ddx + ddy * ddy <= tol2:
            if one_pass and ordinal >= end_ordinal:
                done = True
                break
            ordinal += 1
            tx, ty = target(ordinal)
            ddx, ddy = tx - x, ty - y
        if done:
            break
        e = (atan2(ddy, ddx) - phi + pi) % two_pi - pi
        om = gain * e
        om = om_max if om > om_max else (-om_max if om < -om_max else om)
        a = om * dt
        if a == 0.0:
            cdx, cdy = v * dt, 0.0
        else:  # exact arc: (v/om) (sin a, 1 - cos a), 1 - cos a = 2 sin^2(a/2)
            cdx = v * sin(a) / om
            h = sin(0.5 * a)
            cdy = 2.0 * v * h * h / om
        cmd += (cdx, cdy, a)
        k = 3 * t
        dxt, dyt = cdx + noise[k], cdy + noise[k + 1]
        c, s = cos(phi), sin(phi)
        x += c * dxt - s * dyt
        y += s * dxt + c * dyt
        phi = (phi + a + noise[k + 2] + pi) % two_pi - pi
        poses += (x, y, phi)
    else:
        if one_pass:
            raise RuntimeError(f"the {cfg.trajectory} trajectory did not finish its pass in "
                               f"{cap} steps (waypoint {ordinal} of {end_ordinal}); check "
                               f"waypoint_tolerance and min_turn_radius")
    commanded = np.array(cmd, dtype=float).reshape(-1, 3)
    true_poses = np.array(poses, dtype=float).reshape(-1, 3)
    true_poses[:, 2] = wrap_angle(true_poses[:, 2])
    return commanded, true_poses


def scaling_scenario(config: ScalingConfig | None = None, *,
                     rng: np.random.Generator) -> Dataset:
    """A scalable simulated dataset (see the module docstring).

    Parameters
    ----------
    config : ScalingConfig, optional
    rng : numpy.random.Generator
        Independent child streams are drawn from it for the waypoints, the path noise,
        the landmark positions and the measurement noise, so the trajectory does not
        depend on the number of landmarks.

    Returns
    -------
    Dataset
        Landmark ids ``0..M-1``; ``true_poses``, ``true_landmarks`` set; anchor
        positions known when ``anchors_known``.
    """
    cfg = ScalingConfig() if config is None else config
    rng_wp, rng_path, rng_lm, rng_z = _child_rngs(rng, 4)
    wp = cfg.waypoints(rng_wp)
    commanded, true_poses = _follow(cfg, wp, rng_path)
    T = commanded.shape[0]
    M, K = cfg.n_landmarks, cfg.n_anchors
    if cfg.anchor_layout == "lattice":
        lm = np.vstack([_lattice_anchors(cfg), _random_landmarks(cfg, M - K, rng_lm)])
        anchors = np.arange(K, dtype=np.int64)
    else:
        lm = _random_landmarks(cfg, M, rng_lm)
        seen = _seen_landmarks(true_poses, lm, cfg.max_range)
        if seen.size < K:
            raise ValueError(f"only {seen.size} landmarks come within range of the trajectory; "
                             f"cannot choose {K} farthest-point anchors")
        anchors = np.sort(seen[_farthest_point(lm[seen], K)])
    ids = np.arange(M, dtype=np.int64)
    sensor = SensorKind(cfg.sensor)
    offsets, mids, z, zcov = _measure(
        true_poses[1:], lm, ids, sensor=sensor, max_range=cfg.max_range,
        min_range=cfg.min_range, fov=cfg.fov, sigma_range=cfg.sigma_range,
        sigma_bearing=cfg.sigma_bearing, max_per_step=cfg.max_per_step, rng=rng_z)
    init_cov = np.diag([cfg.initial_sigma_xy**2, cfg.initial_sigma_xy**2,
                        cfg.initial_sigma_phi**2])
    return Dataset(
        name=f"scaling({cfg.trajectory}, M={M}, L={cfg.side:g})", sensor=sensor,
        initial_pose=true_poses[0].copy(), initial_cov=init_cov,
        odometry=commanded, odometry_cov=np.tile(cfg.odometry_covariance, (T, 1, 1)),
        meas_offsets=offsets, meas_ids=mids, meas_z=z, meas_cov=zcov,
        landmark_ids=ids, anchor_ids=anchors, domain=cfg.grid,
        max_range=float(cfg.max_range), times=np.arange(T + 1) * cfg.dt,
        true_poses=true_poses, true_landmarks=lm,
        anchor_positions=lm[anchors].copy() if cfg.anchors_known else None,
        meta=_meta_from_config(cfg, scenario="scaling", n_steps_run=T),
    )


def _seen_landmarks(poses: NDArray[np.float64], lm: NDArray[np.float64],
                    max_range: float) -> NDArray[np.int64]:
    """Sorted indices of the landmarks within ``max_range`` of some pose."""
    pairs = cKDTree(poses[:, :2]).sparse_distance_matrix(cKDTree(lm), max_range,
                                                         output_type="ndarray")
    return np.unique(pairs["j"].astype(np.int64))


#: Reference configuration of the scaling families: 1,000 landmarks in 100 m x 100 m.
_REFERENCE = ScalingConfig()


def scaling_family(family: str, size: int, **overrides: object) -> ScalingConfig:
    """Configuration of one member of a scaling family.

    Parameters
    ----------
    family : str
        ``"domain"``: constant landmark density (that of the reference, 1,000 landmarks
        in 100 m x 100 m) in a domain whose side grows as ``sqrt(size)`` (rounded to
        whole cells), so the number seen per step stays bounded; ``"density"``: the
        reference domain with ``size`` landmarks (density grows with ``size``).
    size : int
        Number of landmarks M.
    **overrides
        Other :class:`ScalingConfig` fields (not ``n_landmarks``, and in the domain
        family not ``side``, which the family sets).

    Returns
    -------
    ScalingConfig
    """
    if family not in SCALING_FAMILIES:
        raise ValueError(f"unknown scaling family {family!r}; allowed: {SCALING_FAMILIES}")
    if "n_landmarks" in overrides:
        raise ValueError("n_landmarks is set by size, do not override it")
    if family == "domain" and "side" in overrides:
        raise ValueError("the domain family sets side from size; do not override it")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(ScalingConfig)}
    if unknown:
        raise ValueError(f"unknown ScalingConfig fields: {sorted(unknown)}")
    if not isinstance(size, int | np.integer) or isinstance(size, bool) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    cell = float(overrides.get("cell_size", _REFERENCE.cell_size))  # type: ignore[arg-type]
    if family == "domain":
        side = _REFERENCE.side * math.sqrt(size / _REFERENCE.n_landmarks)
        side = cell * max(1, round(side / cell))
    else:
        side = float(overrides.pop("side", _REFERENCE.side))  # type: ignore[arg-type]
    return dataclasses.replace(_REFERENCE, n_landmarks=int(size), side=side,
                               **overrides)  # type: ignore[arg-type]
