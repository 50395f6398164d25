"""Closed-loop simulation: a policy steers the vehicle from the mapper's estimates.

At step ``t`` the policy (:mod:`compare.data.policies`) gets a
:class:`~compare.data.policies.MapperView` of the mapper after ``t`` steps and returns
``(v, omega)``; the true vehicle moves by the commanded arc plus noise, the sensor
measures the landmarks in range at the new true pose, and the mapper consumes that step.
The controls therefore depend on the mapper's estimates, never on the truth or the
future (non-anticipative, the condition of the paper's separation principle).

A closed-loop dataset cannot be generated apart from its mapper, so
:func:`closed_loop_dataset` runs the loop *with a mapper built exactly as the harness
builds it* (:func:`build_mapper`: the method's :data:`compare.core.methods.COMPARISON_DEFAULTS`,
:func:`compare.core.methods.build_config`, the harness's mapper generator for the seed) and
records the commanded odometry and the measurements into a :class:`~hybrid.data.Dataset`.
Mappers are deterministic per seed, so replaying that dataset through the same method
with the same seed in the harness (:func:`compare.run.sweep.run_sweep`) reproduces the
loop's estimates bit for bit (``tests/test_separation.py`` checks it); the run record
then has every metric of an ordinary run.

The world
---------
The scalable generator's world (:func:`compare.data.simulate.scaling_scenario` with zero
steps): ``n_landmarks`` landmarks in a ``side`` square with ``cell_size`` cells, of
which ``n_anchors`` are anchors known a priori on a regular lattice (design 2.10: the
pose stays observable), the rest uniform and at least ``boundary_margin`` from the cell
boundaries. Every policy starts from the same pose: the first waypoint of the
generator's circle (left of the centre, heading down). Motion: the commanded arc
(:func:`compare.data.simulate.arc_increment`) plus ``N(0, diag(odometry_sigma)^2)`` in the
body frame, as the scalable generator; the methods are told the commanded increment and
that covariance. Sensing: range-bearing, every landmark within ``[min_range,
max_range]``, Gaussian noise (``compare.data.simulate.measure``, the generator's sensor).

Seeds
-----
The dataset's ``rng`` (the harness's ``default_rng(dataset seed)``) is split with
``rng.spawn(3)`` into the world, the motion noise and the measurement noise. The policy's
generator is *not* spawned from it: a child of the dataset's seed sequence carries the
dataset's entropy and its spawn key (``bit_generator.seed_seq``), from which the world's
and the noise's generators are rebuilt exactly. :func:`policy_rng` gives the policy a seed
sequence of its own instead, whose entropy is a SHA-256 digest of
:data:`POLICY_STREAM_TAG` and the dataset's entropy and spawn key: the same dataset seed
gives the same policy stream bit for bit, and nothing in the policy's generator holds
the dataset's entropy. (A digest of a small integer seed can still be matched by
enumerating seeds, as can the estimates a policy sees; a deterministic simulation cannot
keep its seed secret from code that knows how it is made. What the closed loop
guarantees is that nothing it hands a policy *leads* to the world.)

The mapper in the loop gets ``compare.core.methods.mapper_rng(s)``
with ``s = mapper_seed``, or, when ``mapper_seed`` is None, ``s`` = the integer seed of
``rng`` itself (its ``SeedSequence`` entropy): the same seed the harness gives the
mapper of a :class:`~compare.core.specs.RunSpec` whose ``seed`` equals its dataset's seed
(:func:`compare.experiments.separation.separation_specs` builds those), so the replay matches.

What the policy is handed
-------------------------
Only objects no one else holds (:func:`compare.data.policies.detached` copies): its
:class:`~compare.data.policies.VehicleLimits`, a read-only copy of the dataset's static
information (:func:`compare.data.policies.read_only_info`; its domain grid and range are
copies too, not the world's objects), its own generator, and per step a
:class:`~compare.data.policies.MapperView` built from copies of the mapper's outputs and the
step index ``view.t``. ``gc.get_referrers`` on any of them leads to the policy and its
views only (``tests/test_integrity.py`` walks both directions).
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from compare.core.methods import COMPARISON_DEFAULTS, build_config, mapper_rng, resolve_method
from compare.data.policies import MapperView, VehicleLimits, detached, make_policy, read_only_info
from compare.data.simulate import ScalingConfig, arc_increment, measure, scaling_scenario
from hybrid.contract import LandmarkEstimates, Mapper
from hybrid.data import Dataset, DatasetInfo, SensorKind, Step
from hybrid.models import compose

__all__ = ["closed_loop_dataset", "run_closed_loop", "ClosedLoopRun", "build_mapper",
           "mapper_seed_of", "closed_loop_world", "policy_rng", "POLICY_STREAM_TAG"]

#: Domain-separation tag hashed into every policy's seed sequence (:func:`policy_rng`).
POLICY_STREAM_TAG = "hybrid-splam/closed-loop/policy-stream/v1"


def mapper_seed_of(rng: np.random.Generator) -> int:
    """The integer seed ``rng`` was made from (``numpy.random.default_rng(seed)``).

    Raises
    ------
    ValueError
        ``rng`` was not made from a plain integer seed (a spawned child, a bit generator
        without seed sequence): pass ``mapper_seed`` explicitly then.
    """
    ss = getattr(rng.bit_generator, "seed_seq", None)
    ent = getattr(ss, "entropy", None)
    if not isinstance(ent, int | np.integer) or tuple(getattr(ss, "spawn_key", ())) != ():
        raise ValueError("cannot tell the integer seed of this generator (not made by "
                         "numpy.random.default_rng(seed)); pass mapper_seed explicitly")
    return int(ent)


def _seed_ints(x: object) -> list[int]:
    """A seed sequence's entropy or spawn key as a list of Python ints."""
    if x is None:
        return []
    if isinstance(x, int | np.integer):
        return [int(x)]
    return [int(e) for e in np.asarray(x, dtype=object).ravel()]


def policy_rng(rng: np.random.Generator) -> np.random.Generator:
    """The policy's own generator for a closed loop driven by ``rng`` (module notes).

    Its seed sequence has the entropy ``SHA-256(POLICY_STREAM_TAG, entropy, spawn key)``
    of ``rng``'s seed sequence (as a 256-bit integer) and an empty spawn key: a pure
    function of ``rng``'s seed, independent of the streams ``rng.spawn`` gives, and
    holding neither the entropy nor the spawn key of ``rng``. ``rng`` is not advanced.

    Parameters
    ----------
    rng : numpy.random.Generator
        The dataset's generator (made from a ``SeedSequence``).

    Returns
    -------
    numpy.random.Generator
        PCG64, as ``numpy.random.default_rng``.

    Raises
    ------
    ValueError
        ``rng``'s bit generator has no ``SeedSequence`` (then it cannot be spawned either).
    """
    ss = getattr(rng.bit_generator, "seed_seq", None)
    if not isinstance(ss, np.random.SeedSequence):
        raise ValueError("the closed loop needs a generator made from a SeedSequence "
                         "(numpy.random.default_rng(seed))")
    material = repr((POLICY_STREAM_TAG, _seed_ints(ss.entropy), _seed_ints(ss.spawn_key),
                     int(ss.pool_size)))
    digest = hashlib.sha256(material.encode("ascii")).digest()
    return np.random.default_rng(np.random.SeedSequence(int.from_bytes(digest, "little")))


def build_mapper(method: str, info: DatasetInfo, seed: int,
                 config: dict[str, Any] | None = None) -> Mapper:
    """A mapper built exactly as :func:`compare.run.runner.run_method` builds it.

    Parameters
    ----------
    method : str
        Registry name (:data:`compare.core.methods.METHODS`) or ``package.module:Class``.
    info : DatasetInfo
    seed : int
        The run's mapper seed (``RunSpec.seed``).
    config : dict, optional
        Overrides, merged over :data:`compare.core.methods.COMPARISON_DEFAULTS`.
    """
    items = {**COMPARISON_DEFAULTS.get(method, {}), **dict(config or {})}
    cls = resolve_method(method)
    return cls(info, build_config(cls, items), rng=mapper_rng(int(seed)))


def closed_loop_world(rng: np.random.Generator, *, side: float, cell_size: float,
                      n_landmarks: int, n_anchors: int, boundary_margin: float,
                      max_range: float, min_range: float, sigma_range: float,
                      sigma_bearing: float, odometry_sigma: tuple[float, float, float],
                      speed: float, dt: float, min_turn_radius: float,
                      initial_sigma_xy: float = 1e-3, initial_sigma_phi: float = 1e-3
                      ) -> Dataset:
    """The world of a closed-loop run as a zero-step dataset of the scalable generator.

    Returns
    -------
    Dataset
        No steps; ``true_landmarks``, ``anchor_ids``, ``anchor_positions`` (lattice,
        known a priori), ``domain``, ``initial_pose`` (the circle's first waypoint) and
        ``initial_cov``; ``meta`` holds the :class:`~compare.data.simulate.ScalingConfig`.
    """
    cfg = ScalingConfig(n_landmarks=int(n_landmarks), side=float(side),
                        cell_size=float(cell_size), boundary_margin=float(boundary_margin),
                        n_anchors=int(n_anchors), anchor_layout="lattice", anchors_known=True,
                        trajectory="circle", n_steps=0, dt=float(dt), speed=float(speed),
                        min_turn_radius=float(min_turn_radius),
                        waypoint_tolerance=float(max(min_turn_radius, 1.0)),
                        # three floats: ScalingConfig checks the length
                        odometry_sigma=cast(tuple[float, float, float],
                                            tuple(float(s) for s in odometry_sigma)),
                        max_range=float(max_range), min_range=float(min_range),
                        sigma_range=float(sigma_range), sigma_bearing=float(sigma_bearing),
                        initial_sigma_xy=float(initial_sigma_xy),
                        initial_sigma_phi=float(initial_sigma_phi), family="closed_loop")
    return scaling_scenario(cfg, rng=rng)


def _measure_at(pose: NDArray[np.float64], world: Dataset, rng: np.random.Generator,
                *, min_range: float, sigma_range: float, sigma_bearing: float
                ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Range-bearing measurements at one true pose (the scalable generator's sensor)."""
    assert world.true_landmarks is not None  # a simulated world carries its truth
    _, ids, z, cov = measure(pose[None, :], world.true_landmarks, world.landmark_ids,
                              sensor=SensorKind.RANGE_BEARING, max_range=world.max_range,
                              min_range=min_range, fov=2.0 * math.pi,
                              sigma_range=sigma_range, sigma_bearing=sigma_bearing,
                              max_per_step=None, rng=rng)
    return ids, z, cov


def _loop(m: Mapper, pol: Any, limits: VehicleLimits, world: Dataset, Q: NDArray,
          sightings: NDArray, true_poses: NDArray, pose_means: NDArray, controls: NDArray,
          odo: NDArray, offsets: NDArray, lists: tuple[list, list, list], times: NDArray,
          view_info: DatasetInfo, rng_path: np.random.Generator, rng_z: np.random.Generator,
          *, min_range: float, sigma_range: float, sigma_bearing: float) -> None:
    """The closed loop proper: fills the arrays and lists in place (one step per row)."""
    ids_l, z_l, c_l = lists
    lids = np.asarray(view_info.landmark_ids, dtype=np.int64)
    sig = np.sqrt(np.diag(Q))
    dt = limits.dt
    for t in range(len(controls)):
        view = MapperView.snapshot(m, t, sightings, info=view_info)
        v, om = limits.clip(*pol.control(view, view.t))
        controls[t] = (v, om)
        odo[t] = arc_increment(v, om, float(dt))
        true_poses[t + 1] = compose(true_poses[t], odo[t] + rng_path.standard_normal(3) * sig)
        ids, z, zc = _measure_at(true_poses[t + 1], world, rng_z, min_range=min_range,
                                 sigma_range=sigma_range, sigma_bearing=sigma_bearing)
        ids_l.append(ids)
        z_l.append(z)
        c_l.append(zc)
        offsets[t + 1] = offsets[t] + len(ids)
        sightings[np.searchsorted(lids, ids)] += 1
        m.step(Step(index=t, odometry=odo[t], odometry_cov=Q, landmark_ids=ids, z=z,
                    z_cov=zc, time=float(times[t + 1])))
        pose_means[t + 1] = m.pose_mean()


@dataclass(frozen=True, eq=False)
class ClosedLoopRun:
    """A closed-loop run: the dataset it recorded and what the mapper estimated.

    Attributes
    ----------
    dataset : Dataset
        Commanded odometry, measurements, truth; replayable in the harness.
    controls : ndarray, shape (T, 2)
        The policy's ``(v, omega)`` per step after clipping to the vehicle limits
        (m/s, rad/s); ``dataset.odometry[t] = arc_increment(v, omega, dt)``.
    pose_means : ndarray, shape (T + 1, 3)
        The mapper's pose mean after each step (row 0: before the first).
    final : LandmarkEstimates
        ``landmarks()`` after the last step.
    stats : dict
        ``stats()`` after the last step.
    mapper_seed : int
    """

    dataset: Dataset
    controls: NDArray[np.float64]
    pose_means: NDArray[np.float64]
    final: LandmarkEstimates
    stats: dict
    mapper_seed: int


def run_closed_loop(rng: np.random.Generator, *, policy: str = "info",
                    mapper: str = "hybrid", n_steps: int = 300, side: float = 16.0,
                    cell_size: float = 0.5, n_landmarks: int = 33, n_anchors: int = 9,
                    boundary_margin: float = 0.1, max_range: float = 4.0,
                    min_range: float = 0.5, sigma_range: float = 0.1,
                    sigma_bearing: float = math.radians(1.0),
                    odometry_sigma: tuple[float, float, float] = (0.02, 0.01, 0.005),
                    speed: float = 0.5, dt: float = 1.0, min_turn_radius: float = 1.0,
                    mapper_seed: int | None = None) -> ClosedLoopRun:
    """Simulate the closed loop (see the module notes); :func:`closed_loop_dataset` gives
    only its dataset.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the world and the motion and measurement noise (spawned), and of the
        policy's own generator (:func:`policy_rng`, not spawned); its integer seed is the
        default mapper seed.
    policy : str
        A name of :data:`compare.data.policies.POLICIES`.
    mapper : str
        The method that estimates in the loop (an online mapper).
    n_steps : int
        Steps (>= 1).
    side, cell_size, n_landmarks, n_anchors, boundary_margin : float, float, int, int, float
        The world (:class:`compare.data.simulate.ScalingConfig` fields; anchors on a lattice,
        known a priori; ``n_landmarks`` includes them).
    max_range, min_range, sigma_range, sigma_bearing : float
        The range-bearing sensor (m, m, m, rad).
    odometry_sigma : tuple of float
        Per-step increment noise ``(dx, dy, dphi)`` (m, m, rad).
    speed, dt, min_turn_radius : float
        Vehicle limits (:class:`compare.data.policies.VehicleLimits`; m/s, s, m).
    mapper_seed : int, optional
        Seed of the mapper (default: the integer seed of ``rng``).

    Returns
    -------
    ClosedLoopRun

    Raises
    ------
    ValueError
        Bad parameters, an unknown policy, or an offline mapper (a policy needs online
        estimates).
    """
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    T = int(n_steps)
    seed = mapper_seed_of(rng) if mapper_seed is None else int(mapper_seed)
    limits = VehicleLimits(speed=float(speed), dt=float(dt),
                           min_turn_radius=float(min_turn_radius))
    rng_world, rng_path, rng_z = rng.spawn(3)
    world = closed_loop_world(rng_world, side=side, cell_size=cell_size,
                              n_landmarks=n_landmarks, n_anchors=n_anchors,
                              boundary_margin=boundary_margin, max_range=max_range,
                              min_range=min_range, sigma_range=sigma_range,
                              sigma_bearing=sigma_bearing, odometry_sigma=odometry_sigma,
                              speed=speed, dt=dt, min_turn_radius=min_turn_radius)
    info = world.info
    m = build_mapper(mapper, info, seed)
    if not getattr(type(m), "online", True):
        raise ValueError(f"method {mapper!r} is an offline smoother: its estimates before "
                         f"finish() are not estimates, so no policy can plan from them")
    view_info = read_only_info(info)
    pol = make_policy(policy, detached(limits), view_info, rng=policy_rng(rng))
    Q = np.diag(np.asarray(odometry_sigma, dtype=float) ** 2)
    lids = np.asarray(info.landmark_ids, dtype=np.int64)
    sightings = np.zeros(len(lids), dtype=np.int64)
    true_poses = np.empty((T + 1, 3))
    true_poses[0] = world.initial_pose
    pose_means = np.empty((T + 1, 3))
    pose_means[0] = m.pose_mean()
    controls = np.empty((T, 2))
    odo = np.empty((T, 3))
    offsets = np.zeros(T + 1, dtype=np.int64)
    ids_l: list[NDArray[np.int64]] = []
    z_l: list[NDArray[np.float64]] = []
    c_l: list[NDArray[np.float64]] = []
    times = np.arange(T + 1, dtype=np.float64) * float(dt)
    with warnings.catch_warnings():
        # the mapper's diagnostics: the harness's replay raises and records the same ones
        warnings.simplefilter("ignore")
        _loop(m, pol, limits, world, Q, sightings, true_poses, pose_means, controls, odo,
              offsets, (ids_l, z_l, c_l), times, view_info, rng_path, rng_z,
              min_range=min_range, sigma_range=sigma_range, sigma_bearing=sigma_bearing)
        m.finish()
        final = m.landmarks()
        stats = dict(m.stats() or {})
    meta = {k: v for k, v in world.meta.items()
            if k not in ("n_steps", "n_steps_run", "trajectory", "n_passes", "map_full_step",
                         "n_mapped_seen", "frac_steps_two_anchors_in_view",
                         "frac_steps_no_anchor_in_view", "scenario")}
    meta.update(scenario="closed_loop", policy=policy, mapper=mapper, mapper_seed=seed,
                n_steps_run=T, speed=float(speed), dt=float(dt),
                min_turn_radius=float(min_turn_radius))
    ds = Dataset(
        name=f"closed_loop({policy}, M={len(lids) - len(info.anchor_ids)}"
             f"+K={len(info.anchor_ids)}, L={side:g})",
        sensor=SensorKind.RANGE_BEARING, initial_pose=world.initial_pose.copy(),
        initial_cov=world.initial_cov.copy(), odometry=odo,
        odometry_cov=np.tile(Q, (T, 1, 1)), meas_offsets=offsets,
        meas_ids=np.concatenate(ids_l).astype(np.int64),
        meas_z=np.concatenate(z_l).reshape(-1, 2), meas_cov=np.concatenate(c_l).reshape(-1, 2, 2),
        landmark_ids=lids.copy(), anchor_ids=np.asarray(info.anchor_ids, dtype=np.int64),
        domain=info.domain, max_range=float(info.max_range), times=times,
        true_poses=true_poses, true_landmarks=np.asarray(world.true_landmarks).copy(),
        anchor_positions=np.asarray(info.anchor_positions, dtype=float).copy(), meta=meta)
    return ClosedLoopRun(dataset=ds, controls=controls, pose_means=pose_means, final=final,
                         stats=stats, mapper_seed=seed)


def closed_loop_dataset(rng: np.random.Generator, *, policy: str = "info",
                        mapper: str = "hybrid", n_steps: int = 300, side: float = 16.0,
                        cell_size: float = 0.5, n_landmarks: int = 33, n_anchors: int = 9,
                        boundary_margin: float = 0.1, max_range: float = 4.0,
                        min_range: float = 0.5, sigma_range: float = 0.1,
                        sigma_bearing: float = math.radians(1.0),
                        odometry_sigma: tuple[float, float, float] = (0.02, 0.01, 0.005),
                        speed: float = 0.5, dt: float = 1.0, min_turn_radius: float = 1.0,
                        mapper_seed: int | None = None) -> Dataset:
    """Dataset factory of a closed-loop run (``DatasetSpec.make("compare.run.closedloop:
    closed_loop_dataset", seed=s, policy=...)``): :func:`run_closed_loop`'s dataset.

    The mapper in the loop is ``mapper`` built by :func:`build_mapper` with seed
    ``mapper_seed``, default the dataset's own seed ``s``; a :class:`~compare.core.specs.RunSpec`
    with ``method=mapper``, no config overrides and ``seed=s`` replays it bit for bit.
    Parameters as for :func:`run_closed_loop`.
    """
    return run_closed_loop(rng, policy=policy, mapper=mapper, n_steps=n_steps, side=side,
                           cell_size=cell_size, n_landmarks=n_landmarks, n_anchors=n_anchors,
                           boundary_margin=boundary_margin, max_range=max_range,
                           min_range=min_range, sigma_range=sigma_range,
                           sigma_bearing=sigma_bearing, odometry_sigma=odometry_sigma,
                           speed=speed, dt=dt, min_turn_radius=min_turn_radius,
                           mapper_seed=mapper_seed).dataset
