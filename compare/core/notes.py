"""Explanations a report's figures need, computed from the runs (never written by hand).

Rendered by :mod:`compare.report.notes`:

- :func:`cell_floors`: the discretisation floor of cell-based methods (a point estimate
  that is a probability-weighted mean of cell centres sits, once converged, on a cell
  centre: a landmark uniformly placed in a ``w x h`` cell is at RMS distance
  ``sqrt((w^2 + h^2) / 12)`` from it, ``c / sqrt(6)`` for a square cell of side ``c``),
  next to the method's measured landmark error;
- :func:`by_construction`: a method whose solution the reference (the converged batch run)
  started from, whose small error against that reference is then by construction;
- :func:`run_warnings`: each method's warnings, runs whose landmark error is worse than
  dead reckoning's on the same data and seed, runs whose map estimated fewer landmarks
  than were in it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from compare.core import evaluate as E
from compare.core.record import STATUS_FAILED, STATUS_TIMEOUT, RunRecord

__all__ = ["CellFloor", "ByConstruction", "RunWarning", "cell_floor_rms", "run_cell",
           "truth_centre_rms", "size_floors",
           "ACCURACY_NAMES", "cell_floors", "by_construction", "run_warnings",
           "DEAD_RECKONING", "AT_FLOOR"]

#: The method whose landmark error a run's is compared with (:func:`run_warnings`).
DEAD_RECKONING = "dead_reckoning"
#: A measured error within this factor of the floor is "at the floor".
AT_FLOOR = 1.2

#: Where a run's cell size was read, best first.
SOURCE_CELLS = "the map grid of its cell distributions"
SOURCE_STAT = "its recorded map cell (`map_cell`, the smaller side)"
SOURCE_DOMAIN = "the dataset's domain grid (the method's map cell is not recorded)"


def cell_floor_rms(w: float, h: float) -> float:
    """RMS distance of a point uniformly placed in a ``w x h`` cell to the cell's centre:
    ``sqrt((w^2 + h^2) / 12)`` (``c / sqrt(6)``, about ``0.408 c``, for a square)."""
    return math.sqrt((w * w + h * h) / 12.0)


def truth_centre_rms(rec: RunRecord) -> float:
    """RMS distance of the run's true non-anchor landmarks to the centres of their cells of
    its map grid (the floor for these very landmarks); NaN without truth or cell grid."""
    ds, final = rec.dataset, rec.final
    cells = final.cells if final is not None else None
    if ds is None or cells is None or not ds.has_truth or ds.truth_ids is None or \
            ds.truth_xy is None:
        return math.nan
    xy = np.asarray(ds.truth_xy, dtype=float)[~np.isin(ds.truth_ids, ds.anchor_ids)]
    flat = cells.grid.cell_index(xy)
    xy = xy[flat >= 0]
    if not len(xy):
        return math.nan
    d = xy - cells.grid.centres(flat[flat >= 0])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def run_cell(rec: RunRecord) -> tuple[float, float, str] | None:
    """The map cell ``(w, h, where it was read)`` of a cell-based run, None for a method
    whose estimate is not a mean of cell centres (no cell distributions, no ``map_cell``)."""
    final = rec.final
    cells = final.cells if final is not None else None
    if cells is not None:
        w, h = cells.grid.cell_size
        return float(w), float(h), SOURCE_CELLS
    c = rec.stats.get("map_cell")
    if isinstance(c, int | float) and math.isfinite(c) and c > 0:
        return float(c), float(c), SOURCE_STAT
    if rec.spec.method in ("hybrid", "discrete_bayes") and rec.dataset is not None:
        w, h = rec.dataset.grid.cell_size
        return float(w), float(h), SOURCE_DOMAIN
    return None


#: How the notes name each landmark-error metric (:func:`compare.core.evaluate.accuracy_key`).
ACCURACY_NAMES = {"lm_rmse_aligned": "landmark RMSE of the aligned map",
                  "lm_rmse": "landmark RMSE",
                  "ref_lm_rmse": "landmark RMSE against the reference"}


def _acc_key(runs: Sequence[RunRecord]) -> tuple[str, str]:
    """The landmark-error metric of the runs' dataset (the verdict's) and its name."""
    key = E.accuracy_key(*E.truth_and_frame(runs))
    return key, ACCURACY_NAMES[key]


@dataclass(frozen=True)
class CellFloor:
    """The discretisation floor of one cell-based method on one dataset recipe.

    ``cell_w``, ``cell_h`` (m) and ``floor`` (m) are means over the ok runs; ``measured``
    the mean of ``key`` over them (NaN when not measured); ``ratio`` = measured / floor;
    ``truth_floor`` the RMS distance of the true landmarks to their cells' centres
    (:func:`truth_centre_rms`, NaN without truth); ``standing``: ``"below"``, ``"at"``
    (within a factor :data:`AT_FLOOR`) or ``"above"`` the floor, ``""`` unmeasured."""

    dataset: str
    method: str
    cell_w: float
    cell_h: float
    source: str
    floor: float
    key: str
    criterion: str
    measured: float
    truth_floor: float = math.nan

    @property
    def ratio(self) -> float:
        return self.measured / self.floor if self.floor > 0 else math.nan

    @property
    def standing(self) -> str:
        r = self.ratio
        if not math.isfinite(r):
            return ""
        return "below" if r < 1 / AT_FLOOR else "at" if r <= AT_FLOOR else "above"


def _mean(vals: Sequence[float]) -> float:
    a = np.asarray([v for v in vals if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if len(a) else math.nan


def cell_floors(records: Sequence[RunRecord]) -> dict[str, list[CellFloor]]:
    """The :class:`CellFloor` of every cell-based method, per non-scaling dataset recipe
    (:func:`compare.core.evaluate.dataset_group`)."""
    out: dict[str, list[CellFloor]] = {}
    for dkey, by_m in E.by_dataset_method(records).items():
        runs = [r for rs in by_m.values() for r in rs if r.ok]
        key, crit = _acc_key(runs)
        rows = []
        for m, rs in by_m.items():
            got = [(r, c) for r in rs if r.ok and (c := run_cell(r)) is not None]
            if not got:
                continue
            w = _mean([c[0] for _, c in got])
            h = _mean([c[1] for _, c in got])
            sources = [c[2] for _, c in got]
            source = max(set(sources), key=sources.count)
            rows.append(CellFloor(rs[0].spec.dataset.label(), m, w, h, source,
                                  cell_floor_rms(w, h), key, crit,
                                  _mean([r.metrics.get(key, math.nan) for r, _ in got]),
                                  _mean([truth_centre_rms(r) for r, _ in got])))
        if rows:
            out[dkey] = rows
    return out


def size_floors(records: Sequence[RunRecord], family: str
                ) -> dict[tuple[str, int], tuple[float, str]]:
    """The discretisation floor (m, mean over the ok runs) and where the cell was read, per
    (method, size) of a scaling family's cell-based runs."""
    got: dict[tuple[str, int], list[tuple[float, str]]] = defaultdict(list)
    for r in records:
        size = r.spec.dataset.size
        if not r.ok or r.spec.dataset.family != family or size is None:
            continue
        c = run_cell(r)
        if c is not None:
            got[(r.spec.display, int(size))].append((cell_floor_rms(c[0], c[1]), c[2]))
    out = {}
    for k, v in got.items():
        sources = [s for _, s in v]
        out[k] = (_mean([f for f, _ in v]), max(set(sources), key=sources.count))
    return out


@dataclass(frozen=True)
class ByConstruction:
    """A method the reference of a dataset started from: its small error against the
    reference (``ref_lm_rmse``, ``ref_ate_rmse_se2``, means over its ok runs) says how
    far the batch optimisation moved from it, not how good it is."""

    dataset_key: str
    dataset: str
    method: str
    reference: str
    with_truth: bool
    ref_lm_rmse: float
    ref_ate_rmse: float


def by_construction(records: Sequence[RunRecord],
                    refs: Mapping[tuple[str, int], E.Reference]) -> list[ByConstruction]:
    """The methods whose solution a usable reference was initialised from (the batch run's
    ``init``, e.g. ``isam2``), per dataset recipe; each method once per recipe."""
    out: dict[tuple[str, str], ByConstruction] = {}
    for (dkey, dseed), ref in sorted(refs.items()):
        rr = ref.record
        if rr is None:
            continue
        init = E.batch_init(rr)
        runs = [r for r in records if r.ok and E.dataset_group(r) == dkey
                and r.spec.dataset.seed == dseed and r.run_id != rr.run_id
                and (r.spec.method == init or r.spec.display == init)]
        if not runs:
            continue
        by_m: dict[str, list[RunRecord]] = defaultdict(list)
        for r in runs:
            by_m[r.spec.display].append(r)
        for m, rs in by_m.items():
            if (dkey, m) in out:
                continue
            out[(dkey, m)] = ByConstruction(
                dkey, rs[0].spec.dataset.label(), m, rr.spec.display, ref.with_truth,
                _mean([r.metrics.get("ref_lm_rmse", math.nan) for r in rs]),
                _mean([r.metrics.get("ref_ate_rmse_se2", math.nan) for r in rs]))
    return list(out.values())


@dataclass(frozen=True)
class RunWarning:
    """One warning of the report's Warnings section.

    ``kind``: ``"method"`` (a warning the method raised: ``text``; ``runs`` how many of
    its runs raised it), ``"worse_than_dead_reckoning"`` or ``"fewer_estimated"`` (one run:
    ``dataset``, ``seed`` and ``text`` say which and by how much)."""

    kind: str
    method: str
    text: str
    dataset: str = ""
    seed: int | None = None
    runs: int = 1
    partial: bool = False


def _group(r: RunRecord) -> tuple[str, int]:
    return r.spec.dataset.key(), r.spec.seed


def run_warnings(records: Sequence[RunRecord]) -> list[RunWarning]:
    """Every warning of the runs that produced estimates (ok and timed out): the methods'
    own (``diagnostics.warnings``, per method with the number of runs), each run whose
    landmark error is larger than the :data:`DEAD_RECKONING` run's on the same dataset and
    seed, each run whose final map has fewer landmarks than were in the map."""
    runs = [r for r in records if r.status not in (STATUS_FAILED,) and r.metrics]
    out: list[RunWarning] = []
    texts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for r in runs:
        for w in dict.fromkeys(r.diagnostics.warnings):
            texts[r.spec.display][w] += 1
    for m, ws in texts.items():
        out += [RunWarning("method", m, w, runs=n) for w, n in ws.items()]
    groups: dict[tuple[str, int], list[RunRecord]] = defaultdict(list)
    for r in runs:
        groups[_group(r)].append(r)
    for rs in groups.values():
        key, crit = _acc_key(rs)
        dr = [r for r in rs if r.spec.method == DEAD_RECKONING and r.ok]
        base = _mean([r.metrics.get(key, math.nan) for r in dr])
        if not math.isfinite(base):
            continue
        for r in rs:
            if r.spec.method == DEAD_RECKONING:
                continue
            v = r.metrics.get(key, math.nan)
            if math.isfinite(v) and v > base:
                out.append(RunWarning(
                    "worse_than_dead_reckoning", r.spec.display,
                    f"{crit} {v:.3g} m, larger than dead reckoning's {base:.3g} m "
                    f"({v / base:.3g}x)" if base > 0 else
                    f"{crit} {v:.3g} m, larger than dead reckoning's {base:.3g} m",
                    r.spec.dataset.label(), r.spec.seed,
                    partial=r.status == STATUS_TIMEOUT))
    for r in runs:
        n_map = r.metrics.get("n_in_map_final", math.nan)
        n_est = r.metrics.get("n_estimated", math.nan)
        if math.isfinite(n_map) and math.isfinite(n_est) and n_est < n_map:
            out.append(RunWarning(
                "fewer_estimated", r.spec.display,
                f"in map (end) {n_map:.0f} but estimated {n_est:.0f} "
                f"({n_map - n_est:.0f} missing)", r.spec.dataset.label(), r.spec.seed,
                partial=r.status == STATUS_TIMEOUT))
    return out
