"""Convergence dynamics and the reliable-sensor gate (``splam gate``, design 2.7, 2.9, 2.11).

The paper (section 3, Figs. 1-2) claims that the estimates converge also without the
reliable-sensor gate (assumption A1), only more slowly than with it. On the paper
scenario with its default sensor (range sd 0.1 m, bearing sd 1 deg, 0.5 m cells) every
landmark is in its true cell a few steps after its first sighting, so convergence has
no dynamics to compare. This module defines

* a **slow variant** of the paper scenario (:data:`SLOW_VARIANT`): twice the sensor
  noise, so that the belief-averaged diagonal of ``A^(k)`` sits just above 0.5 (A1 holds
  for most sightings, barely) and reaching P(true cell) > 0.9 takes tens to hundreds of
  steps instead of a handful;
* the Monte Carlo grid (:func:`gate_specs`): variant x K x estimator x gate setting
  (off, on at each ``eps``) x seeds, run through :func:`compare.run.sweep.run_sweep`;
* the analysis of the run records (:func:`summarise`, :func:`verdicts`): per setting
  the distribution of convergence steps (first checkpoint after which P(true cell)
  stays above 0.5 and above 0.9, :func:`compare.core.metrics.convergence_step`), the final
  P(true cell) and the fraction of updates the gate rejected;
* the report section (:func:`gate_section`): a table, the one-sentence verdicts and
  figures in the style of the paper's Figs. 1(b)-(c) and 2(b)-(c) (landmark error and
  P(true cell) over time) with medians and 10-90 % bands over seeds, E1 beside E2
  (corrected eq. 13) and the printed eq. 13 (``E2_printed``) so that its bias shows.

The variant, measured (K = 3, seed 0, 1006 steps, 0.5 m cells): at the paper
defaults the mean over observations of the smallest candidate diagonal of ``A^(k)``
(``a1_min_diagonal_mean``) is 0.73, the gate rejects nothing and the median landmark
reaches P(true cell) > 0.9 at step 6; at twice the noise the diagonal is 0.51, the gate
still accepts 56 % of the sightings, and the median step to 0.9 is 58 (E1) and 100 (E2)
with the gate. Larger noise (range sd 0.25 m, or 0.2 m with 2.5 deg) drops the diagonal
below 0.5 for most sightings and the gate rejects 60-100 % of them. Numbers measured on
one machine belong to the report of a run; these are what chose the variant.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from compare.core.metrics import convergence_step
from compare.core.specs import DatasetSpec, RunSpec, distinct_choices
from compare.data.simulate import PaperScenarioConfig
from compare.report import plots
from compare.report.tables import md_table
from hybrid.estimators import ESTIMATORS

__all__ = ["PAPER_NOISE", "SLOW_VARIANT", "VARIANTS", "GATE_ESTIMATORS", "DEFAULT_EPS",
           "DEFAULT_SEEDS", "DEFAULT_STEPS", "DEFAULT_RECORD_EVERY", "DEFAULT_ANCHORS",
           "THRESHOLDS", "CONVERGED_FRACTION", "GateKey", "ConvergenceDistribution",
           "SettingSummary", "Verdict", "setting_label", "headline", "gate_specs", "classify",
           "summarise", "summarise_records", "verdicts", "printed_bias", "gate_section"]

_PAPER = PaperScenarioConfig()
#: The paper scenario's sensor noise (:class:`compare.data.simulate.PaperScenarioConfig`
#: defaults): range sd (m) and bearing sd (rad).
PAPER_NOISE: dict[str, float] = {"sigma_range": float(_PAPER.sigma_range),
                                 "sigma_bearing": float(_PAPER.sigma_bearing)}
#: The slow variant: twice the paper's range noise (0.2 m) and bearing noise (2 deg),
#: everything else (0.5 m cells, path, landmarks, K) as in the paper scenario. The
#: belief-averaged smallest diagonal of ``A^(k)`` is about 0.51 (0.73 at the paper
#: defaults), so A1 holds, barely, for most sightings and convergence takes many steps.
SLOW_VARIANT: dict[str, float] = {"sigma_range": 2.0 * PAPER_NOISE["sigma_range"],
                                  "sigma_bearing": 2.0 * PAPER_NOISE["sigma_bearing"]}
#: variant name -> dataset parameters of the paper scenario ("paper": the defaults)
VARIANTS: dict[str, dict[str, float]] = {"paper": {}, "slow": dict(SLOW_VARIANT)}
#: estimators compared (E1: the paper's; E2: corrected eq. 13; E2_printed: eq. 13 as printed)
GATE_ESTIMATORS: tuple[str, ...] = ("E1", "E2", "E2_printed")
#: gate margins ``eps`` of the default grid (the gate accepts ``A[j, j] > 0.5 + eps``)
DEFAULT_EPS: tuple[float, ...] = (0.0, 0.1)
#: numbers of anchors of the default grid (1: the paper; 3: observable)
DEFAULT_ANCHORS: tuple[int, ...] = (1, 3)
#: seeds of the default grid (Monte Carlo runs per setting)
DEFAULT_SEEDS = 20
#: steps per run of the default grid: 1.6 laps of the circle (every landmark is first
#: seen within the first lap; the scenario's full length is 4 laps = 1006 steps). With
#: K = 1 the unobservable rotation about the anchor grows over the laps and with it the
#: share of updates that violate A1: the gate's effect on the final map needs 1006 steps.
DEFAULT_STEPS = 400
#: checkpoint interval (steps) of the default grid: convergence steps are exact to it
DEFAULT_RECORD_EVERY = 5
#: the two P(true cell) thresholds of the convergence-step distributions
THRESHOLDS: tuple[float, ...] = (0.5, 0.9)
#: "converges" means: at least this fraction of (landmark, seed) pairs has P(true cell)
#: above 0.9 for good by the end of the run
CONVERGED_FRACTION = 0.9


def setting_label(eps: float | None) -> str:
    """Name of a gate setting: ``"no gate"`` (``eps`` None) or ``"gate eps=0.05"``."""
    return "no gate" if eps is None else f"gate eps={eps:g}"


def _check_eps(eps: Sequence[float]) -> tuple[float, ...]:
    out = []
    for e in eps:
        e = float(e)
        if not (math.isfinite(e) and 0.0 <= e < 0.5):
            raise ValueError(f"gate eps must be in [0, 0.5), got {e}")
        out.append(e)
    if len(set(out)) != len(out):
        raise ValueError(f"gate eps values given more than once: {list(eps)}")
    return tuple(out)


def _settings_of(est: str, lead: str | None, settings: Sequence[float | None],
                 gated: Sequence[float], full_grid: bool) -> list[float | None]:
    if full_grid or est == lead:
        return list(settings)
    low: list[float | None] = [min(gated)] if gated else []
    if est == "E2_printed":
        return low or list(settings)
    return [e for e in settings if e is None] + low


def gate_specs(seeds: Sequence[int], *, variants: Sequence[str] = ("paper", "slow"),
               anchors: Sequence[int] = DEFAULT_ANCHORS,
               estimators: Sequence[str] = GATE_ESTIMATORS,
               eps: Sequence[float] = DEFAULT_EPS, gate_off: bool = True,
               full_grid: bool = False, steps: int | None = DEFAULT_STEPS,
               record_every: int = DEFAULT_RECORD_EVERY) -> list[RunSpec]:
    """Run specs of ``splam gate``: the hybrid mapper on the paper scenario and its slow
    variant for every K, estimator and gate setting, one run per seed.

    Parameters
    ----------
    seeds : sequence of int
        Seeds of the data and the mapper (one run per seed and setting).
    variants : sequence of str
        Keys of :data:`VARIANTS`.
    anchors : sequence of int
        Numbers of anchors K (1 or 3).
    estimators : sequence of str
        Hybrid estimators (``"E1"``, ``"E2"``, ``"E2_printed"``, ``"E2_lsq"``).
    eps : sequence of float
        Gate margins in [0, 0.5): one gated setting per value.
    gate_off : bool
        Also run without the gate.
    full_grid : bool
        Every estimator at every gate setting. False (default, the affordable grid):
        E1 (the paper's estimator; else the first of ``estimators``) at every setting,
        the other estimators without the gate and at the smallest ``eps`` only, and
        ``E2_printed`` (whose bias does not depend on the gate) at the smallest ``eps``
        only.
    steps : int or None
        Steps per run (None: the scenario's 4 laps).
    record_every : int
        Checkpoint interval (steps).

    Returns
    -------
    list of RunSpec
        Labelled ``"<estimator>, no gate"`` / ``"<estimator>, gate eps=<eps>"``.

    Raises
    ------
    ValueError
        An unknown variant or estimator, a repeated value, or an eps out of range.
    """
    variants = distinct_choices(variants, VARIANTS, "variant")
    estimators = distinct_choices(estimators, ESTIMATORS, "estimator")
    for name, vals in (("anchors", anchors), ("seeds", seeds)):
        if len(set(vals)) != len(vals):
            raise ValueError(f"{name} given more than once: {list(vals)}")
    settings: list[float | None] = ([None] if gate_off else []) + list(_check_eps(eps))
    if not settings:
        raise ValueError("no gate setting: give eps values or keep the run without the gate")
    gated = [e for e in settings if e is not None]
    lead = "E1" if "E1" in estimators else (estimators[0] if estimators else None)
    out = []
    for seed in seeds:
        for v in variants:
            for k in anchors:
                p: dict[str, Any] = {"n_anchors": int(k), **VARIANTS[v]}
                if steps is not None:
                    p["n_steps"] = int(steps)
                ds = DatasetSpec.make("paper", seed=int(seed), **p)
                for est in estimators:
                    for e in _settings_of(est, lead, settings, gated, full_grid):
                        cfg: dict[str, Any] = {"estimator": est, "gate": e is not None}
                        if e is not None:
                            cfg["gate_epsilon"] = e
                        out.append(RunSpec("hybrid", ds, seed=int(seed),
                                           label=f"{est}, {setting_label(e)}",
                                           config=(("estimator", cfg),),
                                           record_every=int(record_every)))
    return out


# ============================================================================ analysis
@dataclass(frozen=True, order=True)
class GateKey:
    """One setting of the grid.

    Attributes
    ----------
    variant : str
        Key of :data:`VARIANTS` (or ``"other"`` for a noise that is neither).
    anchors : int
        K.
    estimator : str
    eps : float or None
        Gate margin; None: no gate.
    """

    variant: str
    anchors: int
    estimator: str
    eps: float | None

    @property
    def setting(self) -> str:
        """``"no gate"`` or ``"gate eps=..."``."""
        return setting_label(self.eps)

    @property
    def group(self) -> tuple[str, int]:
        """(variant, K): the runs that share data."""
        return (self.variant, self.anchors)


def _variant_of(params: Mapping[str, Any]) -> str:
    for name, vp in VARIANTS.items():
        full = {**PAPER_NOISE, **vp}
        if all(math.isclose(float(params.get(k, PAPER_NOISE[k])), float(full[k]),
                            rel_tol=1e-9) for k in PAPER_NOISE):
            return name
    return "other"


def classify(rec: Any) -> GateKey | None:
    """The :class:`GateKey` of a hybrid run on the paper scenario, else None.

    Parameters
    ----------
    rec : RunRecord or RunSpec
        Read: ``spec.method``, ``spec.dataset`` (source, ``n_anchors``, sensor noise) and
        ``spec.config["estimator"]`` (``estimator``, ``gate``, ``gate_epsilon``).
    """
    spec = getattr(rec, "spec", rec)
    if spec.method != "hybrid" or spec.dataset.source != "paper":
        return None
    p = spec.dataset.param_dict
    est = dict(dict(spec.config).get("estimator") or {})
    gate = bool(est.get("gate", True))
    eps = float(est.get("gate_epsilon", 0.0)) if gate else None
    return GateKey(_variant_of(p), int(p.get("n_anchors", 1)), str(est.get("estimator", "E1")),
                   eps)


@dataclass(frozen=True)
class ConvergenceDistribution:
    """Convergence steps of every (landmark, seed) pair of one setting.

    Attributes
    ----------
    threshold : float
        P(true cell) threshold.
    steps : ndarray of float, shape (n,)
        First checkpoint step after which P(true cell) stays above the threshold;
        ``inf`` when it is not above it at the end (never converged).
    """

    threshold: float
    steps: NDArray[np.float64]

    @property
    def n(self) -> int:
        """Number of (landmark, seed) pairs."""
        return int(len(self.steps))

    @property
    def converged_frac(self) -> float:
        """Fraction of pairs above the threshold for good by the end (NaN if none)."""
        return float(np.isfinite(self.steps).mean()) if self.n else math.nan

    def quantile(self, q: float) -> float:
        """Quantile ``q`` of the steps (``inf`` means "never"; NaN when empty)."""
        if not self.n:
            return math.nan
        return float(np.quantile(self.steps, q, method="inverted_cdf"))

    @property
    def median(self) -> float:
        """Median step (``inf`` when fewer than half of the pairs converged)."""
        return self.quantile(0.5)


@dataclass(frozen=True)
class SettingSummary:
    """What the report shows of one setting, over its seeds.

    Attributes
    ----------
    key : GateKey
    seeds : tuple of int
        Seeds of the successful runs.
    conv : dict of float to ConvergenceDistribution
        Per threshold of :data:`THRESHOLDS`.
    p_final : ndarray, shape (n_seeds,)
        Final mean P(true cell) over the seen landmarks, per seed.
    rejected_frac : ndarray, shape (n_seeds,)
        Fraction of updates the gate rejected (``gate_rejected_frac``), per seed.
    a1_violated_frac : ndarray, shape (n_seeds,)
        Fraction of observations whose ``A^(k)`` violated A1 (gate on or off), per seed.
    a1_diagonal : ndarray, shape (n_seeds,)
        Mean over observations of the smallest candidate diagonal of ``A^(k)``, per seed.
    steps : ndarray of int64, shape (T,)
        Checkpoint steps of the curves.
    p_curves : ndarray, shape (n_seeds, T)
        Mean P(true cell) of the landmarks seen so far, per seed and checkpoint.
    err_curves : ndarray, shape (n_seeds, T)
        Landmark RMSE (m) of the landmarks seen so far, per seed and checkpoint.
    """

    key: GateKey
    seeds: tuple[int, ...]
    conv: dict[float, ConvergenceDistribution]
    p_final: NDArray[np.float64]
    rejected_frac: NDArray[np.float64]
    a1_violated_frac: NDArray[np.float64]
    a1_diagonal: NDArray[np.float64]
    steps: NDArray[np.int64]
    p_curves: NDArray[np.float64]
    err_curves: NDArray[np.float64]

    @property
    def n_seeds(self) -> int:
        """Number of successful runs."""
        return len(self.seeds)


def _nanmean_rows(x: NDArray) -> NDArray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=1)


def _on_steps(steps: NDArray, ref: NDArray, y: NDArray) -> NDArray:
    if len(steps) == len(ref) and np.array_equal(steps, ref):
        return y
    return np.interp(ref, steps, y, left=np.nan, right=np.nan)


def summarise_records(key: GateKey, records: Sequence[Any]) -> SettingSummary:
    """Summarise the runs of one setting (one record per seed).

    Parameters
    ----------
    key : GateKey
    records : sequence of RunRecord
        Successful runs with checkpoints holding ``p_true`` (shape (C, L), NaN before
        a landmark's first estimate) and ``rmse`` (C,); ``stats`` with
        ``gate_rejected_frac``, ``a1_violated_frac``, ``a1_min_diagonal_mean``
        (missing: NaN).

    Returns
    -------
    SettingSummary
        Convergence steps pooled over landmarks and seeds; curves put on the
        checkpoint steps of the first record (linear interpolation when they differ).

    Raises
    ------
    ValueError
        No record, or a record without P(true cell) checkpoints.
    """
    recs = sorted(records, key=lambda r: r.spec.seed)
    if not recs:
        raise ValueError(f"no run for {key}")
    conv: dict[float, list[NDArray]] = {t: [] for t in THRESHOLDS}
    ref_steps = None
    p_curves, e_curves, p_final, rej, viol, diag = [], [], [], [], [], []
    for r in recs:
        c = r.checkpoints
        if c is None or c.p_true is None:
            raise ValueError(f"run {r.spec.run_id} has no P(true cell) checkpoints")
        steps = np.asarray(c.steps, dtype=np.int64)
        p = np.asarray(c.p_true, dtype=float)
        seen = np.isfinite(p).any(axis=0)
        for t in THRESHOLDS:
            cs = convergence_step(steps, p[:, seen], t, mode="above").astype(float)
            conv[t].append(np.where(cs >= 0, cs, np.inf))
        pm = _nanmean_rows(p)
        if ref_steps is None:
            ref_steps = steps
        p_curves.append(_on_steps(steps, ref_steps, pm))
        e_curves.append(_on_steps(steps, ref_steps, np.asarray(c.rmse, dtype=float)))
        p_final.append(float(pm[-1]) if len(pm) else math.nan)
        st = r.stats
        rej.append(float(st.get("gate_rejected_frac", math.nan)))
        viol.append(float(st.get("a1_violated_frac", math.nan)))
        diag.append(float(st.get("a1_min_diagonal_mean", math.nan)))
    return SettingSummary(
        key=key, seeds=tuple(int(r.spec.seed) for r in recs),
        conv={t: ConvergenceDistribution(t, np.concatenate(v)) for t, v in conv.items()},
        p_final=np.array(p_final), rejected_frac=np.array(rej),
        a1_violated_frac=np.array(viol), a1_diagonal=np.array(diag),
        steps=np.asarray(ref_steps, dtype=np.int64), p_curves=np.array(p_curves),
        err_curves=np.array(e_curves))


def summarise(results: Sequence[Any]) -> dict[GateKey, SettingSummary]:
    """Group the successful runs of a gate sweep by setting and summarise each.

    Runs that are not hybrid runs on the paper scenario, failed runs and runs without
    P(true cell) checkpoints are left out. Keys are sorted (variant, K, estimator, no
    gate first, then by eps).
    """
    groups: dict[GateKey, list[Any]] = {}
    for r in results:
        if not getattr(r, "ok", False):
            continue
        key = classify(r)
        c = r.checkpoints
        if key is None or c is None or c.p_true is None:
            continue
        groups.setdefault(key, []).append(r)
    order = sorted(groups, key=lambda k: (k.variant, k.anchors, k.estimator,
                                          -1.0 if k.eps is None else k.eps))
    return {k: summarise_records(k, groups[k]) for k in order}


def _step_text(v: float) -> str:
    if math.isnan(v):
        return "-"
    return "never" if math.isinf(v) else f"{v:.0f}"


def _med(x: NDArray) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else math.nan


@dataclass(frozen=True)
class Verdict:
    """Whether "converges without the gate, but slower" holds for one (variant, K,
    estimator).

    Attributes
    ----------
    off, on : SettingSummary
        Without the gate, and with it at the smallest eps of the sweep.
    converges_off : bool
        Without the gate at least :data:`CONVERGED_FRACTION` of the (landmark, seed)
        pairs end above P(true cell) 0.9 for good.
    slower_off : bool
        The median step to P(true cell) > 0.9 without the gate is larger than with it.
    """

    off: SettingSummary
    on: SettingSummary

    @property
    def converges_off(self) -> bool:
        """Without the gate, enough pairs end above 0.9 for good."""
        return bool(self.off.conv[0.9].converged_frac >= CONVERGED_FRACTION)

    @property
    def slower_off(self) -> bool:
        """Without the gate the median step to 0.9 is later than with it."""
        return bool(self.off.conv[0.9].median > self.on.conv[0.9].median)

    @property
    def holds(self) -> bool:
        """Both: it converges without the gate, and more slowly."""
        return self.converges_off and self.slower_off

    @property
    def sentence(self) -> str:
        """The verdict with its numbers, one sentence."""
        k = self.on.key
        off9, on9 = self.off.conv[0.9], self.on.conv[0.9]
        if self.holds:
            why = "holds"
        elif not self.converges_off:
            why = (f"does not hold (without the gate only {off9.converged_frac:.0%} of "
                   f"landmark runs end above 0.9, fewer than {CONVERGED_FRACTION:.0%})")
        else:
            why = "does not hold (without the gate it is not slower)"
        n = min(self.off.n_seeds, self.on.n_seeds)
        return (f"{k.variant} variant, K = {k.anchors}, {k.estimator} ({n} seed"
                f"{'s' if n != 1 else ''}): "
                f"'converges without the gate, but slower' {why}: without the gate the "
                f"median step to P(true cell) > 0.9 is {_step_text(off9.median)} against "
                f"{_step_text(on9.median)} with it ({self.on.key.setting}), "
                f"{off9.converged_frac:.0%} against {on9.converged_frac:.0%} of landmark runs "
                f"end above 0.9, final P(true cell) {_med(self.off.p_final):.2f} against "
                f"{_med(self.on.p_final):.2f} (medians over seeds), and the gate rejected "
                f"{_med(self.on.rejected_frac):.0%} of the updates.")


def verdicts(summaries: Mapping[GateKey, SettingSummary]) -> list[Verdict]:
    """One :class:`Verdict` per (variant, K, estimator) that has runs both without the
    gate and with it (compared at the smallest eps)."""
    out = []
    seen: set[tuple[str, int, str]] = set()
    for k in summaries:
        trio = (k.variant, k.anchors, k.estimator)
        if trio in seen:
            continue
        seen.add(trio)
        off = summaries.get(GateKey(*trio, None))
        gated = sorted(s.key.eps for s in summaries.values()
                       if (s.key.variant, s.key.anchors, s.key.estimator) == trio
                       and s.key.eps is not None)
        if off is None or not gated:
            continue
        out.append(Verdict(off, summaries[GateKey(*trio, gated[0])]))
    return out


def headline(vs: Sequence[Verdict]) -> str | None:
    """The one-sentence answer: the verdict of the paper's set-up (E1, K = 1) on the slow
    variant (else the first there is), and on how many (variant, K, estimator) it holds."""
    if not vs:
        return None

    def rank(v: Verdict) -> tuple:
        k = v.on.key
        return (k.estimator != "E1", k.anchors != 1, k.variant != "slow")

    best = min(vs, key=rank)
    n_hold = sum(v.holds for v in vs)
    return (f"{best.sentence[:-1]}; over all {len(vs)} (variant, K, estimator) settings it "
            f"holds for {n_hold}.")


def printed_bias(summaries: Mapping[GateKey, SettingSummary]) -> list[str]:
    """Sentences comparing E2 (corrected eq. 13) with eq. 13 as printed (``E2_printed``):
    the median over seeds of the final mean P(true cell), per (variant, K, gate setting)
    that has both."""
    out = []
    for k, s in summaries.items():
        if k.estimator != "E2":
            continue
        p = summaries.get(GateKey(k.variant, k.anchors, "E2_printed", k.eps))
        if p is None:
            continue
        out.append(f"{k.variant} variant, K = {k.anchors}, {k.setting}: final P(true cell) "
                   f"{_med(s.p_final):.2f} with E2 against {_med(p.p_final):.2f} with "
                   f"E2_printed (medians over {min(s.n_seeds, p.n_seeds)} seeds); median step "
                   f"to 0.9: {_step_text(s.conv[0.9].median)} against "
                   f"{_step_text(p.conv[0.9].median)}.")
    return out


# ============================================================================ report
def _q(x: NDArray, fmt: str) -> str:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not len(x):
        return "-"
    lo, med, hi = np.quantile(x, [0.1, 0.5, 0.9])
    return f"{med:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]" if len(x) > 1 else f"{med:{fmt}}"


def _conv_cell(d: ConvergenceDistribution) -> str:
    if not d.n:
        return "-"
    return (f"{_step_text(d.median)} [{_step_text(d.quantile(0.1))}, "
            f"{_step_text(d.quantile(0.9))}]; never {1.0 - d.converged_frac:.0%}")


def _table(summaries: Mapping[GateKey, SettingSummary]) -> str:
    rows = []
    for k, s in summaries.items():
        rows.append([k.variant, str(k.anchors), k.estimator, k.setting, str(s.n_seeds),
                     _conv_cell(s.conv[0.5]), _conv_cell(s.conv[0.9]),
                     _q(s.p_final, ".2f"), _q(s.rejected_frac, ".2f"),
                     _q(s.a1_violated_frac, ".2f"), _q(s.a1_diagonal, ".3f")])
    return md_table(["variant", "K", "estimator", "gate", "seeds",
                      "step to P > 0.5: median [10 %, 90 %]", "step to P > 0.9: median "
                      "[10 %, 90 %]", "final P(true cell)", "rejected by the gate (fraction)",
                      "A1 violated (fraction)", "A1 diagonal (mean min)"], rows)


def _figure(out: Path, group: tuple[str, int], summaries: Sequence[SettingSummary],
            ) -> str | None:
    """Figs. 1-2 (b)-(c) with bands over seeds for one (variant, K); returns the stem."""
    variant, K = group
    ests = list(dict.fromkeys(s.key.estimator for s in summaries))
    first = "E1" if "E1" in ests else ests[0]
    row1 = [s for s in summaries if s.key.estimator == first]
    gated = sorted({s.key.eps for s in summaries if s.key.eps is not None})
    base_eps = gated[0] if gated else None
    row2 = [s for s in summaries if s.key.eps == base_eps]
    rows = [(f"{first}: gate off / on", row1)]
    if len(row2) > 1:
        rows.append((f"estimators, {setting_label(base_eps)}", row2))
    fig, axes = plots.new_figure(len(rows), 2, width=5.4, height=3.9)
    for i, (what, ss) in enumerate(rows):
        names = [s.key.setting if i == 0 else s.key.estimator for s in ss]
        styles = plots.method_styles(names)
        for s, name in zip(ss, names, strict=True):
            plots.plot_band(axes[i, 0], s.steps, s.err_curves, name, style=styles[name],
                            ylabel="landmark RMSE (m)", logy=True)
            plots.plot_band(axes[i, 1], s.steps, s.p_curves, name, style=styles[name],
                            ylabel="mean P(true cell)")
        for t in THRESHOLDS:
            axes[i, 1].axhline(t, color="0.5", lw=0.8, ls=":")
        axes[i, 1].set_ylim(0.0, 1.02)
        plots.set_title(axes[i, 0], f"(b) landmark error over time, {what}")
        plots.set_title(axes[i, 1], f"(c) probability of the true cell, {what}")
    fig.suptitle(f"Convergence with and without the reliable-sensor gate: {variant} "
                 f"variant, K = {K} (median and 10-90 % band over seeds)")
    stem = f"gate__{variant}__K{K}"
    plots.save_figure(fig, out / "figures" / stem)
    return stem


def gate_section(out_dir: str | Path, results: Sequence[Any], *,
                 figures: bool = True) -> list[str]:
    """The report section of ``splam gate`` (Markdown lines; figures in ``figures/``).

    Parameters
    ----------
    out_dir : str or Path
        Results folder.
    results : sequence of RunRecord
    figures : bool
        Draw the figures (one per (variant, K)).
    """
    out = Path(out_dir)
    summaries = summarise(results)
    lines = ["## Convergence dynamics and the reliable-sensor gate", ""]
    pn = PAPER_NOISE
    lines += [f"Variants of the paper scenario (0.5 m cells): `paper`, range sd "
              f"{pn['sigma_range']:g} m and bearing sd "
              f"{math.degrees(pn['sigma_bearing']):g} deg (the defaults); `slow`, range sd "
              f"{SLOW_VARIANT['sigma_range']:g} m and bearing sd "
              f"{math.degrees(SLOW_VARIANT['sigma_bearing']):g} deg (twice the noise, so "
              f"that the diagonal of A sits just above 0.5 and convergence takes many "
              f"steps). A convergence step is the first checkpoint after which a "
              f"landmark's P(true cell) stays above the threshold (pooled over landmarks "
              f"and seeds; 'never': not above it at the end). Final P(true cell): mean over "
              f"the mapped landmarks at the last checkpoint. The gate accepts an update "
              f"only if every candidate diagonal entry of A exceeds 0.5 + eps; 'A1 "
              f"violated' counts the observations whose A failed 0.5 whether or not the "
              f"gate was on. Columns: median [10 %, 90 %] over seeds.", ""]
    if not summaries:
        return lines + ["No successful run: see the failures below.", ""]
    vs = verdicts(summaries)
    if vs:
        lines += ["### Verdict: converges without the gate, but slower?", "",
                  f"**{headline(vs)}**", "",
                  f"'Converges' means at least {CONVERGED_FRACTION:.0%} of the (landmark, "
                  f"seed) pairs end above P(true cell) 0.9 for good; 'slower' compares the "
                  f"median step to 0.9 with the gate at its smallest eps. Per setting:", ""]
        lines += [f"- {v.sentence}" for v in vs] + [""]
    bias = printed_bias(summaries)
    if bias:
        lines += ["### E2 (corrected eq. 13) against eq. 13 as printed", "",
                  "The printed form's fixed point solves (I + A) P = A p*, not p*: its "
                  "P(true cell) settles below one.", ""]
        lines += [f"- {b}" for b in bias] + [""]
    lines += ["### Per setting", "", _table(summaries)]
    if figures:
        groups: dict[tuple[str, int], list[SettingSummary]] = {}
        for s in summaries.values():
            groups.setdefault(s.key.group, []).append(s)
        for g, ss in groups.items():
            stem = _figure(out, g, ss)
            lines += [f"**{g[0]} variant, K = {g[1]}: landmark error and P(true cell) over "
                      f"time** (the paper's Figs. 1(b)-(c) without and 2(b)-(c) with the "
                      f"gate; median and 10-90 % band over seeds).", "",
                      f"![gate, {g[0]}, K = {g[1]}](figures/{stem}.png)", ""]
    return lines
