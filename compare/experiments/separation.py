"""The separation-principle experiment (``splam separation``): runs and analysis.

Claim (paper section 2.2, design 2.9): the frequentist estimates converge whatever the
(non-anticipative) planning policy; the policy changes how often and from where the
components are observed, hence the rate per unit time, but not the limit. The
experiment runs the closed loop (:mod:`compare.run.closedloop`) under each policy of
:data:`compare.data.policies.POLICIES` for several seeds and compares

* against time (steps): the fraction of the mapped components *converged* (P(true cell)
  above :data:`P_CONVERGED` from then to the end of the run; a component not seen yet
  counts as not converged) and the mean P(true cell) (0 for a component not seen yet);
* against the number of sightings: for each component, P(true cell) right after its
  k-th sighting (the first sighting only defines the candidate set), averaged over the
  components sighted at least k times, and the fraction of those with P > :data:`P_CONVERGED`.

The per-sighting curves come from the run records: each landmark's P(true cell) at every
step (``CheckpointSeries.p_true``, one checkpoint per step) and its sightings, which
the sensor model determines from the true path and map (:func:`sightings`; checked
against the record's per-step count ``DatasetSummary.n_seen``).

Verdict (:func:`verdict`): the principle *held* when under every policy at least
:data:`CONVERGED_FRACTION` of the components sighted at least :data:`MIN_SIGHTINGS`
times converged by the end of the run. The report adds how the per-sighting rates
compare (sightings needed for a mean P(true cell) of :data:`P_CONVERGED`) and which
policy was fastest per step (the information-driven one is expected to be).

No argument parsing here (:mod:`compare.cli.separation`); figures through
:mod:`compare.report.plots`.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
from numpy.typing import NDArray

from compare.core.record import STATUS_OK, CheckpointSeries, RunRecord
from compare.core.specs import DatasetSpec, RunSpec, distinct_choices
from compare.data.policies import POLICIES
from compare.data.simulate import measure
from compare.report import plots
from compare.report.tables import fmt_value, md_table
from compare.run.closedloop import closed_loop_dataset
from hybrid.data import SensorKind

__all__ = ["FACTORY", "DEFAULT_POLICIES", "DEFAULT_STEPS", "P_CONVERGED", "MIN_SIGHTINGS",
           "CONVERGED_FRACTION", "separation_specs", "sightings", "PolicyCurves",
           "policy_curves", "analyse", "summary_rows", "verdict", "separation_section"]

#: The dataset factory of the closed loop.
FACTORY = "compare.run.closedloop:closed_loop_dataset"
#: Policies run by default (all of :data:`compare.data.policies.POLICIES`).
DEFAULT_POLICIES = ("circle", "random", "lawnmower", "info")
#: Steps per run by default.
DEFAULT_STEPS = 300
#: A component is converged once P(true cell) stays above this (the runs' ``p_threshold``).
P_CONVERGED = 0.9
#: Components sighted at least this often by the end are the ones the verdict asks about.
MIN_SIGHTINGS = 10
#: Fraction of those that must have converged under every policy for the verdict "held".
CONVERGED_FRACTION = 0.9


# ============================================================================ runs
def separation_specs(policies: Sequence[str], seeds: Sequence[int], *,
                     method: str = "hybrid", steps: int | None = DEFAULT_STEPS,
                     params: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Run specs: every policy x seed, ``method`` estimating in the loop and replayed.

    The dataset of seed ``s`` is the closed loop of ``method`` with mapper seed ``s``
    (the factory's default), and the run's seed is ``s`` too, so the harness's replay
    reproduces the loop's estimates. Checkpoints at every step, convergence threshold
    :data:`P_CONVERGED`.

    Parameters
    ----------
    policies : sequence of str
        Names of :data:`compare.data.policies.POLICIES`.
    seeds : sequence of int
    method : str
        An online mapper (registry name or ``package.module:Class``).
    steps : int, optional
        Steps per run (default :data:`DEFAULT_STEPS`).
    params : mapping, optional
        Other parameters of :func:`compare.run.closedloop.closed_loop_dataset` (the world).

    Raises
    ------
    ValueError
        An unknown or repeated policy, or a parameter set by the arguments above.
    """
    policies = distinct_choices(policies, POLICIES, "policy")
    params = dict(params or {})
    taken = sorted(set(params) & {"policy", "mapper", "n_steps", "mapper_seed"})
    if taken:
        raise ValueError(f"dataset parameter(s) {', '.join(taken)} are set by the experiment "
                         f"(--policies, --method, --steps, the seed)")
    n = DEFAULT_STEPS if steps is None else int(steps)
    return [RunSpec(method=method,
                    dataset=DatasetSpec.make(FACTORY, seed=int(s), policy=p, mapper=method,
                                             n_steps=n, **params),
                    seed=int(s), record_every=1, p_threshold=P_CONVERGED)
            for p in policies for s in seeds]


def _factory_params(spec: RunSpec) -> dict[str, Any]:
    sig = inspect.signature(closed_loop_dataset)
    out = {k: v.default for k, v in sig.parameters.items()
           if v.default is not inspect.Parameter.empty}
    out.update(spec.dataset.param_dict)
    return out


def sightings(rec: RunRecord) -> NDArray[np.int64]:
    """Cumulative sightings of every tracked landmark at every checkpoint, shape (C, L).

    Entry ``[c, l]``: steps among the first ``checkpoints.steps[c]`` in which landmark
    ``checkpoints.ids[l]`` was measured. The sensor of the closed loop measures every
    landmark within ``[min_range, max_range]`` of the true pose, so the sightings follow
    from the recorded true path and map (the sensor function itself,
    ``compare.data.simulate.measure``, is applied to them).

    Raises
    ------
    ValueError
        A record without truth or checkpoints, or a reconstruction that disagrees with
        the record's per-step count of landmarks measured (``dataset.n_seen``).
    """
    ds, ck = rec.dataset, rec.checkpoints
    if ds is None or ck is None or ds.true_poses is None or ds.truth_xy is None:
        raise ValueError(f"run {rec.spec.run_id} has no ground truth or no checkpoints")
    p = _factory_params(rec.spec)
    poses = np.asarray(ds.true_poses, dtype=float)
    T = poses.shape[0] - 1
    offsets, mids, _, _ = measure(poses[1:], np.asarray(ds.truth_xy, dtype=float),
                                   np.asarray(ds.truth_ids, dtype=np.int64),
                                   sensor=SensorKind.RANGE_BEARING,
                                   max_range=float(p["max_range"]),
                                   min_range=float(p["min_range"]), fov=2.0 * math.pi,
                                   sigma_range=1.0, sigma_bearing=1.0, max_per_step=None,
                                   rng=np.random.default_rng(0))
    step_of = np.repeat(np.arange(T, dtype=np.int64), np.diff(offsets))
    ids = np.asarray(ck.ids, dtype=np.int64)
    pos = np.searchsorted(ids, mids)
    hit = (pos < len(ids)) & (ids[np.minimum(pos, max(len(ids) - 1, 0))] == mids)
    per_step = np.zeros((T + 1, len(ids)), dtype=np.int64)
    np.add.at(per_step, (step_of[hit] + 1, pos[hit]), 1)
    if ds.n_seen is not None and not np.array_equal(per_step[1:].sum(axis=1),
                                                    np.asarray(ds.n_seen)[:T]):
        raise ValueError(f"run {rec.spec.run_id}: the sightings rebuilt from the true path "
                         f"disagree with the record's per-step count of landmarks measured")
    return np.cumsum(per_step, axis=0)[np.asarray(ck.steps, dtype=np.int64)]


# ============================================================================ analysis
@dataclass
class PolicyCurves:
    """One policy's curves over its runs (rows: runs, ok ones only).

    Attributes
    ----------
    policy : str
    seeds : list of int
    steps : ndarray of int64, shape (C,)
        Steps after which the estimates were read (0..T).
    frac_time, p_time : ndarray, shape (n_runs, C)
        Fraction of mapped components converged, and mean P(true cell) (unseen: 0).
    k : ndarray of int64, shape (K,)
        Sighting numbers 1..K.
    frac_sight, p_sight : ndarray, shape (n_runs, K)
        After the k-th sighting: fraction of components with P(true cell) above
        :data:`P_CONVERGED`, and mean P(true cell), over the components sighted at least
        k times (NaN where none is).
    n_mapped : int
        Mapped (non-anchor) components per run.
    sighted, well_sighted : ndarray, shape (n_runs,)
        Components sighted at least once, and at least :data:`MIN_SIGHTINGS` times.
    frac_well : ndarray, shape (n_runs,)
        Of the well-sighted components, the fraction converged at the end.
    p_well : ndarray, shape (n_runs,)
        Their mean final P(true cell).
    sight_rate : ndarray, shape (n_runs,)
        Sightings per component per step (mapped components, whole run).
    gate_rejected : ndarray, shape (n_runs,)
        The gate's rejected fraction (hybrid; NaN otherwise).
    """

    policy: str
    seeds: list[int]
    steps: NDArray[np.int64]
    frac_time: NDArray[np.float64]
    p_time: NDArray[np.float64]
    k: NDArray[np.int64]
    frac_sight: NDArray[np.float64]
    p_sight: NDArray[np.float64]
    n_mapped: int
    sighted: NDArray[np.float64]
    well_sighted: NDArray[np.float64]
    frac_well: NDArray[np.float64]
    p_well: NDArray[np.float64]
    sight_rate: NDArray[np.float64]
    gate_rejected: NDArray[np.float64]

    @property
    def n_runs(self) -> int:
        """Runs behind the curves."""
        return len(self.seeds)


def _per_sighting(p_true: NDArray[np.float64], sight: NDArray[np.int64], K: int
                  ) -> NDArray[np.float64]:
    """P(true cell) right after each landmark's k-th sighting, shape (L, K) (NaN: fewer)."""
    L = sight.shape[1]
    out = np.full((L, K), np.nan)
    c, lm = np.nonzero(np.diff(sight, axis=0) > 0)
    c = c + 1
    k = sight[c, lm]
    keep = (k >= 1) & (k <= K)
    out[lm[keep], k[keep] - 1] = p_true[c[keep], lm[keep]]
    return out


def policy_curves(policy: str, records: Sequence[RunRecord], *, K: int | None = None
                  ) -> PolicyCurves:
    """The curves of one policy's runs (records that are ok and have checkpoints).

    Parameters
    ----------
    policy : str
    records : sequence of RunRecord
        Runs of this policy (same number of steps).
    K : int, optional
        Longest sighting number on the per-sighting axis (default: the most any
        component was sighted).

    Raises
    ------
    ValueError
        No usable record, or records with different checkpoint steps.
    """
    used: list[tuple[RunRecord, CheckpointSeries]] = [
        (r, r.checkpoints) for r in records if r.status == STATUS_OK
        and r.checkpoints is not None and r.checkpoints.p_true is not None]
    recs = [r for r, _ in used]
    if not recs:
        raise ValueError(f"policy {policy!r}: no successful run with P(true cell) curves")
    steps = np.asarray(used[0][1].steps, dtype=np.int64)
    for r, ck in used[1:]:
        if not np.array_equal(ck.steps, steps):
            raise ValueError(f"policy {policy!r}: runs with different checkpoints "
                             f"({r.spec.run_id})")
    sights = [sightings(r) for r in recs]
    if K is None:
        K = max(1, max(int(s[-1].max(initial=0)) for s in sights))
    n = len(recs)
    C = len(steps)
    out = {name: np.full(shape, np.nan) for name, shape in (
        ("frac_time", (n, C)), ("p_time", (n, C)), ("frac_sight", (n, K)),
        ("p_sight", (n, K)), ("sighted", n), ("well", n), ("frac_well", n), ("p_well", n),
        ("rate", n), ("gate", n))}
    for i, ((r, ck), s) in enumerate(zip(used, sights, strict=True)):
        p = np.asarray(ck.p_true, dtype=float)
        conv = np.asarray(ck.conv_p_step, dtype=np.int64)
        out["frac_time"][i] = np.mean((conv[None, :] >= 0) & (conv[None, :] <= steps[:, None]),
                                      axis=1) if p.shape[1] else np.nan
        out["p_time"][i] = np.nan_to_num(p, nan=0.0).mean(axis=1) if p.shape[1] else np.nan
        per = _per_sighting(p, s, K)
        with np.errstate(invalid="ignore"):
            have = np.isfinite(per)
            cnt = have.sum(axis=0)
            out["p_sight"][i] = np.where(cnt > 0, np.nansum(per, axis=0) / np.maximum(cnt, 1),
                                         np.nan)
            out["frac_sight"][i] = np.where(cnt > 0, ((per > P_CONVERGED) & have).sum(axis=0)
                                            / np.maximum(cnt, 1), np.nan)
        total = s[-1]
        well = total >= MIN_SIGHTINGS
        out["sighted"][i] = float(np.count_nonzero(total >= 1))
        out["well"][i] = float(np.count_nonzero(well))
        if well.any():
            out["frac_well"][i] = float(np.mean(conv[well] >= 0))
            out["p_well"][i] = float(np.mean(np.nan_to_num(p[-1, well], nan=0.0)))
        T = int(steps[-1])
        out["rate"][i] = float(total.sum() / (len(total) * T)) if T and len(total) else np.nan
        out["gate"][i] = float(r.stats.get("gate_rejected_frac", np.nan))
    return PolicyCurves(
        policy=policy, seeds=[r.spec.seed for r in recs], steps=steps,
        frac_time=out["frac_time"], p_time=out["p_time"], k=np.arange(1, K + 1),
        frac_sight=out["frac_sight"], p_sight=out["p_sight"],
        n_mapped=int(used[0][1].ids.size), sighted=out["sighted"],
        well_sighted=out["well"], frac_well=out["frac_well"], p_well=out["p_well"],
        sight_rate=out["rate"], gate_rejected=out["gate"])


def _policy_of(rec: RunRecord) -> str:
    return str(rec.spec.dataset.param_dict.get("policy", "?"))


def analyse(results: Sequence[RunRecord]) -> dict[str, PolicyCurves]:
    """The curves of every policy with at least one usable run (in the runs' order), on a
    common per-sighting axis."""
    by: dict[str, list[RunRecord]] = {}
    for r in results:
        if r.spec.dataset.source == FACTORY:
            by.setdefault(_policy_of(r), []).append(r)
    usable = {p: [r for r in rs if r.status == STATUS_OK and r.checkpoints is not None
                  and r.checkpoints.p_true is not None] for p, rs in by.items()}
    usable = {p: rs for p, rs in usable.items() if rs}
    if not usable:
        return {}
    K = max(1, max(int(sightings(r)[-1].max(initial=0)) for rs in usable.values()
                   for r in rs))
    return {p: policy_curves(p, rs, K=K) for p, rs in usable.items()}


def _first_reach(x: NDArray, y_runs: NDArray, level: float) -> float:
    """First ``x`` at which the mean over runs of ``y`` reaches ``level`` (NaN: never)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN
        m = np.nanmean(y_runs, axis=0)
    idx = np.flatnonzero(m >= level)
    return float(x[idx[0]]) if idx.size else math.nan


def _mean(a: NDArray) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else math.nan


class SummaryRow(TypedDict):
    """One policy's row of :func:`summary_rows`."""

    policy: str
    runs: int
    mapped: int
    sighted: float
    well_sighted: float
    frac_well: float
    p_well: float
    frac_end: float
    p_end: float
    steps_p: float
    steps_frac: float
    sightings_p: float
    sightings_frac: float
    sight_rate: float
    gate_rejected: float


def summary_rows(curves: Mapping[str, PolicyCurves]) -> list[SummaryRow]:
    """One row of numbers per policy (means over its runs)."""
    rows: list[SummaryRow] = []
    for p, c in curves.items():
        rows.append({
            "policy": p, "runs": c.n_runs, "mapped": c.n_mapped,
            "sighted": _mean(c.sighted), "well_sighted": _mean(c.well_sighted),
            "frac_well": _mean(c.frac_well), "p_well": _mean(c.p_well),
            "frac_end": _mean(c.frac_time[:, -1]), "p_end": _mean(c.p_time[:, -1]),
            "steps_p": _first_reach(c.steps, c.p_time, P_CONVERGED),
            "steps_frac": _first_reach(c.steps, c.frac_time, P_CONVERGED),
            "sightings_p": _first_reach(c.k, c.p_sight, P_CONVERGED),
            "sightings_frac": _first_reach(c.k, c.frac_sight, P_CONVERGED),
            "sight_rate": _mean(c.sight_rate), "gate_rejected": _mean(c.gate_rejected),
        })
    return rows


def _span(values: Sequence[float], fmt: str) -> str:
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return "-"
    lo, hi = min(v), max(v)
    return format(lo, fmt) if lo == hi else f"{format(lo, fmt)}-{format(hi, fmt)}"


def verdict(curves: Mapping[str, PolicyCurves]) -> tuple[bool, str]:
    """Whether the separation principle held, and the one-sentence verdict with numbers.

    Held: every policy has runs, and under every policy at least
    :data:`CONVERGED_FRACTION` of the components sighted at least :data:`MIN_SIGHTINGS`
    times (mean over runs) converged by the end.
    """
    if not curves:
        return False, ("Separation principle: not tested (no successful run with P(true "
                       "cell) curves).")
    rows = summary_rows(curves)
    names = [r["policy"] for r in rows]
    ok = [math.isfinite(r["frac_well"]) and r["frac_well"] >= CONVERGED_FRACTION for r in rows]
    held = all(ok)
    fw = ", ".join(f"{r['policy']} {r['frac_well']:.2f}" if math.isfinite(r["frac_well"])
                   else f"{r['policy']} - (none sighted {MIN_SIGHTINGS} times)" for r in rows)
    sp = [r["sightings_p"] for r in rows]
    sp_txt = ", ".join(f"{r['policy']} {r['sightings_p']:.0f}" if math.isfinite(r["sightings_p"])
                       else f"{r['policy']} not reached" for r in rows)
    st = [r["steps_frac"] for r in rows]
    finite = [(s, n) for s, n in zip(st, names, strict=True) if math.isfinite(s)]
    if finite:
        best = min(finite)[1]
        st_txt = ", ".join(f"{n} {s:.0f}" if math.isfinite(s) else f"{n} not reached"
                           for n, s in zip(names, st, strict=True))
        fastest = (f"per step {best} was fastest (steps until {P_CONVERGED:g} of all mapped "
                   f"components converged: {st_txt})")
        if "info" in names:
            fastest += ("; as expected, the information-driven policy" if best == "info"
                        else "; unlike the expectation, not the information-driven policy")
    else:
        fastest = (f"per step no policy reached {P_CONVERGED:g} of all mapped components "
                   f"converged")
    head = "held" if held else "did not hold"
    n_runs = _span([c.n_runs for c in curves.values()], "d")
    sentence = (f"Separation principle {head} ({n_runs} run(s) per policy): the fraction of "
                f"components sighted at least {MIN_SIGHTINGS} times that converged "
                f"(P(true cell) > {P_CONVERGED:g} to the end) was {fw} (needed >= "
                f"{CONVERGED_FRACTION:g} under every policy); per sighting the mean P(true "
                f"cell) reached {P_CONVERGED:g} after {sp_txt} sightings (spread "
                f"{_span(sp, '.0f')}); {fastest}.")
    return held, sentence


# ============================================================================ report
def separation_section(out_dir: str | Path, results: Sequence[RunRecord], *,
                       figures: bool = True) -> list[str]:
    """The report section of ``splam separation``: verdict, table and figures (Markdown
    lines; figures written to ``<out_dir>/figures``)."""
    out = Path(out_dir)
    curves = analyse(results)
    held, sentence = verdict(curves)
    lines = ["## Separation principle: convergence under each planning policy", "",
             f"**Verdict.** {sentence}", "",
             "Each run is a closed loop: at every step the policy chooses the control from "
             "the mapper's estimates so far (pose, landmark cell distributions, sightings; "
             "never the truth), and the harness then replays the recorded data through the "
             "same mapper (same seed), which reproduces the loop's estimates. 'Converged': "
             f"P(true cell) above {P_CONVERGED:g} from then to the end; against time an "
             "unseen component counts as not converged and with P(true cell) = 0. Against "
             "sightings: right after a component's k-th sighting (the first only defines "
             "its candidate cells), over the components sighted at least k times.", ""]
    if not curves:
        return lines
    rows = summary_rows(curves)
    body = [[r["policy"], str(r["runs"]), str(r["mapped"]), fmt_value(r["sighted"], ".1f"),
             fmt_value(r["well_sighted"], ".1f"), fmt_value(r["frac_well"], ".2f"),
             fmt_value(r["p_well"], ".3f"), fmt_value(r["frac_end"], ".2f"),
             fmt_value(r["p_end"], ".3f"),
             fmt_value(r["steps_frac"], ".0f"), fmt_value(r["steps_p"], ".0f"),
             fmt_value(r["sightings_frac"], ".0f"), fmt_value(r["sightings_p"], ".0f"),
             fmt_value(r["sight_rate"], ".3f"), fmt_value(r["gate_rejected"], ".3f")] for r in rows]
    lines.append(md_table(
        ["policy", "runs", "mapped components", "sighted", f"sighted >= {MIN_SIGHTINGS}",
         "converged of those (fraction)", "their mean P(true cell)",
         "converged at the end (all, fraction)", "mean P(true cell) at the end (all)",
         f"steps to {P_CONVERGED:g} converged", f"steps to mean P {P_CONVERGED:g}",
         f"sightings to {P_CONVERGED:g} converged", f"sightings to mean P {P_CONVERGED:g}",
         "sightings per component per step", "gate rejected (fraction)"], body))
    lines += ["", "Means over the runs of each policy; '-': not reached within the run. "
              "Rows per policy: counts are per run.", ""]
    if figures:
        names = list(curves)
        styles = plots.method_styles(names)
        fig, axes = plots.new_figure(1, 2, width=5.6, height=4.2)
        for ax, key, lab in ((axes[0, 0], "frac_time", "fraction of components converged"),
                             (axes[0, 1], "p_time", "mean P(true cell)")):
            for n in names:
                c = curves[n]
                plots.plot_band(ax, c.steps, getattr(c, key), n, style=styles[n],
                                xlabel="step", ylabel=lab)
            ax.set_ylim(-0.02, 1.02)
        plots.set_title(axes[0, 0], "Converged against time")
        plots.set_title(axes[0, 1], "P(true cell) against time")
        plots.save_figure(fig, out / "figures" / "separation_time")
        fig, axes = plots.new_figure(1, 2, width=5.6, height=4.2)
        for ax, key, lab in ((axes[0, 0], "frac_sight", "fraction with P(true cell) > "
                              f"{P_CONVERGED:g}"),
                             (axes[0, 1], "p_sight", "mean P(true cell)")):
            for n in names:
                c = curves[n]
                plots.plot_band(ax, c.k, getattr(c, key), n, style=styles[n],
                                xlabel="sightings of the component (log scale)", ylabel=lab)
            ax.set_xscale("log")
            ax.set_ylim(-0.02, 1.02)
        plots.set_title(axes[0, 0], "Converged against sightings")
        plots.set_title(axes[0, 1], "P(true cell) against sightings")
        plots.save_figure(fig, out / "figures" / "separation_sightings")
        lines += ["**Convergence against time** (median over runs, 10-90 % band)", "",
                  "![separation against time](figures/separation_time.png)", "",
                  "**Convergence against the number of sightings** (median over runs, "
                  "10-90 % band)", "",
                  "![separation against sightings](figures/separation_sightings.png)", ""]
    return lines
