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

Scaling families (:func:`scaling_family`, design sections 2.10 and 5)
---------------------------------------------------------------------
``"coverage"`` is the family for scaling claims: M mapped landmarks at 0.1 per m^2 in
a square of side ``sqrt(M / 0.1)``; a lawnmower with an even number of lanes at most
``max_range`` apart (:func:`coverage_lane_spacing`) that sees every landmark, driven
1.25 times (:data:`COVERAGE_PASSES`: the final fifth of the run has the map full); K
anchors known a priori on the lane lattice (:func:`lane_lattice_anchors`: a row midway
between each pair of lanes, pitch ``0.85 max_range`` along it, so that two anchors are
in view everywhere on a lane), on top of the M, at constant density: K/M is about
0.17 at every size. ``anchors_known=False`` keeps the same data with the anchors
estimated jointly (labelled "joint anchors"). ``"density"`` keeps the 100 m square and
grows the density, with the same lanes and anchors; ``"domain_k9"`` is the legacy
constant-density family with K = 9 (anchors get sparser as the domain grows; not for
scaling claims). :func:`map_growth` and :func:`anchors_in_view` count, per step, the
landmarks in the map, those seen and the anchors in view; each scaling dataset's
``meta`` records K/M, the step from which the map is full and the fraction of steps
with two anchors in view.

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
from hybrid.models import compose_chain, range_bearing, range_only, wrap_angle
from hybrid.validation import check_fields, param

__all__ = [
    "measure",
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
    "COVERAGE_DENSITY",
    "COVERAGE_PASSES",
    "ANCHOR_SPACING_FACTOR",
    "coverage_lane_spacing",
    "lane_lattice_anchors",
    "map_growth",
    "anchors_in_view",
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

#: Anchor layouts of the scalable generator.
ANCHOR_LAYOUTS = ("lattice", "farthest", "lanes")

#: Scaling families accepted by :func:`scaling_family`; ``"coverage"`` is the one for
#: scaling claims, ``"domain_k9"`` is the legacy constant-density family (K = 9 fixed).
SCALING_FAMILIES = ("coverage", "density", "domain_k9")

#: Landmark density of the coverage family (mapped landmarks per square metre).
COVERAGE_DENSITY = 0.1

#: Passes of the coverage family's lawnmower: one full coverage, then the last quarter of
#: the lanes again in reverse, so that the final fifth of the run has the map full.
COVERAGE_PASSES = 1.25

#: Default along-row anchor pitch of the lane lattice, in units of ``max_range``
#: (:func:`lane_lattice_anchors`): below ``sqrt(3) / 2``, the largest pitch that keeps two
#: anchors of the adjacent row in range from every point of a lane when lanes are up to
#: ``max_range`` apart (rows ``s / 2`` from the lane: ``sqrt((s/2)^2 + a^2) <= max_range``).
#: Sparser pitches (``anchor_spacing``) give fewer anchors in view; the hybrid's accuracy
#: against the pitch is measured by the coverage-family sweep, not assumed here.
ANCHOR_SPACING_FACTOR = 0.85

_FULL_FOV = 2.0 * math.pi
#: Field-of-view rule: in (0, 2 pi], with 1e-12 of slack for a rounded 2 pi.
_FOV = f"(0, {_FULL_FOV + 1e-12!r}]"
_POS = "(0, inf)"


# --------------------------------------------------------------------------- helpers
def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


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


def measure(poses: NDArray[np.float64], landmarks: NDArray[np.float64],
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

    dt: float = param(0.1, interval=_POS)
    u: float = param(1.0, interval=_POS)
    sigma_v: float = param(0.1, interval=_POS)
    radius: float = param(4.0, interval=_POS)
    centre: tuple[float, float] = (5.0, 5.0)
    n_laps: float = param(4.0, interval=_POS)
    n_steps: int | None = param(None, integer=True, interval="[0, inf)", optional=True)
    sigma_range: float = param(0.1, interval=_POS)
    sigma_bearing: float = param(math.radians(1.0), interval=_POS)
    max_range: float = param(6.0, interval=_POS)
    fov: float = param(_FULL_FOV, interval=_FOV)
    landmarks: tuple[tuple[float, float], ...] = PAPER_LANDMARKS
    n_anchors: int = param(1, one_of=(1, 3))
    anchors_known: bool = True
    initial_sigma_xy: float = param(1e-3, interval=_POS)
    initial_sigma_phi: float = param(1e-3, interval=_POS)
    odometry_cov_floor: float = param(1e-8, interval=_POS)

    def __post_init__(self) -> None:
        check_fields(self)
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
    true_poses = compose_chain(start, true_inc)

    odo = np.tile(cfg.odometry_increment(), (T, 1))
    odo_cov = np.tile(cfg.odometry_covariance(), (T, 1, 1))

    lm = np.asarray(cfg.landmarks, dtype=float)
    ids = np.arange(lm.shape[0], dtype=np.int64)
    offsets, mids, z, zcov = measure(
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
        max_range=float(cfg.max_range), times=np.arange(T + 1, dtype=np.float64) * cfg.dt,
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
        farthest-point sampling among the landmarks the trajectory sees;
        ``"lanes"``: the lane lattice of :func:`lane_lattice_anchors` (rows midway
        between pairs of lawnmower lanes, pitch ``anchor_spacing`` along a row), for
        which ``n_anchors`` must equal the number of lattice points.
    anchors_known : bool
        Whether the true anchor positions are handed to the methods ("fixed a
        priori"); False: they are estimated jointly with the pose (the hybrid's anchor
        EKF then costs O(K^2) per update) and the dataset's name says "joint anchors".
    anchor_spacing : float or None
        Along-row anchor pitch (m) of the ``"lanes"`` layout, rounded down so that a
        whole number of pitches fits in ``side``; None means
        ``ANCHOR_SPACING_FACTOR * max_range``. Unused by the other layouts.
    family : str
        Label of the scaling family this configuration belongs to (``""`` for none);
        it only names the dataset and is recorded in its ``meta``.
    trajectory : str
        ``"circle"``, ``"lawnmower"`` (coverage) or ``"random_waypoints"``.
    n_steps : int or None
        Number of steps; None runs ``n_passes`` passes of the trajectory (a pass is
        one lap, one full coverage, one closed waypoint tour). With a number the
        waypoints repeat (the circle and tour cyclically, the lawnmower back and forth).
    n_passes : float
        Length of the run in passes when ``n_steps`` is None (>= 1; the run ends at
        waypoint ``round(n_passes * W)``, ``W`` the number of waypoint legs of a
        pass). A lawnmower run beyond one pass drives the lanes back in reverse order,
        so the map is full over the part after the first pass.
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

    n_landmarks: int = param(1000, integer=True, interval="[1, inf)")
    side: float = param(100.0, interval=_POS)
    cell_size: float = param(0.5, interval=_POS)
    boundary_margin: float = param(0.1, interval="[0, inf)")
    n_anchors: int = param(9, integer=True, interval="[1, inf)")
    anchor_layout: str = param("lattice", one_of=ANCHOR_LAYOUTS)
    anchors_known: bool = True
    anchor_spacing: float | None = param(None, interval=_POS, optional=True)
    family: str = ""
    trajectory: str = param("lawnmower", one_of=TRAJECTORIES)
    n_steps: int | None = param(None, integer=True, interval="[0, inf)", optional=True)
    n_passes: float = param(1.0, interval="[1, inf)")
    dt: float = param(1.0, interval=_POS)
    speed: float = param(1.0, interval=_POS)
    min_turn_radius: float = param(2.0, interval=_POS)
    heading_gain: float = param(1.0, interval=_POS)
    waypoint_tolerance: float = param(2.0, interval=_POS)
    lane_spacing: float | None = param(None, interval=_POS, optional=True)
    circle_radius: float | None = param(None, interval=_POS, optional=True)
    n_waypoints: int = param(20, integer=True, interval="[2, inf)")
    odometry_sigma: tuple[float, float, float] = (0.02, 0.01, 0.005)
    sensor: str = param("range_bearing", one_of=tuple(k.value for k in SensorKind))
    max_range: float = param(6.0, interval=_POS)
    min_range: float = param(0.5, interval="[0, inf)")
    fov: float = param(_FULL_FOV, interval=_FOV)
    sigma_range: float = param(0.1, interval=_POS)
    sigma_bearing: float = param(math.radians(1.0), interval=_POS)
    max_per_step: int | None = param(None, integer=True, interval="[1, inf)", optional=True)
    initial_sigma_xy: float = param(1e-3, interval=_POS)
    initial_sigma_phi: float = param(1e-3, interval=_POS)

    def __post_init__(self) -> None:
        check_fields(self)
        if not isinstance(self.family, str):
            raise ValueError(f"ScalingConfig.family must be a string label, got "
                             f"{self.family!r}")
        if self.n_anchors > self.n_landmarks:
            raise ValueError(f"n_anchors ({self.n_anchors}) must not exceed n_landmarks "
                             f"({self.n_landmarks})")
        n = self.side / self.cell_size
        if abs(n - round(n)) > 1e-9 * max(n, 1.0):
            raise ValueError(f"side ({self.side}) must be a whole multiple of cell_size "
                             f"({self.cell_size})")
        if self.boundary_margin >= 0.5 * self.cell_size:
            raise ValueError(f"boundary_margin must be below cell_size / 2 = "
                             f"{0.5 * self.cell_size}, got {self.boundary_margin}")
        if self.anchor_layout == "lattice" and self.n_anchors > self.grid.n_cells:
            raise ValueError(f"{self.n_anchors} lattice anchors do not fit in "
                             f"{self.grid.n_cells} cells")
        if not 0 < self.heading_gain * self.dt < 2:
            raise ValueError(f"heading_gain * dt must lie in (0, 2) for a stable heading "
                             f"loop, got {self.heading_gain * self.dt}")
        if self.waypoint_tolerance < self.min_turn_radius:
            raise ValueError(f"waypoint_tolerance ({self.waypoint_tolerance}) must be at least "
                             f"min_turn_radius ({self.min_turn_radius})")
        if self.circle_radius is not None and self.circle_radius > 0.5 * self.side:
            raise ValueError(f"circle_radius ({self.circle_radius}) must not exceed "
                             f"side / 2 ({0.5 * self.side})")
        sig = np.asarray(self.odometry_sigma, dtype=float)
        if sig.shape != (3,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError(f"ScalingConfig.odometry_sigma must be three positive numbers "
                             f"(full-rank Q), got {self.odometry_sigma!r}")
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range "
                             f"({self.max_range})")
        if self.anchor_layout == "lanes":
            k = lane_lattice_anchors(self).shape[0]
            if self.n_anchors != k:
                raise ValueError(f"the 'lanes' anchor layout of this configuration has {k} "
                                 f"lattice points, but n_anchors is {self.n_anchors}")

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

    def lane_ys(self) -> NDArray[np.float64]:
        """Ordinates (m) of the lawnmower lanes, shape (n_lanes,), ascending.

        Lanes are ``lane_spacing`` (default ``max_range``) apart, the first one
        ``inset = min(lane_spacing / 2, side / 4)`` above the lower edge, as many as
        fit below ``side - inset``.
        """
        L = float(self.side)
        spacing = self.max_range if self.lane_spacing is None else self.lane_spacing
        inset = min(0.5 * spacing, 0.25 * L)
        n_lanes = int(math.floor((L - 2 * inset) / spacing + 1e-9)) + 1
        return inset + spacing * np.arange(n_lanes, dtype=np.float64)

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
            y = self.lane_ys()
            n_lanes = y.size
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


def coverage_lane_spacing(side: float, max_range: float) -> float:
    """Lawnmower lane spacing of the scaling families (m): an even number of lanes.

    ``n_lanes = 2 ceil(side / (2 max_range))`` lanes, ``side / n_lanes`` apart (so at
    most ``max_range``), the outer ones half a spacing from the edges: every point of
    the square lies within half a spacing (``<= max_range / 2``) of a lane, so the
    lawnmower sees every landmark, and the lanes pair up for :func:`lane_lattice_anchors`.

    Parameters
    ----------
    side : float
        Side of the square domain (m).
    max_range : float
        Sensor range (m).

    Returns
    -------
    float
        The lane spacing (m).
    """
    _positive("side", side)
    _positive("max_range", max_range)
    return float(side) / (2 * math.ceil(float(side) / (2.0 * max_range) - 1e-9))


def lane_lattice_anchors(config: ScalingConfig) -> NDArray[np.float64]:
    """Anchor positions of the lane lattice, snapped to cell centres, shape (K, 2) (m).

    Rows run parallel to the lawnmower lanes (:meth:`ScalingConfig.lane_ys`), one midway
    between each pair of lanes ``(0, 1), (2, 3), ...`` (with an odd number of lanes, one
    more midway between the last two; with one lane, on it), so each lane has a row half
    a lane spacing ``s`` to one side and rows are ``2 s`` apart. Along a row the pitch is
    ``a = side / ceil(side / anchor_spacing)`` (at most ``anchor_spacing``, default
    ``ANCHOR_SPACING_FACTOR * max_range``), points at ``(i + 1/2) a``.

    A vehicle on a lane has the row at lateral distance ``s / 2``; the two nearest
    anchors of that row are within ``sqrt((s/2)^2 + a^2)``, so two anchors are in view
    wherever on the lane when ``a <= sqrt(max_range^2 - s^2 / 4)`` (0.87 ``max_range``
    for ``s = max_range``), and at least one when ``a <= 2 sqrt(max_range^2 - s^2/4)``.
    The anchor density is ``1 / (2 s a)`` whatever the side, so K grows like the area.

    Parameters
    ----------
    config : ScalingConfig
        Uses ``side``, ``cell_size``, ``max_range``, ``lane_spacing`` and
        ``anchor_spacing`` (not ``anchor_layout`` or ``n_anchors``).

    Returns
    -------
    ndarray, shape (K, 2)
        Row by row from the bottom, left to right.
    """
    L = float(config.side)
    ys = config.lane_ys()
    if ys.size == 1:
        rows = ys.copy()
    else:
        rows = 0.5 * (ys[0:-1:2] + ys[1::2])
        if ys.size % 2:
            rows = np.append(rows, 0.5 * (ys[-2] + ys[-1]))
    a = (ANCHOR_SPACING_FACTOR * config.max_range if config.anchor_spacing is None
         else float(config.anchor_spacing))
    n_cols = max(1, int(math.ceil(L / a - 1e-9)))
    xs = (np.arange(n_cols) + 0.5) * (L / n_cols)
    pts = np.stack(np.broadcast_arrays(xs[None, :], rows[:, None]), axis=-1).reshape(-1, 2)
    g = config.grid
    return g.centres(g.cell_index(pts))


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

    Closed trajectories repeat their waypoints cyclically; the lawnmower goes back and
    forth over its lanes (lanes ``0..n-1``, then ``n-2..0``, ...), each lane driven in
    the direction of the first pass. The heading controller acts on the true pose:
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
    period = W
    # one pass: back to the start / to the last lane end; n_passes of them
    end_ordinal = max(1, int(round(cfg.n_passes * (W if closed else W - 1))))
    step_len = cfg.speed * cfg.dt
    seg = np.hypot(*np.diff(np.vstack([wp, wp[:1]]) if closed else wp, axis=0).T)
    if cfg.n_steps is None:
        one_pass = True
        cap = int(math.ceil(4.0 * cfg.n_passes * seg.sum() / step_len)) + 1000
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

    n_lanes = W // 2
    lane_period = max(1, 2 * (n_lanes - 1))

    def target(j: int) -> list[float]:
        if closed:
            return wpl[j % period]
        # lawnmower: lanes ping-pong 0..n-1, n-2..0, 1..; each lane always driven in its
        # own direction, so every change of lane is the same 180 deg turn onto the next
        # lane (never a U-turn back along a lane, which would leave the domain)
        m = (j // 2) % lane_period
        lane = m if m < n_lanes else lane_period - m
        return wpl[2 * lane + (j % 2)]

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
    if cfg.anchor_layout in ("lattice", "lanes"):
        lat = _lattice_anchors(cfg) if cfg.anchor_layout == "lattice" \
            else lane_lattice_anchors(cfg)
        lm = np.vstack([lat, _random_landmarks(cfg, M - K, rng_lm)])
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
    offsets, mids, z, zcov = measure(
        true_poses[1:], lm, ids, sensor=sensor, max_range=cfg.max_range,
        min_range=cfg.min_range, fov=cfg.fov, sigma_range=cfg.sigma_range,
        sigma_bearing=cfg.sigma_bearing, max_per_step=cfg.max_per_step, rng=rng_z)
    init_cov = np.diag([cfg.initial_sigma_xy**2, cfg.initial_sigma_xy**2,
                        cfg.initial_sigma_phi**2])
    mapped = ~np.isin(ids, anchors)
    n_in_map, _ = _growth(offsets, mids, ids[mapped])
    in_view = _growth(offsets, mids, anchors)[1]
    full = np.flatnonzero(n_in_map == n_in_map[-1]) if T else np.zeros(1, dtype=np.int64)
    how = "known anchors" if cfg.anchors_known else "joint anchors"
    extra = {
        "scenario": "scaling", "n_steps_run": T,
        "n_mapped": int(M - K), "k_over_m": float(K / max(M - K, 1)),
        "anchors": "known a priori" if cfg.anchors_known
        else "joint: estimated with the pose (anchor EKF O(K^2))",
        "n_mapped_seen": int(n_in_map[-1]) if T else 0,
        # first step after which no new landmark enters the map (the map is full)
        "map_full_step": int(full[0]) if T else 0,
        "frac_steps_two_anchors_in_view": float(np.mean(in_view >= 2)) if T else 0.0,
        "frac_steps_no_anchor_in_view": float(np.mean(in_view == 0)) if T else 0.0,
    }
    if cfg.anchor_layout == "lanes":
        lanes = cfg.lane_ys()
        extra["lane_spacing_m"] = float(lanes[1] - lanes[0]) if lanes.size > 1 \
            else float(cfg.side)
        n_cols = int(math.ceil(cfg.side / (ANCHOR_SPACING_FACTOR * cfg.max_range
                                           if cfg.anchor_spacing is None
                                           else cfg.anchor_spacing) - 1e-9))
        extra["anchor_pitch_m"] = float(cfg.side / max(n_cols, 1))
    label = cfg.family or "scaling"
    return Dataset(
        name=f"{label}({cfg.trajectory}, M={M - K}+K={K}, L={cfg.side:g}, {how})",
        sensor=sensor,
        initial_pose=true_poses[0].copy(), initial_cov=init_cov,
        odometry=commanded, odometry_cov=np.tile(cfg.odometry_covariance, (T, 1, 1)),
        meas_offsets=offsets, meas_ids=mids, meas_z=z, meas_cov=zcov,
        landmark_ids=ids, anchor_ids=anchors, domain=cfg.grid,
        max_range=float(cfg.max_range), times=np.arange(T + 1, dtype=np.float64) * cfg.dt,
        true_poses=true_poses, true_landmarks=lm,
        anchor_positions=lm[anchors].copy() if cfg.anchors_known else None,
        meta=_meta_from_config(cfg, **extra),
    )


def _growth(offsets: NDArray[np.int64], meas_ids: NDArray[np.int64],
            which: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Cumulative distinct and per-step distinct counts of the measured ids in ``which``.

    ``offsets`` (T + 1,) are CSR offsets of the measurements by step; repeated ids within
    a step count once.
    """
    T = offsets.size - 1
    steps = np.repeat(np.arange(T, dtype=np.int64), np.diff(offsets))
    keep = np.isin(meas_ids, which)
    steps, mid = steps[keep], meas_ids[keep]
    if not steps.size:
        z = np.zeros(T, dtype=np.int64)
        return z, z.copy()
    lo = int(mid.min())
    span = int(mid.max()) - lo + 1
    pairs = np.unique(steps * span + (mid - lo))  # distinct (step, id), sorted by step
    n_seen = np.bincount(pairs // span, minlength=T).astype(np.int64)
    _, first = np.unique(pairs % span, return_index=True)  # first step of each id
    new = np.bincount(pairs[first] // span, minlength=T)
    return np.cumsum(new).astype(np.int64), n_seen


def map_growth(dataset: Dataset, *, include_anchors: bool = False
               ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """How the map grows: landmarks in the map and landmarks seen, per step.

    Parameters
    ----------
    dataset : Dataset
        Any dataset (simulated or real); only its measurements and ids are used.
    include_anchors : bool
        Count the anchors too (default: only the mapped landmarks, the paper's
        environmental components).

    Returns
    -------
    n_in_map : ndarray of int64, shape (T,)
        Distinct landmarks measured in steps ``0..t`` (non-decreasing).
    n_seen : ndarray of int64, shape (T,)
        Distinct landmarks measured at step ``t``.

    Examples
    --------
    The map is full from the first step at which ``n_in_map`` reaches its last value:
    ``np.argmax(n_in_map == n_in_map[-1])``.
    """
    ids = np.asarray(dataset.landmark_ids, dtype=np.int64)
    which = ids if include_anchors else ids[~np.isin(ids, dataset.anchor_ids)]
    return _growth(np.asarray(dataset.meas_offsets, dtype=np.int64),
                   np.asarray(dataset.meas_ids, dtype=np.int64), which)


def anchors_in_view(dataset: Dataset) -> NDArray[np.int64]:
    """Number of distinct anchors measured at each step, shape (T,).

    Parameters
    ----------
    dataset : Dataset

    Returns
    -------
    ndarray of int64, shape (T,)
    """
    return _growth(np.asarray(dataset.meas_offsets, dtype=np.int64),
                   np.asarray(dataset.meas_ids, dtype=np.int64),
                   np.asarray(dataset.anchor_ids, dtype=np.int64))[1]


def _seen_landmarks(poses: NDArray[np.float64], lm: NDArray[np.float64],
                    max_range: float) -> NDArray[np.int64]:
    """Sorted indices of the landmarks within ``max_range`` of some pose."""
    pairs = cKDTree(poses[:, :2]).sparse_distance_matrix(cKDTree(lm), max_range,
                                                         output_type="ndarray")
    return np.unique(pairs["j"].astype(np.int64))


#: Reference configuration of the scaling families: 1,000 landmarks in 100 m x 100 m.
_REFERENCE = ScalingConfig()

#: Fields a family sets itself (they cannot be overridden).
_FAMILY_FIELDS = {
    "coverage": ("n_landmarks", "side", "n_anchors", "anchor_layout", "lane_spacing",
                 "trajectory", "family"),
    "density": ("n_landmarks", "n_anchors", "anchor_layout", "lane_spacing", "family"),
    "domain_k9": ("n_landmarks", "side", "family"),
}


def _lane_family(family: str, size: int, side: float,
                 overrides: dict[str, object]) -> ScalingConfig:
    """A member of a lane-lattice family: ``size`` mapped landmarks plus the K anchors."""
    base = dataclasses.replace(_REFERENCE, **overrides)  # type: ignore[arg-type]
    lane = coverage_lane_spacing(side, base.max_range)
    probe = dataclasses.replace(base, side=side, lane_spacing=lane, n_landmarks=1,
                                n_anchors=1, anchor_layout="lattice")
    K = lane_lattice_anchors(probe).shape[0]
    return dataclasses.replace(probe, n_landmarks=int(size) + K, n_anchors=K,
                               anchor_layout="lanes", family=family)


def scaling_family(family: str, size: int, **overrides: object) -> ScalingConfig:
    """Configuration of one member of a scaling family.

    Families
    --------
    ``"coverage"`` (the family for scaling claims)
        Constant density :data:`COVERAGE_DENSITY` (0.1 per m^2) of ``size`` = M mapped
        landmarks (the paper's environmental components) in a square of side
        ``sqrt(M / 0.1)`` rounded to whole cells; a lawnmower pass over the whole square
        with ``n_lanes = 2 ceil(side / (2 max_range))`` lanes ``side / n_lanes`` apart
        (:func:`coverage_lane_spacing`; every point within half a spacing of a lane, so
        every landmark is seen); the run is one pass, about ``side^2 / lane spacing``
        steps of 1 m, so it grows with the area. K anchors on the lane lattice
        (:func:`lane_lattice_anchors`: rows midway between lane pairs, along-row pitch
        ``ANCHOR_SPACING_FACTOR * max_range`` unless ``anchor_spacing`` is given), ids
        ``0..K-1``, *in addition to* the M mapped landmarks (ids ``K..K+M-1``): the
        anchor density is constant, K grows like M and K/M stays constant. Anchors are
        known a priori by default ("fixed a priori" in the paper: the Bayesian part is
        a pose-only EKF, O(1) per step); ``anchors_known=False`` estimates them jointly
        (the hybrid's anchor EKF then costs O(K^2); the dataset name says "joint
        anchors").
    ``"density"``
        The reference 100 m square (or ``side``) with ``size`` mapped landmarks (the
        density grows with M), the same lane spacing and lane-lattice anchors (K fixed
        by the domain, on top of the M), lawnmower by default.
    ``"domain_k9"`` (legacy, not for scaling claims)
        The former ``"domain"`` family: ``size`` landmarks *including* K = 9 anchors on
        a 3 x 3 lattice, constant density in a side growing as ``sqrt(size)``, lanes
        ``max_range`` apart. With the anchor count fixed the anchors get sparser as the
        domain grows and the pose estimate drifts between them.

    Parameters
    ----------
    family : str
        One of :data:`SCALING_FAMILIES`.
    size : int
        Number M of mapped landmarks (``domain_k9``: of landmarks, anchors included).
    **overrides
        Other :class:`ScalingConfig` fields (not those the family sets: coverage sets
        ``n_landmarks``, ``side``, ``n_anchors``, ``anchor_layout``, ``lane_spacing``
        and ``trajectory``; density all of those but ``side`` and ``trajectory``;
        domain_k9 ``n_landmarks`` and ``side``). ``max_range``, ``cell_size`` and
        ``anchor_spacing`` change the rule's outcome.

    Returns
    -------
    ScalingConfig

    Raises
    ------
    ValueError
        An unknown family (``"domain"`` names its replacements), a field the family
        sets, an unknown field or a bad size.
    """
    if family == "domain":
        raise ValueError("the scaling family 'domain' was replaced: use 'coverage' (constant "
                         "density, anchors at constant density, full coverage; the family for "
                         "scaling claims) or 'domain_k9' (the old family, K = 9 fixed, legacy)")
    if family not in SCALING_FAMILIES:
        raise ValueError(f"unknown scaling family {family!r}; allowed: {SCALING_FAMILIES}")
    fixed = sorted(set(overrides) & set(_FAMILY_FIELDS[family]))
    if fixed:
        raise ValueError(f"the {family} family sets {fixed} itself (n_landmarks from size); "
                         f"do not override them")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(ScalingConfig)}
    if unknown:
        raise ValueError(f"unknown ScalingConfig fields: {sorted(unknown)}")
    if not isinstance(size, int | np.integer) or isinstance(size, bool) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    cell = float(overrides.get("cell_size", _REFERENCE.cell_size))  # type: ignore[arg-type]
    if family == "coverage":
        side = cell * max(1, round(math.sqrt(size / COVERAGE_DENSITY) / cell))
        overrides.setdefault("n_passes", COVERAGE_PASSES)
        return _lane_family(family, int(size), side, overrides)
    if family == "density":
        side = float(overrides.pop("side", _REFERENCE.side))  # type: ignore[arg-type]
        return _lane_family(family, int(size), side, overrides)
    side = _REFERENCE.side * math.sqrt(size / _REFERENCE.n_landmarks)
    side = cell * max(1, round(side / cell))
    return dataclasses.replace(_REFERENCE, n_landmarks=int(size), side=side, family=family,
                               **overrides)  # type: ignore[arg-type]
