"""Real datasets shipped inside the gtsam wheel, turned into :class:`hybrid.data.Dataset`.

* :func:`victoria_park` -- Victoria Park (Sydney), bearing-range sightings of trees, parsed
  with ``gtsam.load2D``; no ground truth.
* :func:`choose_anchors` -- a-priori anchors chosen from a reference map (e.g. the
  converged batch solution), spread out by farthest-point sampling at a minimum spacing;
  :func:`sighting_counts` gives the sighting counts it weighs.
* :func:`plaza` -- Plaza1 / Plaza2 (CMU), range-only measurements to 4 radio beacons, with
  dead-reckoning odometry, a ground-truth trajectory and surveyed beacon positions.
* :func:`load_named` -- one of those by name, or a dataset saved with
  :func:`compare.data.io.save_dataset`.
* :func:`describe` -- summary numbers of any dataset (used by ``splam dataset info``).

Every loader validates the file itself before handing it to a third-party parser, and
raises :class:`hybrid.errors.FileFormatError` naming the file and the line (text files) or the
array and row (``.mat`` files) of the first bad value.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from compare.data.io import load_dataset
from hybrid.data import Dataset, Grid, SensorKind
from hybrid.errors import DataError, FileFormatError
from hybrid.models import compose_chain, wrap_angle

__all__ = [
    "VICTORIA_FILE",
    "PLAZA_FILES",
    "DATASET_NAMES",
    "example_data_file",
    "victoria_park",
    "choose_anchors",
    "sighting_counts",
    "VICTORIA_DEFAULT_ANCHORS",
    "plaza",
    "load_named",
    "describe",
    "bounding_grid",
]

VICTORIA_FILE = "victoria_park.txt"
PLAZA_FILES = {1: "Plaza1_.mat", 2: "Plaza2_.mat"}
#: names accepted by :func:`load_named` (besides a path to a saved ``.npz``)
DATASET_NAMES = ("victoria", "plaza1", "plaza2")


def example_data_file(name: str) -> Path:
    """Path of a data file shipped in the gtsam wheel (``gtsam.findExampleDataFile``).

    Raises
    ------
    FileNotFoundError
        When gtsam does not ship a file of that name.
    """
    import gtsam

    try:
        return Path(gtsam.findExampleDataFile(name))
    except (RuntimeError, ValueError, IndexError) as exc:  # gtsam raises on a missing file
        raise FileNotFoundError(f"gtsam ships no data file named {name!r}: {exc}") from exc


# ============================================================================ helpers
def bounding_grid(points: ArrayLike, *, cell_size: float, padding: float) -> Grid:
    """Grid of square cells covering the bounding box of ``points`` plus ``padding``.

    The box is grown to a whole number of cells, centred on the padded box.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        Finite points (NaN rows are ignored).
    cell_size : float
        Cell side, world units (> 0).
    padding : float
        Margin added on every side before rounding up (>= 0).
    """
    if not (cell_size > 0 and math.isfinite(cell_size)):
        raise ValueError(f"cell_size must be positive and finite, got {cell_size}")
    if not (padding >= 0 and math.isfinite(padding)):
        raise ValueError(f"padding must be non-negative and finite, got {padding}")
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] == 0:
        raise DataError("cannot build a grid around no points")
    lo = p.min(axis=0) - padding
    hi = p.max(axis=0) + padding
    n = np.maximum(np.ceil((hi - lo) / cell_size), 1).astype(int)
    centre = 0.5 * (lo + hi)
    half = 0.5 * n * cell_size
    return Grid(float(centre[0] - half[0]), float(centre[1] - half[1]),
                float(centre[0] + half[0]), float(centre[1] + half[1]), int(n[0]), int(n[1]))


def _csr_offsets(step_of_meas: NDArray[np.int64], n_steps: int) -> NDArray[np.int64]:
    """CSR offsets (shape (T + 1,)) for measurements already sorted by step."""
    counts = np.bincount(step_of_meas, minlength=n_steps) if step_of_meas.size else \
        np.zeros(n_steps, dtype=np.int64)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


# ============================================================================ Victoria Park
#: number of whitespace-separated fields (tag included) of each line type gtsam.load2D reads
_GRAPH_FIELDS = {
    "ODOMETRY": 12, "EDGE2": 12, "EDGE_SE2": 12, "EDGE": 12,  # id1 id2 x y th + 6 noise values
    "LANDMARK": 8,  # pose lm x y + 3 covariance values (x-y sighting, converted by gtsam)
    "BR": 7,  # pose lm bearing range bearing_std range_std
    "VERTEX2": 5, "VERTEX_SE2": 5, "VERTEX": 5,  # id x y theta (initial values only)
}
_EDGE_TAGS = ("ODOMETRY", "EDGE2", "EDGE_SE2", "EDGE")
_SIGHTING_TAGS = ("LANDMARK", "BR")


@dataclass(frozen=True)
class _GraphScan:
    """What a line-by-line scan of a load2D text file found (lines are 1-based)."""

    edge_lines: NDArray[np.int64]  # (E,)
    edge_ids: NDArray[np.int64]  # (E, 2) from, to
    sight_lines: NDArray[np.int64]  # (S,)
    sight_ids: NDArray[np.int64]  # (S, 2) pose, landmark
    sight_values: NDArray[np.float64]  # (S, 2) raw numbers (x, y) or (bearing, range)
    sight_is_br: NDArray[np.bool_]  # (S,)


def _check_edge_noise(v: list[float], path: str, line: int) -> None:
    """The six noise values of an edge in a layout ``gtsam.load2D`` auto-detects.

    gtsam recognises a diagonal covariance written as the upper triangle
    ``(c11 0 0 c22 0 c33)`` or in the "graph" order ``(c11 0 c22 c33 0 0)``; anything else
    makes it throw. The diagonal must be positive (a negative variance would become a NaN
    standard deviation).
    """
    nz = [x != 0.0 for x in v]
    if nz == [True, False, False, True, False, True]:
        diag = (v[0], v[3], v[5])
    elif nz == [True, False, True, True, False, False]:
        diag = (v[0], v[2], v[3])
    else:
        raise FileFormatError(f"odometry noise {v} is not a diagonal covariance in a layout "
                              f"gtsam.load2D recognises ((c11 0 0 c22 0 c33) or "
                              f"(c11 0 c22 c33 0 0))", path=path, line=line)
    if min(diag) <= 0:
        raise FileFormatError(f"odometry variances must be positive, got {list(diag)}",
                              path=path, line=line)


def _scan_graph_file(path: Path) -> _GraphScan:
    """Validate a gtsam ``load2D`` text file line by line.

    Raises
    ------
    FileFormatError
        Naming the file and line of: an unknown tag, a wrong number of fields, a
        non-numeric or non-finite value, a negative id, an odometry noise that is not a
        positive diagonal covariance in a layout gtsam recognises, a negative range or a
        non-positive standard deviation in a ``BR`` line, a non-positive variance in a
        ``LANDMARK`` line, or a sighting whose pose id no edge or vertex defines.
    """
    p = str(path)
    edge_lines: list[int] = []
    edge_ids: list[tuple[int, int]] = []
    sight_lines: list[int] = []
    sight_ids: list[tuple[int, int]] = []
    sight_vals: list[tuple[float, float]] = []
    sight_br: list[bool] = []
    vertex_ids: set[int] = set()
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"not an ASCII text file ({exc})", path=p) from exc
    for lineno, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        tag = fields[0]
        want = _GRAPH_FIELDS.get(tag)
        if want is None:
            raise FileFormatError(f"unknown tag {tag!r} (expected one of "
                                  f"{', '.join(sorted(_GRAPH_FIELDS))})", path=p, line=lineno)
        if len(fields) != want:
            raise FileFormatError(f"{tag} line has {len(fields)} fields, expected {want} "
                                  f"(truncated or malformed)", path=p, line=lineno)
        n_ids = 1 if tag.startswith("VERTEX") else 2
        try:
            ids = [int(f) for f in fields[1:1 + n_ids]]
        except ValueError:
            raise FileFormatError(f"{tag} ids must be integers, got {fields[1:1 + n_ids]}",
                                  path=p, line=lineno) from None
        if min(ids) < 0:
            raise FileFormatError(f"{tag} ids must be non-negative, got {ids}", path=p,
                                  line=lineno)
        try:
            vals = [float(f) for f in fields[1 + n_ids:]]
        except ValueError:
            raise FileFormatError(f"{tag} line has a non-numeric value in "
                                  f"{fields[1 + n_ids:]}", path=p, line=lineno) from None
        if not all(math.isfinite(v) for v in vals):
            raise FileFormatError(f"{tag} line has a non-finite value in {vals}", path=p,
                                  line=lineno)
        if tag in _EDGE_TAGS:
            _check_edge_noise(vals[3:], p, lineno)
            edge_lines.append(lineno)
            edge_ids.append((ids[0], ids[1]))
        elif tag.startswith("VERTEX"):
            vertex_ids.add(ids[0])
        else:
            if tag == "BR":
                bearing, rng, b_std, r_std = vals
                if rng < 0:
                    raise FileFormatError(f"negative range {rng}", path=p, line=lineno)
                if not (b_std > 0 and r_std > 0):
                    raise FileFormatError(f"BR standard deviations must be positive, got "
                                          f"{b_std}, {r_std}", path=p, line=lineno)
                sight_vals.append((bearing, rng))
            else:
                lx, ly, v1, _v2, v3 = vals
                if not (v1 > 0 and v3 > 0):
                    raise FileFormatError(f"LANDMARK variances must be positive, got {v1}, "
                                          f"{v3}", path=p, line=lineno)
                sight_vals.append((lx, ly))
            sight_lines.append(lineno)
            sight_ids.append((ids[0], ids[1]))
            sight_br.append(tag == "BR")
    e_ids = np.array(edge_ids, dtype=np.int64).reshape(-1, 2)
    s_ids = np.array(sight_ids, dtype=np.int64).reshape(-1, 2)
    defined = np.union1d(e_ids.ravel(), np.fromiter(vertex_ids, dtype=np.int64))
    undefined = ~np.isin(s_ids[:, 0], defined)
    if undefined.any():
        i = int(np.argmax(undefined))
        raise FileFormatError(f"sighting of landmark {s_ids[i, 1]} from pose {s_ids[i, 0]}, "
                              f"which no ODOMETRY/EDGE/VERTEX line defines", path=p,
                              line=sight_lines[i])
    return _GraphScan(np.array(edge_lines, dtype=np.int64), e_ids,
                      np.array(sight_lines, dtype=np.int64), s_ids,
                      np.array(sight_vals, dtype=float).reshape(-1, 2),
                      np.array(sight_br, dtype=bool))


def _odometry_chain(scan: _GraphScan, path: str) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Order the edges into one chain.

    Returns
    -------
    pose_ids : ndarray of int64, shape (E + 1,)
        Pose ids in chain order.
    edge_order : ndarray of int64, shape (E,)
        Index (into the scan's edges) of the edge from ``pose_ids[t]`` to ``pose_ids[t+1]``.

    Raises
    ------
    FileFormatError
        When the edges do not form exactly one simple chain (a pose left or entered twice, a
        cycle, or a disconnected piece), naming the line of an offending edge.
    """
    src, dst = scan.edge_ids[:, 0], scan.edge_ids[:, 1]
    if src.size == 0:
        raise FileFormatError("no odometry lines", path=path)
    for arr, what in ((src, "leaves"), (dst, "enters")):
        uniq, first, counts = np.unique(arr, return_index=True, return_counts=True)
        if np.any(counts > 1):
            dup = uniq[counts > 1][0]
            second = np.flatnonzero(arr == dup)[1]
            raise FileFormatError(f"odometry is not a single chain: more than one edge "
                                  f"{what} pose {dup}", path=path,
                                  line=int(scan.edge_lines[second]))
    self_loop = src == dst
    if self_loop.any():
        i = int(np.argmax(self_loop))
        raise FileFormatError(f"odometry edge from pose {src[i]} to itself", path=path,
                              line=int(scan.edge_lines[i]))
    starts = np.setdiff1d(src, dst)
    if starts.size != 1:
        raise FileFormatError(f"odometry is not a single chain: {starts.size} poses start a "
                              f"chain ({starts[:5].tolist()}...)", path=path)
    next_edge = dict(zip(src.tolist(), range(src.size), strict=True))
    order = np.empty(src.size, dtype=np.int64)
    pose_ids = np.empty(src.size + 1, dtype=np.int64)
    pose = int(starts[0])
    pose_ids[0] = pose
    n = 0
    while pose in next_edge:
        e = next_edge.pop(pose)
        order[n] = e
        pose = int(dst[e])
        n += 1
        pose_ids[n] = pose
    if n != src.size:  # edges left over: a cycle disconnected from the chain
        left = min(next_edge.values())
        raise FileFormatError(f"odometry is not a single chain: {src.size - n} edges are not "
                              f"connected to the chain from pose {starts[0]}", path=path,
                              line=int(scan.edge_lines[left]))
    return pose_ids, order


def _load2d_factors(path: Path, scan: _GraphScan) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Read the file with ``gtsam.load2D`` and pull the factors' values out.

    Returns
    -------
    odo : ndarray, shape (E, 3)
        Each BetweenFactorPose2's measured Pose2 as ``(x, y, theta)``, in file order.
    odo_cov : ndarray, shape (E, 3, 3)
        Its noise-model covariance.
    z : ndarray, shape (S, 2)
        Each BearingRangeFactor2D's ``(range, bearing)`` (reordered from gtsam's
        bearing-first convention).
    z_cov : ndarray, shape (S, 2, 2)
        Its covariance in ``(range, bearing)`` order.
    """
    import gtsam

    p = str(path)
    try:
        graph, _initial = gtsam.load2D(p)
    except (RuntimeError, ValueError) as exc:
        raise FileFormatError(f"gtsam.load2D failed: {exc}", path=p) from exc
    n_e, n_s = scan.edge_ids.shape[0], scan.sight_ids.shape[0]
    odo = np.empty((n_e, 3))
    odo_cov = np.empty((n_e, 3, 3))
    odo_keys = np.empty((n_e, 2), dtype=np.int64)
    z = np.empty((n_s, 2))
    z_cov = np.empty((n_s, 2, 2))
    s_keys = np.empty((n_s, 2), dtype=np.int64)
    ie = js = 0
    for k in range(graph.size()):
        f = graph.at(k)
        if isinstance(f, gtsam.BetweenFactorPose2):
            if ie >= n_e:
                raise FileFormatError("gtsam.load2D produced more odometry factors than the "
                                      "file has odometry lines", path=p)
            m = f.measured()
            odo[ie] = (m.x(), m.y(), m.theta())
            odo_cov[ie] = f.noiseModel().covariance()  # type: ignore[attr-defined]  # gtsam stub: noiseModel() is Base
            ks = f.keys()
            odo_keys[ie] = (ks[0], ks[1])
            ie += 1
        elif isinstance(f, gtsam.BearingRangeFactor2D):
            if js >= n_s:
                raise FileFormatError("gtsam.load2D produced more bearing-range factors than "
                                      "the file has sighting lines", path=p)
            br = f.measured()
            z[js] = (br.range(), br.bearing().theta())
            # gtsam order: (bearing, range); gtsam stub: noiseModel() is Base
            c = f.noiseModel().covariance()  # type: ignore[attr-defined]
            z_cov[js] = c[::-1, ::-1]
            ks = f.keys()
            sym = gtsam.Symbol(ks[1])
            if chr(sym.chr()) != "l":
                raise FileFormatError(f"landmark key {sym.string()} is not an 'l' symbol",
                                      path=p)
            s_keys[js] = (ks[0], sym.index())
            js += 1
        else:
            raise FileFormatError(f"gtsam.load2D produced an unexpected factor "
                                  f"{type(f).__name__}", path=p)
    if ie != n_e or js != n_s:
        raise FileFormatError(f"gtsam.load2D read {ie} odometry and {js} sighting factors, "
                              f"the file has {n_e} and {n_s} lines", path=p)
    for keys, ids, lines, what in ((odo_keys, scan.edge_ids, scan.edge_lines, "odometry"),
                                   (s_keys, scan.sight_ids, scan.sight_lines, "sighting")):
        bad = np.any(keys != ids, axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise FileFormatError(f"gtsam.load2D's {what} factor {i} has keys "
                                  f"{keys[i].tolist()}, the file says {ids[i].tolist()}",
                                  path=p, line=int(lines[i]))
    return odo, odo_cov, z, z_cov


def _pick_anchors(ids: NDArray[np.int64], counts: NDArray[np.int64], xy: NDArray[np.float64],
                  n_anchors: int, min_separation: float) -> NDArray[np.int64]:
    """Greedy spread-out pick: most-sighted first, skipping any closer than ``min_separation``
    to one already picked (ties broken by the smaller id)."""
    order = np.lexsort((ids, -counts))
    chosen: list[int] = []
    for i in order:
        if len(chosen) == n_anchors:
            break
        if all(np.hypot(*(xy[i] - xy[j])) >= min_separation for j in chosen):
            chosen.append(int(i))
    if len(chosen) < n_anchors:
        raise DataError(f"only {len(chosen)} landmarks are at least {min_separation} apart; "
                        f"{n_anchors} anchors were asked for")
    return np.sort(ids[chosen])


#: Anchors the default :func:`victoria_park` picks: the four most-sighted trees at least
#: 60 m apart (greedy), checked by the tests.
VICTORIA_DEFAULT_ANCHORS = (249, 707, 1178, 5627)


def sighting_counts(dataset: Dataset) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Distinct landmark ids measured in a dataset and how often each was measured.

    Parameters
    ----------
    dataset : Dataset

    Returns
    -------
    ids : ndarray of int64, shape (n,)
        Sorted ids of the landmarks with at least one measurement.
    counts : ndarray of int64, shape (n,)
        Number of measurements (sightings) of each.
    """
    ids, counts = np.unique(np.asarray(dataset.meas_ids, dtype=np.int64), return_counts=True)
    return ids.astype(np.int64), counts.astype(np.int64)


def choose_anchors(landmark_ids: ArrayLike, positions: ArrayLike,
                   sightings: ArrayLike | None = None, *, n_anchors: int | None = None,
                   min_spacing: float = 0.0, min_sightings: int = 1
                   ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Choose a-priori anchors from a reference map, spread out by farthest-point sampling.

    Meant for real data without surveyed beacons (Victoria Park): the reference map is
    e.g. the converged batch solution, whose tree positions then serve as beacons "fixed
    a priori" (pass the result to ``victoria_park(anchor_ids=..., anchor_positions=...)``).

    Rule. Candidates are the landmarks with at least ``min_sightings`` sightings (and a
    finite position). The first anchor is the most-sighted candidate (ties: smaller id);
    each next one is the candidate farthest from every anchor chosen so far (ties: more
    sightings, then smaller id). The chosen set is therefore spread over the map, and the
    smallest distance between two anchors is at least ``min_spacing``:

    * ``n_anchors`` given: exactly that many; a ``ValueError`` if the farthest remaining
      candidate is closer than ``min_spacing`` to a chosen anchor before ``n_anchors``
      are chosen (it says how many fit).
    * ``n_anchors`` None (the spacing rule): as many as fit, i.e. sampling stops when the
      farthest remaining candidate is closer than ``min_spacing`` (which must then be
      positive).

    Farthest-point sampling is a 2-approximation of the largest achievable minimum
    spacing for that many anchors (Gonzalez 1985).

    Parameters
    ----------
    landmark_ids : array_like of int, shape (L,)
        Ids of the reference map's landmarks (distinct).
    positions : array_like, shape (L, 2)
        Their positions (m), rows aligned with ``landmark_ids``; NaN rows (no estimate)
        are never chosen.
    sightings : array_like of int, shape (L,), optional
        Sighting count of each landmark (e.g. from :func:`sighting_counts`, aligned with
        ``landmark_ids``); None counts every landmark once.
    n_anchors : int, optional
        Number K of anchors (>= 1); None chooses as many as ``min_spacing`` allows.
    min_spacing : float
        Smallest allowed distance between two anchors (m, >= 0).
    min_sightings : int
        Only landmarks sighted at least this often are candidates (>= 1).

    Returns
    -------
    ids : ndarray of int64, shape (K,)
        The chosen ids, sorted ascending.
    anchor_positions : ndarray, shape (K, 2)
        Their reference positions (m), rows aligned with ``ids``.

    Raises
    ------
    ValueError
        Inconsistent shapes, repeated ids, bad parameters, too few candidates, or fewer
        than ``n_anchors`` fitting at ``min_spacing``.
    """
    ids = np.asarray(landmark_ids)
    xy = np.asarray(positions, dtype=float)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"landmark_ids must be a 1-D integer array, got {ids.dtype} "
                         f"shape {ids.shape}")
    ids = ids.astype(np.int64)
    if xy.shape != (ids.size, 2):
        raise ValueError(f"positions must have shape ({ids.size}, 2) to match landmark_ids, "
                         f"got {xy.shape}")
    if np.unique(ids).size != ids.size:
        raise ValueError("landmark_ids must be distinct")
    if sightings is None:
        cnt = np.ones(ids.size, dtype=np.int64)
    else:
        cnt = np.asarray(sightings)
        if cnt.shape != ids.shape or not np.issubdtype(cnt.dtype, np.integer) or \
                (cnt < 0).any():
            raise ValueError(f"sightings must be non-negative integers of shape {ids.shape}, "
                             f"got {cnt.dtype} shape {cnt.shape}")
        cnt = cnt.astype(np.int64)
    if not (isinstance(min_spacing, int | float) and math.isfinite(min_spacing)
            and min_spacing >= 0):
        raise ValueError(f"min_spacing must be a non-negative finite distance in metres, "
                         f"got {min_spacing!r}")
    if isinstance(min_sightings, bool) or int(min_sightings) != min_sightings or \
            min_sightings < 1:
        raise ValueError(f"min_sightings must be a positive integer, got {min_sightings!r}")
    if n_anchors is None:
        if min_spacing <= 0:
            raise ValueError("without n_anchors the number of anchors comes from min_spacing, "
                             "which must then be positive")
    elif isinstance(n_anchors, bool) or int(n_anchors) != n_anchors or n_anchors < 1:
        raise ValueError(f"n_anchors must be a positive integer or None, got {n_anchors!r}")
    cand = np.flatnonzero((cnt >= min_sightings) & np.isfinite(xy).all(axis=1))
    want = cand.size if n_anchors is None else int(n_anchors)
    if cand.size < want:
        raise ValueError(f"{n_anchors} anchors were asked for but only {cand.size} landmarks "
                         f"have a position and at least {min_sightings} sightings")
    if cand.size == 0:
        raise ValueError("no landmark has a position and enough sightings to be an anchor")
    # order candidates so that argmax ties go to more sightings, then the smaller id
    cand = cand[np.lexsort((ids[cand], -cnt[cand]))]
    pts = xy[cand]
    chosen = [0]
    dmin = np.hypot(*(pts - pts[0]).T)
    while len(chosen) < want:  # loop over anchors (K is small), vectorised over candidates
        nxt = int(np.argmax(dmin))
        if dmin[nxt] < min_spacing or dmin[nxt] == 0.0:
            if n_anchors is None:
                break
            raise ValueError(f"only {len(chosen)} anchors fit at least {min_spacing:g} m "
                             f"apart among the {cand.size} candidates; {n_anchors} were "
                             f"asked for")
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.hypot(*(pts - pts[nxt]).T))
    sel = cand[np.array(chosen)]
    order = np.argsort(ids[sel])
    return ids[sel][order], xy[sel][order].copy()


def victoria_park(path: str | Path | None = None, *, n_anchors: int | None = None,
                  anchor_separation: float = 60.0, cell_size: float = 5.0,
                  padding: float = 20.0, anchor_ids: ArrayLike | None = None,
                  anchor_positions: ArrayLike | None = None,
                  domain: str = "rotation") -> Dataset:
    """Victoria Park as a range-bearing :class:`Dataset` in odometry-chain order.

    The text file (default: the one in the gtsam wheel) is first scanned line by line (see
    :func:`_scan_graph_file` for what is rejected), then parsed with ``gtsam.load2D``, whose
    factors supply the values: each ``BetweenFactorPose2``'s measured ``Pose2`` is the step's
    odometry ``(dx, dy, dphi)`` with its noise-model covariance, and each
    ``BearingRangeFactor2D`` is a sighting ``z = (range, bearing)`` with the noise-model
    covariance reordered from gtsam's (bearing, range) order. gtsam converts the file's
    ``LANDMARK pose lm x y ...`` sightings to ``bearing = atan2(y, x)``,
    ``range = hypot(x, y)``, with standard deviations ``sqrt(v1 / 10)`` rad and ``sqrt(v1)`` m
    (0.2 rad and 0.632 m in this file).

    Ids. Poses and landmarks share one numbering in the file, so the odometry chain skips the
    ids used by landmarks (e.g. ``ODOMETRY 4 6``). ``pose_ids`` keeps the pose ids in chain
    order, and landmark ids are the file's ids (gtsam keys ``symbol('l', id)``).

    Steps. The chain is followed from its only start pose; anything but one simple chain is
    an error. A sighting from pose ``p`` is attached to the step whose *end* pose is ``p``. A
    sighting from the chain's first pose (before any odometry) has no step to go into: such a
    file is rejected (:class:`FileFormatError` naming the line). The shipped file has none.

    Anchors. By default the ``n_anchors`` (4) most-sighted trees at least
    ``anchor_separation`` metres apart (greedy, in order of sighting count; located by the
    mean of their dead-reckoned projections; :data:`VICTORIA_DEFAULT_ANCHORS`), with
    ``anchor_positions`` None (estimated jointly). With ``anchor_ids`` the given trees are
    the anchors instead (e.g. from :func:`choose_anchors` on the converged batch solution),
    estimated jointly unless ``anchor_positions`` gives them a priori ("beacons"; then the
    dataset's ``anchor_positions`` holds them). The hybrid mapper needs K >= 3 spread-out
    anchors (design section 2.10).

    Domain. Square ``cell_size`` cells, padded by ``padding`` metres, over (``"rotation"``,
    the default) the square about the start that holds the dead-reckoned path and every
    sighting projected from it under any rotation about the start, i.e. of half-side their
    largest distance from the start: the odometry's drift is mostly a rotation (the
    estimated trajectory reaches y = 226 m where the dead-reckoned one stays below 100 m,
    outside its bounding box), or (``"box"``) their bounding box. A-priori anchor positions
    are always inside.

    Parameters
    ----------
    path : str or Path, optional
        A load2D text file; default ``gtsam.findExampleDataFile("victoria_park.txt")``.
    n_anchors : int, optional
        Number of anchors of the default pick (0 for none; None: 4, or with
        ``anchor_ids`` their number, which a given value must then equal).
    anchor_separation : float
        Minimum distance between anchors of the default pick, in metres.
    anchor_ids : array_like of int, shape (K,), optional
        Use these landmark ids as the anchors (distinct, each sighted in the file).
    anchor_positions : array_like, shape (K, 2), optional
        A-priori positions (m, in the dataset's frame: initial pose at the origin) of
        ``anchor_ids``, rows aligned with ``anchor_ids`` as given; requires ``anchor_ids``.
    cell_size, padding : float
        Grid cell side and margin in metres.
    domain : {"rotation", "box"}
        How the domain is sized (see Domain above).

    Returns
    -------
    Dataset
        ``SensorKind.RANGE_BEARING``; initial pose ``(0, 0, 0)`` with covariance
        ``diag(1e-4, 1e-4, 1e-6)`` (1 cm, 1 mrad); ``max_range`` the largest range in the
        data; no time stamps and no ground truth.

    Raises
    ------
    FileFormatError
        A malformed file, naming the file and line.
    FileNotFoundError
        When the file does not exist.
    """
    path = example_data_file(VICTORIA_FILE) if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Victoria Park file not found: {path}")
    if n_anchors is not None and (isinstance(n_anchors, bool) or int(n_anchors) != n_anchors
                                  or n_anchors < 0):
        raise ValueError(f"n_anchors must be a non-negative integer or None, got {n_anchors!r}")
    given_ids, given_xy = _given_anchors(anchor_ids, anchor_positions, n_anchors)
    if n_anchors is None:
        n_anchors = 4
    scan = _scan_graph_file(path)
    pose_ids, edge_order = _odometry_chain(scan, str(path))
    odo_all, odo_cov_all, z_all, zc_all = _load2d_factors(path, scan)
    odometry = odo_all[edge_order]
    odometry_cov = odo_cov_all[edge_order]
    n_steps = odometry.shape[0]

    # position of every pose id along the chain
    sorter = np.argsort(pose_ids)
    where = np.searchsorted(pose_ids, scan.sight_ids[:, 0], sorter=sorter)
    chain_pos = sorter[np.minimum(where, pose_ids.size - 1)]
    off_chain = pose_ids[chain_pos] != scan.sight_ids[:, 0]
    if off_chain.any():
        i = int(np.argmax(off_chain))
        raise FileFormatError(f"sighting from pose {scan.sight_ids[i, 0]}, which is not on the "
                              f"odometry chain", path=str(path), line=int(scan.sight_lines[i]))
    at_start = chain_pos == 0
    if at_start.any():
        i = int(np.argmax(at_start))
        raise FileFormatError(f"sighting of landmark {scan.sight_ids[i, 1]} from the first "
                              f"pose {pose_ids[0]}, before any odometry: a Dataset step carries "
                              f"measurements at its end pose only", path=str(path),
                              line=int(scan.sight_lines[i]))
    step_of = chain_pos - 1
    order = np.argsort(step_of, kind="stable")  # file order within a step
    meas_ids = scan.sight_ids[order, 1]
    meas_z = z_all[order]
    meas_z[:, 1] = wrap_angle(meas_z[:, 1])
    meas_cov = zc_all[order]
    meas_offsets = _csr_offsets(step_of[order], n_steps)
    landmark_ids, counts = np.unique(meas_ids, return_counts=True)

    initial_pose = np.zeros(3)
    dr = compose_chain(initial_pose, odometry)
    obs_pose = dr[step_of[order] + 1]
    proj = obs_pose[:, :2] + meas_z[:, :1] * np.stack(
        [np.cos(obs_pose[:, 2] + meas_z[:, 1]), np.sin(obs_pose[:, 2] + meas_z[:, 1])], axis=1)
    inv = np.searchsorted(landmark_ids, meas_ids)
    mean_xy = np.stack([np.bincount(inv, proj[:, k], len(landmark_ids)) for k in (0, 1)],
                       axis=1) / counts[:, None]
    if given_ids is not None:
        unseen = given_ids[~np.isin(given_ids, landmark_ids)]
        if unseen.size:
            raise ValueError(f"anchor_ids {unseen.tolist()} are not landmarks sighted in "
                             f"{path}")
        order_a = np.argsort(given_ids)
        anchors = given_ids[order_a]
        known_xy = None if given_xy is None else given_xy[order_a]
        rule = "given ids, positions given a priori" if given_xy is not None \
            else "given ids, estimated jointly"
    else:
        anchors = _pick_anchors(landmark_ids, counts, mean_xy, int(n_anchors),
                                anchor_separation) if n_anchors else np.zeros(0, dtype=np.int64)
        known_xy = None
        rule = "most-sighted, greedy spread"
    if domain not in ("rotation", "box"):
        raise ValueError(f"domain must be 'rotation' or 'box', got {domain!r}")
    pts = np.concatenate([dr[:, :2], proj])
    if domain == "rotation":
        r = float(np.hypot(*(pts - dr[0, :2]).T).max())
        pts = dr[0, :2] + np.array([[-r, -r], [r, r]])
    if known_xy is not None:
        pts = np.concatenate([pts, known_xy])
    grid = bounding_grid(pts, cell_size=cell_size, padding=padding)
    return Dataset(
        name="victoria", sensor=SensorKind.RANGE_BEARING,
        initial_pose=initial_pose, initial_cov=np.diag([1e-4, 1e-4, 1e-6]),
        odometry=odometry, odometry_cov=odometry_cov,
        meas_offsets=meas_offsets, meas_ids=meas_ids, meas_z=meas_z, meas_cov=meas_cov,
        landmark_ids=landmark_ids, anchor_ids=anchors, domain=grid,
        max_range=float(meas_z[:, 0].max()) if meas_z.size else float("inf"),
        times=None, true_poses=None, true_landmarks=None, anchor_positions=known_xy,
        pose_ids=pose_ids,
        meta={"source": str(path), "anchor_rule": rule,
              "anchors": "known a priori" if known_xy is not None else "joint (estimated)",
              "anchor_separation_m": float(anchor_separation), "cell_size_m": float(cell_size),
              "padding_m": float(padding), "domain_rule": domain,
              "first_pose_id": int(pose_ids[0])},
    )


def _given_anchors(anchor_ids: ArrayLike | None, anchor_positions: ArrayLike | None,
                   n_anchors: int | None
                   ) -> tuple[NDArray[np.int64] | None, NDArray[np.float64] | None]:
    """Validate the ``anchor_ids`` / ``anchor_positions`` options of :func:`victoria_park`."""
    if anchor_ids is None:
        if anchor_positions is not None:
            raise ValueError("anchor_positions needs anchor_ids (the ids they belong to)")
        return None, None
    ids = np.asarray(anchor_ids)
    if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
        raise ValueError(f"anchor_ids must be a 1-D sequence of integer ids, got {ids.dtype} "
                         f"shape {ids.shape}")
    ids = ids.astype(np.int64)
    if np.unique(ids).size != ids.size:
        raise ValueError(f"anchor_ids repeat: {ids.tolist()}")
    if n_anchors is not None and int(n_anchors) != ids.size:
        raise ValueError(f"n_anchors ({n_anchors}) does not match the {ids.size} anchor_ids "
                         f"given; leave n_anchors unset")
    if anchor_positions is None:
        return ids, None
    xy = np.asarray(anchor_positions, dtype=float)
    if xy.shape != (ids.size, 2) or not np.isfinite(xy).all():
        raise ValueError(f"anchor_positions must be finite with shape ({ids.size}, 2) to match "
                         f"anchor_ids, got shape {xy.shape}")
    return ids, xy


# ============================================================================ Plaza
_PLAZA_KEYS = {"DR": 3, "GT": 4, "TD": 4, "TL": 3}  # key -> minimum number of columns
#: dead-reckoning drift window (s) used to fit the odometry noise rates
PLAZA_DRIFT_WINDOW_S = 10.0
#: floors of the per-step odometry standard deviations (m, m, rad)
PLAZA_ODOMETRY_FLOOR = (1e-3, 1e-3, 1e-4)
#: a range whose time stamp is further than this from every pose time is rejected (s)
PLAZA_MAX_TIME_GAP_S = 1.0


def _mat_array(m: dict, key: str, path: str) -> NDArray[np.float64]:
    """A required 2-D float array of a ``.mat`` file, finite, with enough columns."""
    if key not in m:
        raise FileFormatError(f"missing array {key!r} (expected {', '.join(_PLAZA_KEYS)})",
                              path=path)
    a = np.asarray(m[key])
    if a.ndim != 2 or a.shape[1] < _PLAZA_KEYS[key] or a.shape[0] < 1 or \
            not np.issubdtype(a.dtype, np.number):
        raise FileFormatError(f"array {key!r} must be numeric with shape (n >= 1, "
                              f">= {_PLAZA_KEYS[key]}), got {a.dtype} {a.shape}", path=path)
    a = a.astype(float)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        r = int(np.argmax(bad))
        raise FileFormatError(f"{key} row {r + 1} has a non-finite value: {a[r].tolist()}",
                              path=path, line=r + 1)
    return a


def _check_sorted(t: NDArray[np.float64], key: str, path: str) -> None:
    back = np.diff(t) < 0
    if back.any():
        r = int(np.argmax(back)) + 1
        raise FileFormatError(f"{key} row {r + 1} is out of order: time {t[r]!r} after "
                              f"{t[r - 1]!r}", path=path, line=r + 1)


def _interp_poses(t: NDArray[np.float64], gt_t: NDArray[np.float64],
                  gt_pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """Ground-truth poses at times ``t``: linear in x, y and the unwrapped heading."""
    th = np.unwrap(gt_pose[:, 2])
    return np.stack([np.interp(t, gt_t, gt_pose[:, 0]), np.interp(t, gt_t, gt_pose[:, 1]),
                     wrap_angle(np.interp(t, gt_t, th))], axis=1)


def _heading_offset(gt: NDArray[np.float64], min_step: float = 0.05) -> float:
    """0 or pi: the offset that makes the GT heading point along the direction of motion.

    Uses the steps longer than ``min_step`` metres; the circular mean of
    ``atan2(dy, dx) - heading`` is rounded to the nearer of 0 and pi.
    """
    d = np.diff(gt[:, 1:3], axis=0)
    mv = np.hypot(d[:, 0], d[:, 1]) > min_step
    if not mv.any():
        return 0.0
    diff = np.arctan2(d[mv, 1], d[mv, 0]) - gt[:-1, 3][mv]
    mean = math.atan2(np.sin(diff).mean(), np.cos(diff).mean())
    return math.pi if abs(mean) > math.pi / 2 else 0.0


def _drift_rates(times: NDArray[np.float64], true_poses: NDArray[np.float64],
                 odometry: NDArray[np.float64], window: float) -> dict[str, float]:
    """Variance rates of dead-reckoning drift against ground truth.

    The run is cut into consecutive windows of ``window`` seconds; in each, the odometry is
    integrated from the window's true start pose and compared with the true end pose. With
    ``D`` the distance driven in a window, ``tau`` its duration and ``e`` the end error,
    ``q_xy = mean(|e_xy|^2) / (2 mean(D))`` (m^2 per metre driven, per axis) and
    ``q_th = mean(e_th^2) / mean(tau)`` (rad^2 per second): random walks whose variance
    grows linearly with distance (wheel odometry) and with time (gyro drift, which goes on
    while the vehicle stands still), matching the drift at that horizon.
    """
    dist = np.hypot(odometry[:, 0], odometry[:, 1])
    edges = np.searchsorted(times, np.arange(times[0], times[-1], window))
    edges = np.unique(np.append(edges, times.size - 1))
    e_xy, e_th, dd, tt = [], [], [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b - a < 2:
            continue
        end = compose_chain(true_poses[a], odometry[a:b])[-1]
        e_xy.append(np.sum((end[:2] - true_poses[b, :2]) ** 2))
        e_th.append(float(wrap_angle(end[2] - true_poses[b, 2])) ** 2)
        dd.append(dist[a:b].sum())
        tt.append(times[b] - times[a])
    if not dd:
        return {"q_xy": 0.0, "q_th": 0.0, "windows": 0, "rms_window_position_error_m": 0.0,
                "rms_window_heading_error_rad": 0.0}
    return {"q_xy": float(np.mean(e_xy)) / (2 * max(float(np.mean(dd)), 1e-9)),
            "q_th": float(np.mean(e_th)) / max(float(np.mean(tt)), 1e-9),
            "windows": len(dd),
            "rms_window_position_error_m": float(np.sqrt(np.mean(e_xy))),
            "rms_window_heading_error_rad": float(np.sqrt(np.mean(e_th)))}


def plaza(which: int, path: str | Path | None = None, *, calibrate_ranges: bool = False,
          anchors_known: bool = False, cell_size: float = 2.0, padding: float = 10.0) -> Dataset:
    """Plaza1 or Plaza2 (range-only to 4 radio beacons) as a :class:`Dataset`.

    Column meanings, established from the data (numbers: Plaza1 / Plaza2):

    * ``GT`` (n, 4): ``(time s, x m, y m, heading rad)``, the ground-truth trajectory.
    * ``DR`` (n - 1, 3): ``(time s, distance travelled m, heading increment rad)`` of the
      dead reckoning. ``DR[i, 0] == GT[i + 1, 0]`` exactly (max difference 0.0 s): row ``i``
      is the increment from GT pose ``i`` to pose ``i + 1``. Column 1 sums to 1861.3 /
      1354.0 m against 1859.0 / 1353.9 m of GT path length (median ratio to the GT step
      length 1.0001 / 1.00003, correlation 0.9989 / 0.999999); it is not a speed (times the
      time step it sums to 373 / 136 m). Column 2 equals the GT heading differences (Plaza1:
      to machine precision, i.e. DR heading is the GT heading; Plaza2: per-step difference std
      3.1e-4 rad, drifting 0.32 rad rms per minute).
    * ``DRp`` (n, 4): ``(time, x, y, heading)`` of a dead-reckoned path, not used. In Plaza2
      it is DR integrated with the midpoint rule ``x += d cos(theta + dtheta / 2)``
      (reproduced to 5 cm; heading-before or heading-after rules miss by 0.4-0.5 m), which
      fixes the odometry convention below. In Plaza1 its heading column equals GT's but its
      positions follow another, drifting heading (motion direction minus heading goes from
      -0.017 to -0.58 rad), so it is not an integration of DR.
    * ``TD`` (k, 4): ``(time s, 2, beacon id, range m)``. Column 1 is the constant 2 in every
      row of both files (ignored); column 2 takes exactly the values of ``TL``'s ids
      {0, 1, 5, 6}; column 3 is the range (5.2-75.0 / 4.2-88.7 m). Plaza1's TD has two
      places where time jumps back (rows 1989 and 2867, by 64 s and 50 s); both overlapping
      segments agree with GT at their own time stamps (range residual std 0.54 vs 0.53 m),
      so TD rows are sorted by time (stable) rather than rejected. Where they overlap, a
      step can hold two ranges to the same beacon (33 times in Plaza1, never in Plaza2).
    * ``TL`` (4, 3): ``(beacon id, x m, y m)``, surveyed beacon positions.

    Ranges against GT-to-TL distances: the measured range is 1.070 times the true distance
    (least-squares fit through the origin; 1.068-1.071 for every beacon of both files; a
    fitted intercept is < 0.11 m; a constant antenna-height model fits far worse). Raw ranges
    therefore have a median residual of +2.8 m and rms 3.0 / 3.3 m; after dividing by the
    fitted scale the residual std is 0.54 / 0.56 m (median absolute 0.36 / 0.38 m).

    Heading convention: Plaza2's GT heading points opposite to the direction of motion (median
    |motion direction - heading| 3.12 rad) and its DRp starts at GT heading + pi; the true
    heading is shifted by pi when the circular mean of (motion direction - GT heading) is
    nearer pi than 0 (Plaza2: pi, Plaza1: 0), recorded in ``meta["gt_heading_offset"]``.

    Construction
    ------------
    * Poses at ``times = (GT[0, 0], DR[:, 0])``; the GT clock and the DR clock coincide (no
      offset); true poses are GT interpolated at those times (which returns GT's rows here).
      Out-of-order DR or GT times are an error naming the row.
    * Odometry ``(d cos(dth/2), d sin(dth/2), dth)`` (midpoint rule, see DRp). Its covariance
      per step is ``diag(q_xy d + f_xy^2, q_xy d + f_xy^2, q_th dt + f_th^2)`` with ``d`` the
      distance and ``dt`` the duration of the step: rates fitted to the drift of DR against GT
      over consecutive 10 s windows (:data:`PLAZA_DRIFT_WINDOW_S`, see :func:`_drift_rates`),
      floors ``f`` from :data:`PLAZA_ODOMETRY_FLOOR`. Fitted: ``q_xy`` = 4.5e-3 / 9.6e-3
      m^2/m; ``q_th`` = 0 (DR heading is GT's, so only the 1e-4 rad floor) / 3.1e-4
      rad^2/s. Heading variance grows with time, not distance, because Plaza2's heading
      drifts while the vehicle stands still (0.14 rad in its first 20 s). Over 10 s windows
      this gives a mean position NEES of 2.5 / 0.8 (2 expected) and a heading NEES of 1.0
      (Plaza2). Per-step residuals would underestimate the drift badly: it is systematic.
    * Each range is attached to the pose with the nearest time stamp (gap at most 0.11 /
      0.15 s); a range nearest to pose 0 (before any odometry; Plaza2 has one) goes to pose
      1; a gap over :data:`PLAZA_MAX_TIME_GAP_S` is an error naming the TD row.
    * Range noise: ``sigma`` is the rms of the range minus the true distance from the
      attached pose's GT position (so it includes the time-attachment error); with
      ``calibrate_ranges`` the ranges are first divided by the fitted scale (an oracle
      calibration that uses GT, recorded in ``meta["range_scale"]``). Chosen: sigma = 3.02 /
      3.33 m raw, 0.51 / 0.53 m calibrated (``meta["range_sigma_m"]``).
    * Landmarks: the 4 beacons, with ``TL`` as ``true_landmarks``. All 4 are anchors;
      ``anchor_positions`` is None (estimated jointly) unless ``anchors_known``, then ``TL``.
    * Initial pose: the GT start pose, covariance ``diag(1e-4, 1e-4, 1e-6)``, so estimates
      live in the GT frame. Domain: ``cell_size`` cells over the bounding box of the GT path
      and the beacons, padded by ``padding`` metres.

    Parameters
    ----------
    which : int
        1 or 2.
    path : str or Path, optional
        A ``.mat`` file with the arrays above; default the one in the gtsam wheel.
    calibrate_ranges : bool
        Divide ranges by their least-squares scale against GT-to-TL distances.
    anchors_known : bool
        Hand the beacon positions to the mappers.
    cell_size, padding : float
        Grid cell side and margin, metres.

    Raises
    ------
    FileFormatError
        Missing array, wrong shape, non-finite value, negative range, unknown beacon id,
        out-of-order time stamp or a range far from every pose time (naming array and row).
    FileNotFoundError
        When the file does not exist.
    """
    import scipy.io

    if which not in PLAZA_FILES:
        raise ValueError(f"plaza dataset must be 1 or 2, got {which!r}")
    path = example_data_file(PLAZA_FILES[which]) if path is None else Path(path)
    p = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"Plaza file not found: {path}")
    try:
        m = scipy.io.loadmat(p)
    except (ValueError, TypeError, OSError, NotImplementedError) as exc:
        raise FileFormatError(f"not a readable .mat file ({exc})", path=p) from exc
    dr, gt, td, tl = (_mat_array(m, k, p) for k in ("DR", "GT", "TD", "TL"))
    for arr, key in ((dr, "DR"), (gt, "GT")):
        _check_sorted(arr[:, 0], key, p)
    neg = td[:, 3] < 0
    if neg.any():
        r = int(np.argmax(neg))
        raise FileFormatError(f"TD row {r + 1}: negative range {td[r, 3]}", path=p, line=r + 1)
    beacon_ids = tl[:, 0].astype(np.int64)
    if np.any(beacon_ids != tl[:, 0]) or np.unique(beacon_ids).size != beacon_ids.size:
        raise FileFormatError(f"TL ids must be distinct integers, got {tl[:, 0].tolist()}",
                              path=p)
    unknown = ~np.isin(td[:, 2], tl[:, 0])
    if unknown.any():
        r = int(np.argmax(unknown))
        raise FileFormatError(f"TD row {r + 1}: beacon id {td[r, 2]:g} is not in TL "
                              f"{beacon_ids.tolist()}", path=p, line=r + 1)
    if not (gt[0, 0] <= dr[0, 0] and gt[-1, 0] >= dr[-1, 0]):
        raise FileFormatError(f"GT time span [{gt[0, 0]}, {gt[-1, 0]}] does not cover the DR "
                              f"time span [{dr[0, 0]}, {dr[-1, 0]}]", path=p)

    # poses and ground truth
    times = np.concatenate([[gt[0, 0]], dr[:, 0]])
    if np.any(np.diff(times) < 0):
        raise FileFormatError(f"DR row 1 time {dr[0, 0]} precedes GT's first time {gt[0, 0]}",
                              path=p, line=1)
    offset = _heading_offset(gt[:, :4])
    gt_pose = np.column_stack([gt[:, 1], gt[:, 2], wrap_angle(gt[:, 3] + offset)])
    true_poses = _interp_poses(times, gt[:, 0], gt_pose)
    _, nearest_gt = _nearest(gt[:, 0], times)
    gt_clock_offset = float(np.abs(gt[nearest_gt, 0] - times).max())

    # odometry: midpoint rule, noise from drift against ground truth
    d, dth = dr[:, 1], dr[:, 2]
    odometry = np.column_stack([d * np.cos(dth / 2), d * np.sin(dth / 2), dth])
    rates = _drift_rates(times, true_poses, odometry, PLAZA_DRIFT_WINDOW_S)
    f_xy, _, f_th = PLAZA_ODOMETRY_FLOOR
    ad = np.abs(d)
    dt = np.diff(times)
    var = np.column_stack([rates["q_xy"] * ad + f_xy ** 2, rates["q_xy"] * ad + f_xy ** 2,
                           rates["q_th"] * dt + f_th ** 2])
    odometry_cov = np.zeros((d.size, 3, 3))
    odometry_cov[:, [0, 1, 2], [0, 1, 2]] = var

    # ranges: sort by time, attach to the nearest pose
    order = np.argsort(td[:, 0], kind="stable")
    n_back = int(np.sum(np.diff(td[:, 0]) < 0))
    tds = td[order]
    gap, pose_idx = _nearest(times, tds[:, 0])
    far = gap > PLAZA_MAX_TIME_GAP_S
    if far.any():
        r = int(order[np.argmax(far)])
        raise FileFormatError(f"TD row {r + 1}: time {td[r, 0]} is {gap[np.argmax(far)]:.3g} s "
                              f"from the nearest pose time", path=p, line=r + 1)
    moved = int(np.sum(pose_idx == 0))
    pose_idx = np.maximum(pose_idx, 1)
    step_of = pose_idx - 1  # already non-decreasing: times and tds sorted
    meas_ids = tds[:, 2].astype(np.int64)
    ranges = tds[:, 3].copy()
    pos = {int(b): tl[i, 1:3] for i, b in enumerate(beacon_ids)}
    beacon_xy = np.array([pos[int(b)] for b in meas_ids]).reshape(-1, 2)
    true_range = np.hypot(*(beacon_xy - true_poses[pose_idx, :2]).T)
    true_range_own = np.hypot(*(beacon_xy - _interp_poses(tds[:, 0], gt[:, 0],
                                                          gt_pose)[:, :2]).T)
    scale = float(np.sum(ranges * true_range_own) / np.sum(true_range_own ** 2))
    if calibrate_ranges:
        ranges = ranges / scale
    resid = ranges - true_range
    sigma_r = float(np.sqrt(np.mean(resid ** 2)))
    meas_z = ranges[:, None]
    meas_cov = np.full((ranges.size, 1, 1), sigma_r ** 2)

    lsort = np.argsort(beacon_ids)
    landmark_ids = beacon_ids[lsort]
    true_landmarks = tl[lsort, 1:3]
    domain = bounding_grid(np.concatenate([gt[:, 1:3], true_landmarks]), cell_size=cell_size,
                           padding=padding)
    meta: dict[str, Any] = {
        "source": p, "which": int(which), "gt_heading_offset": offset,
        "gt_clock_offset_s": gt_clock_offset,
        "td_rows_out_of_order": n_back, "ranges_moved_from_pose0": moved,
        "same_beacon_repeats_in_step": int(meas_ids.size - np.unique(
            np.column_stack([step_of, meas_ids]), axis=0).shape[0]),
        "max_range_time_gap_s": float(gap.max()) if gap.size else 0.0,
        "range_scale": scale, "ranges_calibrated": bool(calibrate_ranges),
        "range_sigma_m": sigma_r,
        "range_median_abs_residual_m": float(np.median(np.abs(resid))),
        "odometry_q_xy_m2_per_m": rates["q_xy"], "odometry_q_th_rad2_per_s": rates["q_th"],
        "odometry_floor_xy_m": f_xy, "odometry_floor_th_rad": f_th,
        "drift_window_s": PLAZA_DRIFT_WINDOW_S,
        "drift_rms_position_error_m": rates["rms_window_position_error_m"],
        "drift_rms_heading_error_rad": rates["rms_window_heading_error_rad"],
        "cell_size_m": float(cell_size), "padding_m": float(padding),
    }
    return Dataset(
        name=f"plaza{which}", sensor=SensorKind.RANGE_ONLY,
        initial_pose=true_poses[0].copy(), initial_cov=np.diag([1e-4, 1e-4, 1e-6]),
        odometry=odometry, odometry_cov=odometry_cov,
        meas_offsets=_csr_offsets(step_of, odometry.shape[0]), meas_ids=meas_ids,
        meas_z=meas_z, meas_cov=meas_cov, landmark_ids=landmark_ids,
        anchor_ids=landmark_ids.copy(), domain=domain,
        max_range=float(ranges.max()) if ranges.size else float("inf"),
        times=times, true_poses=true_poses, true_landmarks=true_landmarks,
        anchor_positions=true_landmarks.copy() if anchors_known else None,
        pose_ids=np.arange(times.size, dtype=np.int64), meta=meta,
    )


def _nearest(grid_t: NDArray[np.float64], t: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Index of the nearest entry of the sorted ``grid_t`` for each ``t`` (ties: earlier),
    and the absolute time gap."""
    j = np.clip(np.searchsorted(grid_t, t), 1, max(grid_t.size - 1, 1))
    if grid_t.size == 1:
        return np.abs(t - grid_t[0]), np.zeros(t.shape, dtype=np.int64)
    before = t - grid_t[j - 1] <= grid_t[j] - t
    idx = np.where(before, j - 1, j).astype(np.int64)
    return np.abs(t - grid_t[idx]), idx


# ============================================================================ by name, summary
def load_named(name: str | os.PathLike) -> Dataset:
    """``"victoria"``, ``"plaza1"``, ``"plaza2"`` (with default options) or a saved ``.npz``.

    Raises
    ------
    ValueError
        An unknown name that is not an existing file.
    FileNotFoundError
        A name that looks like a path (has a suffix or a separator) but does not exist.
    """
    key = str(name)
    low = key.lower()
    if low == "victoria":
        return victoria_park()
    if low in ("plaza1", "plaza2"):
        return plaza(int(low[-1]))
    path = Path(key)
    if path.is_file():
        return load_dataset(path)
    if path.suffix or os.sep in key or (os.altsep and os.altsep in key):
        raise FileNotFoundError(f"dataset file not found: {key}")
    raise ValueError(f"unknown dataset {key!r}: expected one of {', '.join(DATASET_NAMES)} or "
                     f"a path to a saved .npz file")


def describe(dataset: Dataset) -> dict[str, Any]:
    """Summary numbers of a dataset.

    Returns
    -------
    dict
        ``name``, ``sensor``, ``poses``, ``steps``, ``landmarks`` (ids declared),
        ``landmarks_measured`` (distinct ids in the measurements), ``sightings`` (total),
        ``sightings_per_step_mean``, ``sightings_per_step_max``, ``duration_s`` (last minus
        first time stamp; NaN without time stamps), ``ground_truth`` (bool), ``anchors``
        (count), ``anchor_ids`` (list), ``anchors_known`` (bool), ``domain`` (str) and
        ``max_range``.
    """
    per_step = np.diff(dataset.meas_offsets)
    times = dataset.times
    return {
        "name": dataset.name,
        "sensor": SensorKind(dataset.sensor).value,
        "poses": dataset.n_steps + 1,
        "steps": dataset.n_steps,
        "landmarks": int(len(dataset.landmark_ids)),
        "landmarks_measured": int(np.unique(dataset.meas_ids).size),
        "sightings": dataset.n_measurements,
        "sightings_per_step_mean": float(per_step.mean()) if per_step.size else 0.0,
        "sightings_per_step_max": int(per_step.max()) if per_step.size else 0,
        "duration_s": float(times[-1] - times[0]) if times is not None and times.size
        else float("nan"),
        "ground_truth": bool(dataset.has_ground_truth),
        "anchors": int(len(dataset.anchor_ids)),
        "anchor_ids": [int(a) for a in dataset.anchor_ids],
        "anchors_known": dataset.anchor_positions is not None,
        "domain": (f"[{dataset.domain.x_min:g}, {dataset.domain.x_max:g}] x "
                   f"[{dataset.domain.y_min:g}, {dataset.domain.y_max:g}], "
                   f"{dataset.domain.nx} x {dataset.domain.ny} cells"),
        "max_range": float(dataset.max_range),
    }
