"""The harness's experiments (``splam compare``, ``scale``, ``paper``, ``main``,
``anchors``): which runs each consists of, as lists of :class:`compare.core.specs.RunSpec`,
and the report sections of the paper reproduction and the anchor sweep.

No argument parsing here: :mod:`compare.cli.harness` turns command lines into calls of
these functions, :func:`compare.run.sweep.run_sweep` runs the specs and
:func:`compare.report.report.write_report` reports them (with these sections).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from compare.core import evaluate as E
from compare.core import metrics as M
from compare.core.evaluate import REFERENCE_METHOD, solution_map
from compare.core.record import RunRecord
from compare.core.specs import DatasetSpec, RunSpec
from compare.data.datasets import choose_anchors, sighting_counts
from compare.data.scenarios import SCENARIOS, build_dataset, resolve_source
from compare.report import plots
from compare.report.tables import fmt_value, md_table

__all__ = ["compare_specs", "paper_specs", "scaling_specs", "MainPart", "main_parts",
           "MAIN_COMPARE", "MAIN_SCALE", "MAIN_QUICK", "PAPER_ESTIMATORS", "reference_spec",
           "MAIN_SCALE_JOINT", "REFERENCE_LABEL", "ANCHOR_METHODS", "ANCHOR_COUNTS", "AnchorSet",
           "anchor_sets", "anchor_sweep_specs", "dial_label", "dial_specs", "PAPER_LABELS",
           "paper_sections", "anchor_sweep_section"]

#: The hybrid estimators ``splam paper --estimator`` offers.
PAPER_ESTIMATORS = ("E1", "E2", "E2_printed", "E2_lsq")


def compare_specs(scenario: str, methods: Sequence[str], seeds: Sequence[int], *,
                  steps: int | None = None, anchors: Sequence[int] | None = None,
                  params: Mapping[str, Any] | None = None,
                  method_config: Mapping[str, Mapping[str, Any]] | None = None,
                  record_every: int | None = None) -> list[RunSpec]:
    """Run specs of a head-to-head comparison: every method x dataset x seed.

    Parameters
    ----------
    scenario : str
        A name of :data:`compare.data.scenarios.SCENARIOS` (``paper``, ``scaling``,
        ``victoria``, ``plaza1``, ``plaza2``), a saved ``.npz`` file or
        ``package.module:function`` (a dataset factory).
    methods : sequence of str
        Method names (:data:`compare.core.methods.METHODS`) or ``package.module:Class``.
    seeds : sequence of int
        One dataset per seed (its Monte Carlo runs); the mapper gets the same seed.
    steps : int, optional
        Number of steps: the simulators generate that many, other data are cut.
    anchors : sequence of int, optional
        One dataset per number of anchors K (scenarios with an anchor-count
        parameter only: ``paper``, ``scaling``, ``victoria``).
    params : mapping, optional
        Dataset parameters (typed; see :func:`compare.data.scenarios.coerce_dataset_params`).
    method_config : mapping of method to dict, optional
        Config overrides per method (nested dicts, see :func:`compare.data.configs.coerce_config`).
    record_every : int, optional
        Checkpoint interval of the landmark estimates.

    Returns
    -------
    list of RunSpec
        Dataset-major: every method on the first dataset, then the next.

    Raises
    ------
    ValueError
        ``anchors`` for a scenario without an anchor-count parameter.
    """
    sc = resolve_source(scenario)
    params = dict(params or {})
    method_config = method_config or {}
    if anchors and sc.anchors_param is None:
        with_k = [n for n, s in SCENARIOS.items() if s.anchors_param is not None]
        raise ValueError(f"--anchors only applies to scenarios with an anchor-count parameter "
                         f"({', '.join(with_k)}), not {scenario!r}")
    datasets: list[DatasetSpec] = []
    for seed in seeds:
        counts: list[int | None] = list(anchors) if anchors else [None]
        for k in counts:
            p = dict(params)
            if k is not None and sc.anchors_param is not None:  # checked above
                p[sc.anchors_param] = int(k)
            cut = steps
            if steps is not None and sc.steps_param is not None:
                p[sc.steps_param] = int(steps)
                cut = None
            datasets.append(DatasetSpec.make(scenario, seed=seed, steps=cut, **p))
    out = [RunSpec(method=m, dataset=d, seed=d.seed, config=tuple(method_config.get(m, {}).items()),
                   record_every=record_every)
           for d in datasets for m in methods]
    if not sc.ground_truth and REFERENCE_METHOD not in methods:
        out += [reference_spec(d) for d in datasets]
    return out


#: Display name of the reference run added to comparisons on data without ground truth.
REFERENCE_LABEL = "reference (batch LM from iSAM2)"


def reference_spec(dataset: DatasetSpec) -> RunSpec:
    """The reference run of a dataset without ground truth: batch Levenberg-Marquardt
    initialised from iSAM2, without marginals (it is used only if it converges, see
    :func:`compare.core.evaluate.choose_references`)."""
    return RunSpec(method=REFERENCE_METHOD, dataset=dataset, seed=dataset.seed,
                   label=REFERENCE_LABEL,
                   config=(("init", "isam2"), ("pose_covariance", False),
                           ("landmark_covariance", False)))


def paper_specs(seeds: Sequence[int], *, anchors: Sequence[int] = (1, 3),
                steps: int | None = None, estimator: str = "E1",
                baselines: Sequence[str] = (), record_every: int | None = None
                ) -> list[RunSpec]:
    """Run specs of ``splam paper``: the hybrid mapper without and with the reliable-sensor
    gate (the paper's Figs. 1 and 2) on the paper scenario for each K, plus optional
    baselines on the same data.

    Parameters
    ----------
    seeds : sequence of int
    anchors : sequence of int
        Numbers of anchors K (1: the paper; 3: the observable variant).
    steps : int, optional
        Number of steps (default: the scenario's 4 laps).
    estimator : str
        The hybrid's estimator, one of :data:`PAPER_ESTIMATORS`.
    baselines : sequence of str
        Other methods run on the same data.
    record_every : int, optional
        Checkpoint interval.
    """
    out = []
    for seed in seeds:
        for k in anchors:
            p: dict[str, Any] = {"n_anchors": int(k)}
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("paper", seed=seed, **p)
            for gate in (False, True):
                out.append(RunSpec("hybrid", ds, seed=seed, label=PAPER_LABELS[gate],
                                   config=(("estimator", {"gate": gate, "estimator": estimator}),),
                                   record_every=record_every))
            out.extend(RunSpec(m, ds, seed=seed, record_every=record_every)
                       for m in baselines)
    return out


# ============================================================================ the main job
#: The main job's comparison (a few minutes on 2 cores with every method).
MAIN_COMPARE: dict[str, Any] = {"anchors": [1, 3], "seeds": 2}
#: The main job's scaling sweep: the coverage family (constant density in a growing square,
#: anchors known a priori, a lawnmower that sees every landmark), whole runs, M = 100 to
#: 10,000, one seed. Its methods (when ``splam main`` is not given ``--methods``) are the
#: hybrid and the three full-Bayesian mappers that run online at these sizes; each run of
#: a baseline gets ``budget`` seconds, the hybrid ``method_budgets["hybrid"]`` (its whole
#: 10,000 run must fit), and a method stopped by its budget at a size (or projected past
#: it from two smaller sizes) is skipped at the larger ones (:func:`compare.run.sweep.run_sweep`).
MAIN_SCALE: dict[str, Any] = {"family": "coverage", "sizes": [100, 300, 1000, 3000, 10000],
                              "seeds": 1, "steps": None, "budget": 90.0,
                              "method_budgets": {"hybrid": 600.0},
                              "methods": ["hybrid", "ekf_slam", "isam2", "fastslam"]}
#: The main job's joint-anchor sweep (design 2.12): the coverage family with a few anchors
#: (a lattice at 24 m = 4 sensor ranges, K/M about 4%) estimated jointly with the pose (the
#: paper's own setting: no landmark known a priori), where maps are compared after one
#: SE(2) alignment. The paper's hybrid beside ``hybrid_online`` (online anchors, relative
#: pose covariance) at four online-anchor spacings (the dial: 0.5, 1, 2 and 4 sensor
#: ranges; at 4 it adds almost none to the lattice) and the full-Bayesian online mappers
#: (for which the dataset's anchors are landmarks like the others); M = 100 to 1,000.
MAIN_SCALE_JOINT: dict[str, Any] = {"family": "coverage", "sizes": [100, 300, 1000],
                                    "seeds": 1, "steps": None, "budget": 90.0,
                                    "method_budgets": {},
                                    "params": {"anchors_known": False,
                                               "anchor_spacing": 24.0},
                                    "methods": ["hybrid", "hybrid_online", "ekf_slam",
                                                "isam2"],
                                    "dial": [0.5, 2.0, 4.0]}
def dial_label(spacing: float) -> str:
    """``"hybrid_online 0.5R"`` for online anchors half a sensor range apart (the label of a
    dial variant; the default spacing, 1 R, is the plain ``hybrid_online`` rows)."""
    return f"hybrid_online {spacing:g}R"


def dial_specs(base: Sequence[RunSpec], spacings: Sequence[float]) -> list[RunSpec]:
    """The dial (design 2.12): ``hybrid_online`` at each online-anchor spacing (sensor
    ranges) on the datasets of ``base``'s ``hybrid_online`` runs, labelled by
    :func:`dial_label`: how much of the map is Bayesian against accuracy and cost."""
    out = []
    for r in base:
        if r.method != "hybrid_online":
            continue
        for sp in spacings:
            cfg = {**dict(r.config), "discretisation": {
                **dict(dict(r.config).get("discretisation", {})),
                "online_anchor_spacing": float(sp)}}
            out.append(RunSpec(method=r.method, dataset=r.dataset, seed=r.seed,
                               config=tuple(cfg.items()), label=dial_label(sp)))
    return out
#: ``splam main --quick``: a much smaller configuration (smoke test).
MAIN_QUICK: dict[str, Any] = {"compare_steps": 150, "anchors": [3], "seeds": 1,
                              "sizes": [50, 100], "scale_steps": 60, "budget": 20.0,
                              "method_budgets": {}}


@dataclass(frozen=True)
class MainPart:
    """One sweep of the main job.

    Attributes
    ----------
    name : str
        ``"compare"`` or ``"scale"``: also the sub-folder of the results.
    title : str
        The report's title.
    specs : list of RunSpec
    settings : dict
        What defines the part (recorded in ``results.json``).
    budget : float or None
        Per-run time budget of the sweep.
    method_budgets : dict of str to float
        Per-run budgets of some methods in place of ``budget``.
    """

    name: str
    title: str
    specs: list[RunSpec] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    budget: float | None = None
    method_budgets: dict[str, float] = field(default_factory=dict)


def main_parts(methods: Sequence[str], *, quick: bool = False,
               scale_methods: Sequence[str] | None = None) -> list[MainPart]:
    """The main job: the paper-scenario comparison and a coverage-family scaling sweep.

    Parameters
    ----------
    methods : sequence of str
        Methods of the comparison (and of the scaling sweep without ``scale_methods``).
    quick : bool
        :data:`MAIN_QUICK` instead of :data:`MAIN_COMPARE` / :data:`MAIN_SCALE`.
    scale_methods : sequence of str, optional
        Methods of the scaling sweep (``splam main`` without ``--methods``: those of
        ``MAIN_SCALE["methods"]`` that are available).

    Returns
    -------
    list of MainPart
        ``compare``, ``scale`` and ``scale_joint`` (:data:`MAIN_SCALE_JOINT`).
    """
    methods = list(methods)
    q = MAIN_QUICK if quick else None
    cmp_settings = dict(q or MAIN_COMPARE)
    seeds = list(range(q["seeds"] if q else MAIN_COMPARE["seeds"]))
    specs = compare_specs("paper", methods, seeds, steps=q["compare_steps"] if q else None,
                          anchors=q["anchors"] if q else MAIN_COMPARE["anchors"])
    parts = [MainPart("compare", "splam main: paper scenario", specs,
                      {"part": "compare", "methods": methods, **cmp_settings})]
    sc = dict(MAIN_SCALE)
    sc["methods"] = list(methods if scale_methods is None else scale_methods)
    if q:
        sc.update(sizes=q["sizes"], seeds=q["seeds"], steps=q["scale_steps"], budget=q["budget"],
                  method_budgets=q["method_budgets"])
    budgets = {m: float(b) for m, b in sc["method_budgets"].items() if m in sc["methods"]}
    sc["method_budgets"] = budgets
    specs = scaling_specs(sc["methods"], sc["family"], sc["sizes"], list(range(sc["seeds"])),
                          steps=sc["steps"],
                          overrides={k: sc[k] for k in ("side",) if k in sc})
    parts.append(MainPart("scale", f"splam main: scaling family {sc['family']}", specs,
                          {"part": "scale", **sc}, budget=sc["budget"],
                          method_budgets=budgets))
    sj = dict(MAIN_SCALE_JOINT)
    # the methods given (``--methods``), else those of MAIN_SCALE_JOINT that are available
    sj["methods"] = (list(methods) if scale_methods is None
                     else [m for m in MAIN_SCALE_JOINT["methods"] if m in methods])
    if q:
        sj.update(sizes=q["sizes"], seeds=q["seeds"], steps=q["scale_steps"],
                  budget=q["budget"])
    specs = scaling_specs(sj["methods"], sj["family"], sj["sizes"], list(range(sj["seeds"])),
                          steps=sj["steps"], overrides=dict(sj["params"]))
    specs += dial_specs(specs, [] if q else sj["dial"])
    parts.append(MainPart("scale_joint", f"splam main: scaling family {sj['family']}, "
                          "anchors estimated jointly", specs, {"part": "scale_joint", **sj},
                          budget=sj["budget"], method_budgets={}))
    return parts


# ============================================================================ anchor sweep
#: Methods of ``splam anchors`` by default: the hybrid beside the full-Bayesian filter and
#: smoother, all given the same a-priori anchors.
ANCHOR_METHODS: tuple[str, ...] = ("hybrid", "hybrid_online", "ekf_slam", "isam2")
#: Numbers of anchors of ``splam anchors`` by default.
ANCHOR_COUNTS: tuple[int, ...] = (4, 8, 16, 32)


@dataclass(frozen=True)
class AnchorSet:
    """One member of an anchor sweep: K a-priori anchors chosen from the reference map.

    Attributes
    ----------
    n_anchors : int
    ids : tuple of int
        The chosen landmark ids.
    min_spacing : float
        Smallest distance between two chosen anchors (m).
    n_candidates : int
        Landmarks of the reference map that could be chosen (sighted often enough).
    dataset : DatasetSpec
        The base recipe with these anchors known a priori at their reference positions
        (``known``), or the base recipe itself, whose own anchors are estimated jointly.
    known : bool
        Whether the anchors are known a priori (False: the dataset's own anchors, estimated
        jointly with the pose, the paper's setting; design 2.12).
    """

    n_anchors: int
    ids: tuple[int, ...]
    min_spacing: float
    n_candidates: int
    dataset: DatasetSpec
    known: bool = True

    @property
    def label(self) -> str:
        """``"8"`` for 8 known anchors, ``"4 joint"`` for 4 jointly estimated."""
        return f"{self.n_anchors}" if self.known else f"{self.n_anchors} joint"


def anchor_sets(base: DatasetSpec, reference: Any, counts: Sequence[int], *,
                min_sightings: int = 5, joint: bool = True) -> list[AnchorSet]:
    """A-priori anchor sets of increasing size chosen from a converged reference map.

    Anchors are the reference solution's landmarks (its map and its anchors,
    :func:`compare.core.evaluate.solution_map`) picked by
    farthest-point sampling among those sighted at least ``min_sightings`` times
    (:func:`compare.data.datasets.choose_anchors`); each set is handed to the dataset as beacons
    known a priori at their reference positions (``anchor_ids`` / ``anchor_positions``).

    Parameters
    ----------
    base : DatasetSpec
        A recipe whose loader takes ``anchor_ids`` and ``anchor_positions`` (``victoria``).
    reference : RunRecord
        The converged reference run on ``base``.
    counts : sequence of int
        Numbers of anchors K.
    min_sightings : int
        Candidates are sighted at least this often.
    joint : bool
        Put first the base recipe itself, its own anchors estimated jointly (the paper's
        setting; on Victoria Park the 4 trees the loader picks), when it has anchors and
        does not give their positions.

    Raises
    ------
    ValueError
        A count the reference map cannot supply, or a reference without a map.
    """
    ref = solution_map(reference)
    if ref is None or not len(ref):
        raise ValueError("the reference run has no landmark estimates")
    built = build_dataset(base.source, base.seed, base.param_dict, base.steps)
    ids, cnt = sighting_counts(built)
    ref_ids, ref_xy = ref.ids, ref.mean
    pos = np.minimum(np.searchsorted(ids, ref_ids), max(len(ids) - 1, 0))
    hit = (len(ids) > 0) & (ids[pos] == ref_ids)
    sightings = np.where(hit, cnt[pos], 0).astype(np.int64)
    n_cand = int(np.count_nonzero(sightings >= min_sightings))
    params = {k: v for k, v in base.param_dict.items() if k not in ("anchor_ids",
                                                                    "anchor_positions")}
    out = []
    if joint and len(built.anchor_ids) and built.anchor_positions is None:
        a_ids = np.asarray(built.anchor_ids, dtype=np.int64)
        j = np.searchsorted(ref_ids, a_ids)
        ok = (j < len(ref_ids)) & (ref_ids[np.minimum(j, len(ref_ids) - 1)] == a_ids)
        a_xy = ref_xy[j[ok]]
        d = np.hypot(*(a_xy[:, None, :] - a_xy[None, :, :]).transpose(2, 0, 1))
        spacing = float(d[~np.eye(len(a_xy), dtype=bool)].min()) if len(a_xy) > 1 else np.inf
        out.append(AnchorSet(len(a_ids), tuple(int(i) for i in a_ids), spacing, n_cand, base,
                             known=False))
    for k in sorted({int(c) for c in counts}):
        a_ids, a_xy = choose_anchors(ref_ids, ref_xy, sightings, n_anchors=k,
                                     min_sightings=min_sightings)
        d = np.hypot(*(a_xy[:, None, :] - a_xy[None, :, :]).transpose(2, 0, 1))
        spacing = float(d[~np.eye(len(a_xy), dtype=bool)].min()) if len(a_xy) > 1 else np.inf
        ds = DatasetSpec.make(base.source, seed=base.seed, steps=base.steps, **params,
                              anchor_ids=[int(i) for i in a_ids],
                              anchor_positions=[[float(x), float(y)] for x, y in a_xy])
        out.append(AnchorSet(k, tuple(int(i) for i in a_ids), spacing, n_cand, ds))
    return out


def anchor_sweep_specs(sets: Sequence[AnchorSet], methods: Sequence[str], *,
                       method_config: Mapping[str, Mapping[str, Any]] | None = None
                       ) -> list[RunSpec]:
    """Every method on every anchor set (the same anchors for every method)."""
    mc = method_config or {}
    return [RunSpec(m, a.dataset, seed=a.dataset.seed, config=tuple(mc.get(m, {}).items()))
            for a in sets for m in methods]


def scaling_specs(methods: Sequence[str], family: str, sizes: Sequence[int],
                  seeds: Sequence[int], *, steps: int | None = None,
                  overrides: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Run specs of a scaling sweep: every method x size x seed (same data per size and seed)."""
    out: list[RunSpec] = []
    for size in sorted(int(s) for s in sizes):
        for seed in seeds:
            p = dict(overrides or {})
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("scaling", seed=seed, family=family, size=size, **p)
            out.extend(RunSpec(method=m, dataset=ds, seed=seed) for m in methods)
    return out


# ============================================================================ report sections
#: Display names of the two hybrid runs of ``splam paper`` (the paper's Figs. 1 and 2).
PAPER_LABELS = {False: "hybrid, no gate (Fig. 1)", True: "hybrid, gate (Fig. 2)"}


def _conv_text(steps: np.ndarray, seen: np.ndarray) -> str:
    done = steps[(steps >= 0) & seen]
    n_seen = int(seen.sum())
    if not len(done):
        return f"none of {n_seen} seen landmarks converged"
    return (f"{len(done)} of {n_seen} seen landmarks converged (median step "
            f"{int(np.median(done))}, last {int(done.max())})")


def paper_sections(out_dir: str | Path, results: Sequence[RunRecord]) -> list[str]:
    """The paper's section 3 figures and caption-level summaries (``splam paper``).

    For every dataset recipe (K = 1 and K = 3 anchors) and both hybrid runs
    (reliable-sensor gate off: Fig. 1; on: Fig. 2): (a) the map with the true and
    estimated trajectories, the landmarks and their estimates, (b) each landmark's
    error over time, (c) its probability on the true cell over time; a summary of
    which landmarks converged and when; the gate's acceptance counts; and the
    observability diagnostic (pose uncertainty growth, warnings).
    """

    out = Path(out_dir)
    lines = ["## The paper's section 3 (Figs. 1 and 2)", ""]
    groups: dict[str, dict[bool, RunRecord]] = {}
    labels = {v: k for k, v in PAPER_LABELS.items()}
    for r in sorted(_ok(results), key=lambda r: r.spec.seed, reverse=True):
        if r.spec.display in labels:
            groups.setdefault(E.dataset_group(r), {})[labels[r.spec.display]] = r
    if not groups:
        return lines + ["No successful hybrid run: see the failures below.", ""]
    obs_series: dict[str, tuple] = {}
    for dkey, by_gate in groups.items():
        any_r = next(iter(by_gate.values()))
        ds = any_r.dataset
        # a finished run records its dataset; the paper scenario is simulated (truth)
        assert ds is not None and ds.truth_ids is not None and ds.truth_xy is not None
        label = any_r.spec.dataset.label()
        K = len(ds.anchor_ids)
        lines += [f"### {label}: K = {K} anchor(s), seed {any_r.spec.seed}", ""]
        truth_xy = ds.truth_xy
        anchors = None if truth_xy is None else truth_xy[np.isin(ds.truth_ids, ds.anchor_ids)]
        rows: dict[int, list[str]] = {}
        for gate in (False, True):
            gr = by_gate.get(gate)
            if gr is None:
                continue
            fig_no = 2 if gate else 1
            f, c = gr.final, gr.checkpoints
            assert f is not None and gr.trajectory is not None  # a finished run's record
            fig, axes = plots.new_figure(1, 3, width=4.8, height=4.4)
            plots.plot_map(axes[0, 0], truth=truth_xy, true_path=ds.true_poses,
                           path=gr.trajectory.final, estimate=f.mean, argmax=f.argmax,
                           anchors=anchors, grid=ds.grid, colour="C0", label="hybrid")
            axes[0, 0].legend(fontsize="x-small", loc="upper right")
            plots.set_title(axes[0, 0], "(a) map, trajectory, landmarks")
            if c is not None and c.error is not None:
                plots.plot_convergence(axes[0, 1], c.steps, c.error,
                                       threshold=c.error_threshold, ids=c.ids, logy=True,
                                       ylabel="landmark error (m)")
            plots.set_title(axes[0, 1], "(b) landmark error over time")
            if c is not None and c.p_true is not None:
                plots.plot_convergence(axes[0, 2], c.steps, c.p_true, threshold=c.p_threshold,
                                       ids=c.ids, ylabel="P(true cell)")
            plots.set_title(axes[0, 2], "(c) probability of the true cell")
            fig.suptitle(f"Fig. {fig_no}: {'with' if gate else 'without'} the reliable-sensor "
                         f"gate, K = {K}")
            stem = f"paper_fig{fig_no}__{dkey}"
            plots.save_figure(fig, out / "figures" / stem)
            ids = c.ids if c is not None else np.zeros(0, dtype=np.int64)
            seen = np.isin(ids, f.ids)
            conv = c.conv_step if c is not None else np.full(len(ids), -1)
            convp = c.conv_p_step if c is not None and c.conv_p_step is not None \
                else np.full(len(ids), -1)
            st = gr.stats
            acc, rej = st.get("updates_accepted", float("nan")), \
                st.get("updates_rejected_gate", float("nan"))
            m = gr.metrics
            lines += [f"**Fig. {fig_no} ({'with' if gate else 'without'} the gate), K = {K}.** "
                      f"Error below {m.get('error_threshold', c.error_threshold if c else 0):.3g}"
                      f" m for good: {_conv_text(conv, seen)}. P(true cell) above "
                      f"{c.p_threshold if c else 0.5:g} for good: {_conv_text(convp, seen)}. "
                      f"Final landmark RMSE {fmt_value(m.get('lm_rmse'), '.3g')} m, argmax RMSE "
                      f"{fmt_value(m.get('lm_argmax_rmse'), '.3g')} m, mean P(true cell) "
                      f"{fmt_value(m.get('p_true_cell_mean'), '.2f')}; pose ATE "
                      f"{fmt_value(m.get('ate_rmse'), '.3g')} m. Updates accepted "
                      f"{fmt_value(acc, '.0f')}, rejected by the gate {fmt_value(rej, '.0f')}.", "",
                      f"![Fig. {fig_no}, K = {K}](figures/{stem}.png)", ""]
            i, j = M.match_ids(f.ids, ds.truth_ids)
            err = M.landmark_errors(f.mean[i], ds.truth_xy[j])
            fin = dict(zip(f.ids[i].tolist(), err.tolist(), strict=True))
            finp: dict[int, float] = {}
            if f.cells is not None:
                truth_all = np.full((len(f), 2), np.nan)
                truth_all[i] = ds.truth_xy[j]
                finp = dict(zip(f.ids.tolist(),
                                M.prob_true_cell(f.cells, truth_all).tolist(), strict=True))
            for k, lid in enumerate(ids.tolist()):
                row = rows.setdefault(lid, [str(lid)] + ["-"] * 8)
                o = 0 if not gate else 4
                row[1 + o] = ("not seen" if not seen[k] else
                              str(int(conv[k])) if conv[k] >= 0 else "never")
                row[2 + o] = ("-" if not seen[k] else
                              str(int(convp[k])) if convp[k] >= 0 else "never")
                row[3 + o] = fmt_value(fin.get(lid), ".3g")
                row[4 + o] = fmt_value(finp.get(lid), ".2f")
            tr = gr.trajectory
            if tr is not None and tr.cov is not None and gate:
                std = np.sqrt(np.maximum(tr.cov[:, 0, 0] + tr.cov[:, 1, 1], 0.0))
                obs_series[f"K = {K}"] = (tr.cov_steps, std)
        if rows:
            lines.append(md_table(
                ["landmark", "no gate: conv. step", "no gate: P-conv. step",
                 "no gate: error (m)", "no gate: P(true)", "gate: conv. step",
                 "gate: P-conv. step", "gate: error (m)", "gate: P(true)"],
                [rows[k] for k in sorted(rows)]))
        rg = by_gate.get(True) or by_gate[False]  # the gated run if any
        obs = {k[len("observability_"):]: v for k, v in rg.stats.items()
               if k.startswith("observability_")}
        diag = rg.diagnostics.warnings
        lines += [f"Observability, K = {K}: "
                  + (", ".join(f"{k} = {fmt_value(v, '.3g')}" for k, v in obs.items()) or
                     "no diagnostic reported") + "."
                  + (" Warnings: " + "; ".join(diag) if diag else " No warning."), ""]
    if obs_series:
        fig, axes = plots.new_figure(1, 1, width=6.0, height=4.0)
        plots.plot_series(axes[0, 0], obs_series,
                          ylabel="sqrt(trace of position covariance) (m)", xlabel="step",
                          logy=True)
        plots.set_title(axes[0, 0], "Pose uncertainty of the anchor EKF (observability)")
        plots.save_figure(fig, out / "figures" / "paper_observability")
        lines += ["**Observability: position uncertainty of the anchor EKF over time for each "
                  "K** (with one range-bearing anchor, rotation of the trajectory about it is "
                  "unobservable).", "",
                  "![observability](figures/paper_observability.png)", ""]
    return lines


# ============================================================================ anchor sweep
def anchor_sweep_section(out_dir: str | Path, results: Sequence[RunRecord], sets: Sequence[Any],
                         reference: RunRecord, *, figures: bool = True) -> list[str]:
    """Accuracy against anchor density (``splam anchors``): one row per K and method.

    ``sets`` are :class:`AnchorSet`; every run's ``ref_*`` metrics must already be against
    ``reference`` (:func:`compare.run.results.write_aggregates` with ``reference``).
    """

    out = Path(out_dir)
    n_ref = len(reference.final) if reference.final is not None else 0
    st = reference.stats
    lines = ["## Accuracy against the number of a-priori anchors", "",
             f"Anchors are trees of the converged reference map (`{reference.spec.display}`: "
             f"Levenberg-Marquardt converged in {st.get('lm_iterations', math.nan):.0f} "
             f"iterations, error {st.get('lm_final_error', math.nan):.6g}; {n_ref} trees), "
             f"picked by farthest-point sampling among the "
             f"{sets[0].n_candidates if sets else 0} trees sighted often enough, and handed "
             f"to every method as beacons known a priori at their reference positions. "
             f"Errors are against the reference after an SE(2) alignment of each trajectory "
             f"onto it; anchors are excluded from the landmark errors.", ""]
    if any(not a.known for a in sets):
        lines += ["Rows \"K joint\" are the dataset's own anchors estimated jointly with the "
                  "pose (the paper's setting, no tree known a priori): every method starts "
                  "from the same few anchors and the frame is fixed only by the prior on the "
                  "first pose.", ""]
    by: dict[tuple[str, str], RunRecord] = {}
    for a in sets:
        for r in results:
            if r.spec.dataset == a.dataset:
                by[(a.label, r.spec.display)] = r
    methods = list(dict.fromkeys(r.spec.display for r in results))
    body = []
    for a in sets:
        for m in methods:
            rec = by.get((a.label, m))
            if rec is None:
                continue
            mt = rec.metrics
            body.append([a.label, fmt_value(a.min_spacing, ".0f"),
                         fmt_value(a.n_anchors / n_ref if n_ref else math.nan, ".2f"), m,
                         rec.status,
                         fmt_value(mt.get("ref_lm_rmse"), ".3g"), fmt_value(mt.get("ref_lm_median"),
                                                                    ".3g"),
                         fmt_value(mt.get("ref_ate_rmse_se2"), ".3g"),
                         fmt_value(mt.get("cpu_step_median_us"), ".4g"),
                         fmt_value(mt.get("gate_rejected_frac"), ".2f")])
    lines.append(md_table(["K", "min anchor spacing (m)", "K / trees", "method", "status",
                            "lm RMSE vs reference (m)", "lm median vs reference (m)",
                            "ATE vs reference (m)", "step median, CPU (us)",
                            "gate rejected (fraction)"], body))
    if figures and body:
        fig, axes = plots.new_figure(1, 2, width=5.6, height=4.2)
        for ax, key, lab in ((axes[0, 0], "ref_lm_rmse", "landmark RMSE vs reference (m)"),
                             (axes[0, 1], "ref_ate_rmse_se2", "ATE vs reference (m)")):
            data = {m: (np.array([a.n_anchors for a in sets
                                  if a.known and (a.label, m) in by]),
                        np.array([by[(a.label, m)].metrics.get(key, np.nan)
                                  for a in sets if a.known and (a.label, m) in by]))
                    for m in methods}
            plots.plot_anchor_sweep(ax, data, ylabel=lab, logy=True)
        plots.set_title(axes[0, 0], "Landmarks")
        plots.set_title(axes[0, 1], "Trajectory")
        plots.save_figure(fig, out / "figures" / "anchor_sweep")
        lines += ["**Accuracy against the number of a-priori anchors K**", "",
                  "![anchor sweep](figures/anchor_sweep.png)", ""]
    return lines


def _ok(results: Sequence[RunRecord]) -> list[RunRecord]:
    return [r for r in results if r.ok]
