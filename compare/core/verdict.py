"""The verdict of a sweep: who wins, by how much, at what cost, and how sure.

Computed from the runs, never written by hand, and rendered by
:mod:`compare.report.verdict`. Per dataset (:func:`dataset_verdicts`): each criterion
(landmark error, aligned where the anchors are estimated jointly or against the reference
on data without ground truth; pose error; per-step time; memory) ranks the methods by
their mean over seeds, with each method's ratio to the best and to the hybrid, the
spread over seeds and whether its difference from the best exceeds that spread. Per
scaling family (:func:`scaling_verdicts`): each method's log-log slope of per-step time
against M with its 95 % confidence interval and the number of sizes behind it (no
interval and no R^2 from fewer than 3 sizes), the size at which it stops fitting the
budget, and the sizes between which one method's per-step time overtakes another's.
Each verdict ends with plain sentences generated from those numbers.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from compare.core import evaluate as E
from compare.core.record import STATUS_SKIPPED, STATUS_TIMEOUT, RunRecord

__all__ = ["Standing", "Ranking", "DatasetVerdict", "SlopeFit", "Crossover",
           "ScalingVerdict", "rank", "slope_fit", "crossovers", "dataset_verdicts",
           "scaling_verdicts", "hybrid_of", "identical_data", "SEPARATION"]

#: A difference from the best counts as larger than the spread when it exceeds this many
#: standard errors of the difference (two-sample, Welch's combination of the spreads).
SEPARATION = 2.0


@dataclass(frozen=True)
class Standing:
    """One method on one criterion.

    Attributes
    ----------
    method : str
    mean, std : float
        Over the seeds (std NaN from one seed).
    n : int
        Seeds with a finite value.
    rank : int
        1 = best.
    ratio_to_best, ratio_to_hybrid : float
        ``mean / best mean`` and ``mean / hybrid mean`` (NaN without a hybrid).
    separated : bool or None
        Whether the difference from the best exceeds :data:`SEPARATION` standard errors;
        None when either has a single seed (the spread is unknown) or for the best itself.
    """

    method: str
    mean: float
    std: float
    n: int
    rank: int
    ratio_to_best: float
    ratio_to_hybrid: float
    separated: bool | None


@dataclass(frozen=True)
class Ranking:
    """The methods ranked on one criterion (lower is better), best first."""

    criterion: str
    key: str
    unit: str
    standings: tuple[Standing, ...]

    @property
    def best(self) -> Standing:
        return self.standings[0]

    def of(self, method: str) -> Standing | None:
        return next((s for s in self.standings if s.method == method), None)


@dataclass(frozen=True)
class DatasetVerdict:
    """Rankings on one dataset and the sentences they give."""

    dataset: str
    hybrid: str | None
    rankings: tuple[Ranking, ...]
    identical_data: bool
    n_seeds: int
    sentences: tuple[str, ...]


@dataclass(frozen=True)
class SlopeFit:
    """Log-log least-squares slope of per-step time against M.

    ``lo``/``hi`` (95 % confidence interval, Student t on the regression's standard error)
    and ``r2`` are NaN from fewer than 3 distinct sizes."""

    method: str
    slope: float
    lo: float
    hi: float
    r2: float
    n_sizes: int
    sizes: tuple[int, ...]


@dataclass(frozen=True)
class Crossover:
    """``faster`` overtakes ``slower`` between sizes ``below`` and ``above`` (per-step
    time, mean over seeds); ``at`` is the log-log interpolated size."""

    faster: str
    slower: str
    below: int
    above: int
    at: float


@dataclass(frozen=True)
class ScalingVerdict:
    """Slopes, budget stops and crossovers of one scaling family."""

    family: str
    fits: tuple[SlopeFit, ...]
    budget_stops: Mapping[str, int]
    crossovers: tuple[Crossover, ...]
    sentences: tuple[str, ...]


def hybrid_of(methods: Sequence[str]) -> str | None:
    """The method the ratios refer to: ``hybrid``, else ``hybrid_online``, else the first
    whose name starts with ``hybrid``; None without one."""
    for name in ("hybrid", "hybrid_online"):
        if name in methods:
            return name
    return next((m for m in methods if m.startswith("hybrid")), None)


def rank(values: Mapping[str, Sequence[float]], *, criterion: str, key: str, unit: str,
         hybrid: str | None = None) -> Ranking | None:
    """Rank methods by the mean of their per-seed ``values`` (lower is better).

    Methods without a finite value are left out; None when none is left.
    """
    rows = []
    for m, vals in values.items():
        a = np.asarray([v for v in vals if v is not None], dtype=float)
        a = a[np.isfinite(a)]
        if len(a):
            rows.append((m, float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else math.nan,
                         len(a)))
    if not rows:
        return None
    rows.sort(key=lambda r: r[1])
    _, b_mean, b_std, b_n = rows[0]
    h_mean = next((r[1] for r in rows if r[0] == hybrid), math.nan)
    out = []
    for i, (m, mean, std, n) in enumerate(rows):
        if i == 0 or n < 2 or b_n < 2:
            sep = None
        else:
            se = math.sqrt(std ** 2 / n + b_std ** 2 / b_n)
            sep = bool(mean - b_mean > SEPARATION * se)
        out.append(Standing(m, mean, std, n, i + 1, _ratio(mean, b_mean),
                            _ratio(mean, h_mean), sep))
    return Ranking(criterion, key, unit, tuple(out))


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(b) else math.nan


def slope_fit(method: str, sizes: Sequence[float], y: Sequence[float]) -> SlopeFit:
    """The log-log slope of ``y`` against ``sizes`` (one point per run), with its 95 %
    confidence interval from 3 distinct sizes on."""
    x = np.asarray(sizes, dtype=float)
    v = np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(v) & (x > 0) & (v > 0)
    x, v = x[ok], v[ok]
    distinct = tuple(sorted({int(s) for s in x}))
    nan = math.nan
    if len(distinct) < 2:
        return SlopeFit(method, nan, nan, nan, nan, len(distinct), distinct)
    res = stats.linregress(np.log(x), np.log(v))
    if len(distinct) < 3 or len(x) < 3:
        return SlopeFit(method, float(res.slope), nan, nan, nan, len(distinct), distinct)
    half = float(stats.t.ppf(0.975, len(x) - 2)) * float(res.stderr)
    return SlopeFit(method, float(res.slope), float(res.slope) - half,
                    float(res.slope) + half, float(res.rvalue) ** 2, len(distinct), distinct)


def crossovers(curves: Mapping[str, Mapping[int, float]]) -> list[Crossover]:
    """Where one method's per-step time overtakes another's: consecutive common sizes
    between which the sign of the difference changes (``curves``: method -> size -> time)."""
    out = []
    names = sorted(curves)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = sorted(set(curves[a]) & set(curves[b]))
            pts = [(s, curves[a][s], curves[b][s]) for s in common
                   if curves[a][s] > 0 and curves[b][s] > 0]
            for (s0, a0, b0), (s1, a1, b1) in zip(pts, pts[1:], strict=False):
                d0, d1 = math.log(a0 / b0), math.log(a1 / b1)
                if d0 == 0 or d1 == 0 or (d0 < 0) == (d1 < 0):
                    continue
                t = d0 / (d0 - d1)
                at = math.exp(math.log(s0) + t * (math.log(s1) - math.log(s0)))
                faster = a if d1 < 0 else b  # the one cheaper at the larger size
                out.append(Crossover(faster, b if faster == a else a, s0, s1, at))
    return out


def identical_data(runs: Sequence[RunRecord]) -> bool:
    """Whether every seed's run saw the same data (a saved file or a real dataset replayed):
    the spread over seeds is then only the methods' own randomness."""
    keys = set()
    for r in runs:
        ds = r.dataset
        if ds is None:
            return False
        poses = ds.true_poses
        keys.add((ds.name, ds.n_steps, ds.n_measurements,
                  None if poses is None else hash(np.asarray(poses).tobytes())))
    seeds = {r.spec.seed for r in runs}
    return len(seeds) > 1 and len(keys) == 1


#: The verdict's name of each landmark-error metric (:func:`compare.core.evaluate.accuracy_key`).
_ACCURACY_NAMES = {"lm_rmse_aligned": "landmark error, aligned map",
                   "lm_rmse": "landmark error", "ref_lm_rmse": "landmark error vs reference"}


def _criteria(has_truth: bool, joint: bool, clock: str) -> list[tuple[str, str, str]]:
    key = E.accuracy_key(has_truth, joint)
    acc = (key, _ACCURACY_NAMES[key], "m")
    pose = (("ate_rmse_se2", "pose error, SE(2)-aligned", "m") if joint else
            ("ate_rmse", "pose error", "m") if has_truth else
            ("ref_ate_rmse_se2", "pose error vs reference", "m"))
    return [acc, pose, (E.time_key("step_median_full_us", clock), "per-step time", "us"),
            ("peak_rss_mb", "peak memory", "MB")]


def dataset_verdicts(records: Sequence[RunRecord], clock: str = "cpu"
                     ) -> list[DatasetVerdict]:
    """One :class:`DatasetVerdict` per non-scaling dataset recipe in ``records``."""
    out = []
    refs = E.choose_references(records)
    for dkey, by_m in E.by_dataset_method(records).items():
        ok = {m: [r for r in rs if r.ok] for m, rs in by_m.items()}
        ok = {m: rs for m, rs in ok.items() if rs}
        if not ok:
            continue
        runs = [r for rs in ok.values() for r in rs]
        has_truth, joint = E.truth_and_frame(runs)
        hyb = hybrid_of(list(ok))
        rankings = []
        for key, name, unit in _criteria(has_truth, joint, clock):
            vals = {m: [r.metrics.get(key, math.nan) for r in rs] for m, rs in ok.items()
                    if not (key.startswith("ref_") and m == E.REFERENCE_METHOD)}
            rk = rank(vals, criterion=name, key=key, unit=unit, hybrid=hyb)
            if rk is not None:
                rankings.append(rk)
        same = any(identical_data(rs) for rs in ok.values())
        n_seeds = max(len({r.spec.seed for r in rs}) for rs in ok.values())
        label = runs[0].spec.dataset.label()
        sentences = _dataset_sentences(label, hyb, rankings, same, n_seeds)
        if not has_truth:  # right after the accuracy sentence it qualifies
            sentences[1:1] = _construction_sentences(
                [ref for (k, _), ref in sorted(refs.items()) if k == dkey], ok)
        out.append(DatasetVerdict(label, hyb, tuple(rankings), same, n_seeds,
                                  tuple(sentences)))
    return out


def _construction_sentences(refs: Sequence[E.Reference],
                            ok: Mapping[str, Sequence[RunRecord]]) -> list[str]:
    """A method the reference started from: its error against it is small by construction."""
    out = []
    for ref in refs:
        if ref.record is None:
            continue
        init = E.batch_init(ref.record)
        for m, rs in ok.items():
            if rs and (rs[0].spec.method == init or m == init) and \
                    m != ref.record.spec.display:
                s = (f"{m}'s error against the reference is small by construction: the "
                     f"reference `{ref.record.spec.display}` is the batch optimisation started "
                     f"from {m}'s solution.")
                if s not in out:
                    out.append(s)
    return out


def _fmt(v: float, unit: str) -> str:
    if not math.isfinite(v):
        return "-"
    if unit == "us":
        return f"{v / 1e3:.3g} ms" if v >= 1e3 else f"{v:.3g} us"
    return f"{v:.3g} {unit}"


def _times(r: float) -> str:
    return f"{r:.3g}x" if math.isfinite(r) else "-"


def _sure(s: Standing) -> str:
    if s.separated is None:
        return ""
    return " (beyond the spread over seeds)" if s.separated else \
        " (within the spread over seeds)"


def _dataset_sentences(label: str, hyb: str | None, rankings: Sequence[Ranking],
                       same: bool, n_seeds: int) -> list[str]:
    out = []
    by_key = {rk.criterion: rk for rk in rankings}
    acc = rankings[0] if rankings else None
    cost = next((rk for rk in rankings if rk.unit == "us"), None)
    if acc is not None:
        b = acc.best
        s = f"On {label}, {b.method} has the smallest {acc.criterion} ({_fmt(b.mean, acc.unit)})"
        h = acc.of(hyb) if hyb else None
        if h is not None and h.method != b.method:
            s += (f"; {h.method}'s is {_times(h.ratio_to_best)} that "
                  f"({_fmt(h.mean, acc.unit)}){_sure(h)}")
        out.append(s + ".")
    if cost is not None and hyb and cost.of(hyb) is not None and acc is not None:
        h = cost.of(hyb)
        assert h is not None
        others = [s for s in cost.standings if s.method != hyb]
        parts = []
        for o in others:
            r = o.mean / h.mean if h.mean > 0 else math.nan
            if not math.isfinite(r):
                continue
            word = "faster" if r >= 1 else "slower"
            parts.append(f"{_times(r if r >= 1 else 1 / r)} {word} than {o.method}")
        if parts:
            out.append(f"Per step {hyb} is " + ", ".join(parts) + ".")
    if cost is not None and acc is not None and cost.best.method != acc.best.method:
        c, a = cost.best, acc.best
        ca, aa = acc.of(c.method), cost.of(a.method)
        if ca is not None and aa is not None and c.mean > 0:
            out.append(f"The cheapest per step is {c.method} ({_fmt(c.mean, cost.unit)}, "
                       f"{_times(aa.mean / c.mean)} faster than {a.method}), with "
                       f"{_times(ca.ratio_to_best)} {a.method}'s {acc.criterion}.")
    if "pose error" in by_key or "pose error, SE(2)-aligned" in by_key:
        pk = by_key.get("pose error") or by_key["pose error, SE(2)-aligned"]
        out.append(f"The smallest {pk.criterion} is {pk.best.method}'s "
                   f"({_fmt(pk.best.mean, pk.unit)}).")
    if same:
        out.append("Seeds vary only the methods' randomness (every seed replays the same "
                   "data): the spread is not a Monte Carlo spread over data.")
    elif n_seeds < 2:
        out.append("One seed: no spread, so no difference is shown to exceed it.")
    return out


def scaling_verdicts(records: Sequence[RunRecord], clock: str = "cpu"
                     ) -> list[ScalingVerdict]:
    """One :class:`ScalingVerdict` per scaling family in ``records``."""
    key = E.time_key("step_median_full_us", clock)
    fams: dict[str, dict[str, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.spec.dataset.size is not None:
            fams[r.spec.dataset.family or "?"][r.spec.display].append(r)
    out = []
    for fam, by_m in sorted(fams.items()):
        fits, stops, curves = [], {}, {}
        for m, rs in sorted(by_m.items()):
            ok = [r for r in rs if r.ok]
            fits.append(slope_fit(m, [_size(r) for r in ok],
                                  [r.metrics.get(key, math.nan) for r in ok]))
            stopped = [_size(r) for r in rs if r.status in (STATUS_TIMEOUT, STATUS_SKIPPED)]
            if stopped:
                stops[m] = min(stopped)
            per: dict[int, list[float]] = defaultdict(list)
            for r in ok:
                v = r.metrics.get(key, math.nan)
                if math.isfinite(v):
                    per[_size(r)].append(v)
            curves[m] = {s: float(np.mean(v)) for s, v in per.items()}
        xs = crossovers(curves)
        out.append(ScalingVerdict(fam, tuple(fits), stops, tuple(xs),
                                  tuple(_scaling_sentences(fam, fits, stops, xs,
                                                           hybrid_of(list(by_m))))))
    return out


def _size(r: RunRecord) -> int:
    size = r.spec.dataset.size
    assert size is not None  # a scaling run (grouped by it)
    return int(size)


def _scaling_sentences(fam: str, fits: Sequence[SlopeFit], stops: Mapping[str, int],
                       xs: Sequence[Crossover], hyb: str | None) -> list[str]:
    out = []
    ranked = sorted((f for f in fits if math.isfinite(f.slope)), key=lambda f: f.slope)
    if ranked:
        parts = []
        for f in ranked:
            ci = (f" [{f.lo:.2f}, {f.hi:.2f}]" if math.isfinite(f.lo) else
                  f" (from {f.n_sizes} sizes: no interval)")
            parts.append(f"{f.method} {f.slope:.2f}{ci}")
        out.append(f"On `{fam}`, per-step time grows as M to the power: " + ", ".join(parts)
                   + " (95 % confidence intervals).")
    for m, s in sorted(stops.items()):
        out.append(f"{m} stops fitting the budget at M = {s:,}.")
    for c in xs:
        if c.faster.startswith("hybrid") and c.slower.startswith("hybrid"):
            continue  # variants of one method (the dial): in the table, not the sentences
        out.append(f"{c.faster} becomes cheaper per step than {c.slower} between M = "
                   f"{c.below:,} and {c.above:,} (about {c.at:,.0f}).")
    return out
