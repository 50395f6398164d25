"""Experiment definitions: which runs a comparison, the paper reproduction and the main
job consist of, as lists of :class:`compare.harness.RunSpec`.

No argument parsing and no I/O here: :mod:`compare.cli_harness` turns command
lines into calls of these functions, :func:`compare.harness.run_sweep` runs the
specs and :func:`compare.report.write_report` reports them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from compare.evaluate import REFERENCE_METHOD, solution_map
from compare.harness import DatasetSpec, RunSpec, scaling_specs
from compare.scenarios import SCENARIOS, resolve_source

__all__ = ["compare_specs", "paper_specs", "scaling_specs", "MainPart", "main_parts",
           "MAIN_COMPARE", "MAIN_SCALE", "MAIN_QUICK", "PAPER_ESTIMATORS", "reference_spec",
           "MAIN_SCALE_JOINT", "REFERENCE_LABEL", "ANCHOR_METHODS", "ANCHOR_COUNTS", "AnchorSet",
           "anchor_sets", "anchor_sweep_specs", "dial_label", "dial_specs"]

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
        A name of :data:`compare.scenarios.SCENARIOS` (``paper``, ``scaling``,
        ``victoria``, ``plaza1``, ``plaza2``), a saved ``.npz`` file or
        ``package.module:function`` (a dataset factory).
    methods : sequence of str
        Method names (:data:`compare.methods.METHODS`) or ``package.module:Class``.
    seeds : sequence of int
        One dataset per seed (its Monte Carlo runs); the mapper gets the same seed.
    steps : int, optional
        Number of steps: the simulators generate that many, other data are cut.
    anchors : sequence of int, optional
        One dataset per number of anchors K (scenarios with an anchor-count
        parameter only: ``paper``, ``scaling``, ``victoria``).
    params : mapping, optional
        Dataset parameters (typed; see :func:`compare.scenarios.coerce_dataset_params`).
    method_config : mapping of method to dict, optional
        Config overrides per method (nested dicts, see :func:`compare.configs.coerce_config`).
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
        for k in (anchors or [None]):
            p = dict(params)
            if k is not None:
                p[sc.anchors_param] = int(k)
            cut = steps
            if steps is not None and sc.steps_param is not None:
                p[sc.steps_param] = int(steps)
                cut = None
            datasets.append(DatasetSpec.make(scenario, seed=seed, steps=cut, **p))
    out = [RunSpec(method=m, dataset=d, seed=d.seed, config=dict(method_config.get(m, {})),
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
    :func:`compare.evaluate.choose_references`)."""
    return RunSpec(method=REFERENCE_METHOD, dataset=dataset, seed=dataset.seed,
                   label=REFERENCE_LABEL,
                   config={"init": "isam2", "pose_covariance": False,
                           "landmark_covariance": False})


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
    from compare.report import PAPER_LABELS

    out = []
    for seed in seeds:
        for k in anchors:
            p: dict[str, Any] = {"n_anchors": int(k)}
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("paper", seed=seed, **p)
            for gate in (False, True):
                out.append(RunSpec("hybrid", ds, seed=seed, label=PAPER_LABELS[gate],
                                   config={"estimator": {"gate": gate, "estimator": estimator}},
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
#: it from two smaller sizes) is skipped at the larger ones (:func:`compare.sweep.run_sweep`).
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
            out.append(RunSpec(method=r.method, dataset=r.dataset, seed=r.seed, config=cfg,
                               label=dial_label(sp)))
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
    :func:`compare.evaluate.solution_map`) picked by
    farthest-point sampling among those sighted at least ``min_sightings`` times
    (:func:`compare.datasets.choose_anchors`); each set is handed to the dataset as beacons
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
    from compare.datasets import choose_anchors, sighting_counts

    ref = solution_map(reference)
    if ref is None or not len(ref):
        raise ValueError("the reference run has no landmark estimates")
    built = base.build()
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
    return [RunSpec(m, a.dataset, seed=a.dataset.seed, config=dict(mc.get(m, {})))
            for a in sets for m in methods]
