"""The separation-principle experiment: policy interface, closed loop, replay, analysis, CLI."""

from __future__ import annotations

import gc
import math
import types

import numpy as np
import pytest

from compare.core.metrics import prob_true_cell
from compare.core.specs import DatasetSpec
from compare.data import policies as P
from compare.data.simulate import arc_increment
from compare.experiments import separation as S
from compare.experiments.separation import (
    FACTORY,
    _per_sighting,
    separation_specs,
    sightings,
)
from compare.run.closedloop import ClosedLoopRun, closed_loop_dataset, run_closed_loop
from compare.run.runner import run_method
from hybrid.contract import Mapper
from hybrid.data import Dataset

SHORT = 60


def _final_p_true(run: ClosedLoopRun) -> np.ndarray:
    """Final P(true cell) of every mapped landmark (0 for one never seen)."""
    ds = run.dataset
    mapped = ds.landmark_ids[~np.isin(ds.landmark_ids, ds.anchor_ids)]
    p = np.zeros(len(mapped))
    f = run.final
    got = prob_true_cell(f.cells, ds.true_landmark(f.ids))
    p[np.searchsorted(mapped, f.ids)] = got
    return p


# ============================================================================ the interface
def _reachable(*roots: object, limit: int = 200_000) -> list[object]:
    """Every object reachable from ``roots`` through references, not through code
    (modules, classes, functions: the policy's own program, not data handed to it)."""
    skip = (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType,
            types.MethodType, types.CodeType, types.FrameType)
    seen: dict[int, object] = {}
    stack = list(roots)
    while stack and len(seen) < limit:
        o = stack.pop()
        if id(o) in seen or isinstance(o, skip):
            continue
        seen[id(o)] = o
        stack.extend(gc.get_referents(o))
    assert len(seen) < limit, "walk did not finish"
    return list(seen.values())


class _SpyPolicy(P.CirclePolicy):
    """The circle policy, recording what it could reach at each call."""

    name = "spy"
    found: list[list[object]] = []

    def control(self, view, t):
        if t in (0, 5, SHORT - 1):
            type(self).found.append([o.copy() if isinstance(o, np.ndarray) else o
                                     for o in _reachable(self, view)])
        return super().control(view, t)


def test_policy_cannot_reach_the_truth(monkeypatch):
    monkeypatch.setitem(P.POLICIES, "spy", _SpyPolicy)
    _SpyPolicy.found = []
    run = run_closed_loop(np.random.default_rng(4), policy="spy", n_steps=SHORT)
    ds = run.dataset
    mapped = ~np.isin(ds.landmark_ids, ds.anchor_ids)
    true_lm = ds.true_landmarks[mapped]
    assert len(_SpyPolicy.found) == 3
    for objs in _SpyPolicy.found:
        assert not any(isinstance(o, Dataset | Mapper | ClosedLoopRun) for o in objs)
        gens = [o for o in objs if isinstance(o, np.random.Generator)]
        assert len(gens) == 1  # its own generator only, not the simulator's streams
        for a in (o for o in objs if isinstance(o, np.ndarray) and o.dtype.kind == "f"):
            flat = a.ravel()
            # no true mapped landmark coordinate and no true pose is among the data
            assert not np.isin(true_lm.ravel(), flat).any()
            assert not np.isin(ds.true_poses[1:, :2].ravel(), flat).any()
    # the view itself: exactly its documented fields, no __dict__, nothing settable
    view = P.MapperView.snapshot(_mapper_for(ds), 0, np.zeros(len(ds.landmark_ids), int))
    assert not hasattr(view, "__dict__")
    for name in ("true_landmarks", "true_poses", "truth", "dataset", "simulator", "mapper",
                 "world"):
        with pytest.raises(AttributeError):
            getattr(view, name)
        with pytest.raises(AttributeError):
            getattr(view.info, name)
    with pytest.raises((AttributeError, TypeError)):
        view.truth = ds.true_landmarks  # type: ignore[misc]
    with pytest.raises(ValueError):
        view.pose_mean[0] = 0.0  # read-only snapshot


def _mapper_for(ds: Dataset) -> Mapper:
    from compare.run.closedloop import build_mapper

    return build_mapper("hybrid", ds.info, 0)


# ============================================================================ closed loop
@pytest.mark.parametrize("policy", list(P.POLICIES))
def test_each_policy_gives_a_valid_dataset_in_the_domain(policy):
    run = run_closed_loop(np.random.default_rng(11), policy=policy, n_steps=SHORT)
    ds = run.dataset
    ds.validate()
    assert ds.n_steps == SHORT and ds.n_measurements > 0
    assert ds.domain.contains(ds.true_poses[:, :2]).all()
    v, om = run.controls.T
    lim = P.VehicleLimits()
    assert np.all((v >= 0) & (v <= lim.speed)) and np.all(np.abs(om) <= lim.omega_max + 1e-12)
    np.testing.assert_array_equal(ds.odometry, arc_increment(v, om, lim.dt))
    assert ds.meta["policy"] == policy and ds.meta["mapper_seed"] == 11


def test_policies_steer_differently():
    paths = {p: run_closed_loop(np.random.default_rng(2), policy=p, n_steps=40).dataset
             for p in P.POLICIES}
    ends = np.array([d.true_poses[-1, :2] for d in paths.values()])
    assert np.min(np.hypot(*(ends[:, None] - ends[None]).transpose(2, 0, 1))
                  + 1e9 * np.eye(len(ends))) > 0.5


def test_closed_loop_is_deterministic_and_seed_dependent():
    a = closed_loop_dataset(np.random.default_rng(5), policy="info", n_steps=30)
    b = closed_loop_dataset(np.random.default_rng(5), policy="info", n_steps=30)
    c = closed_loop_dataset(np.random.default_rng(6), policy="info", n_steps=30)
    for name in ("odometry", "meas_ids", "meas_z", "true_poses", "true_landmarks"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.true_landmarks, c.true_landmarks)


def test_spawned_generator_needs_an_explicit_mapper_seed():
    child = np.random.default_rng(1).spawn(1)[0]
    with pytest.raises(ValueError, match="mapper_seed"):
        run_closed_loop(child, n_steps=2)
    run_closed_loop(child, n_steps=2, mapper_seed=1)


def test_harness_replay_reproduces_the_loop_bit_for_bit():
    seed = 3
    run = run_closed_loop(np.random.default_rng(seed), policy="info", n_steps=80)
    spec = DatasetSpec.make(FACTORY, seed=seed, policy="info", n_steps=80)
    rec = run_method("hybrid", spec, seed=seed, record_every=1)
    assert rec.status == "ok"
    np.testing.assert_array_equal(rec.trajectory.online, run.pose_means)
    np.testing.assert_array_equal(rec.final.ids, run.final.ids)
    np.testing.assert_array_equal(rec.final.mean, run.final.mean)
    np.testing.assert_array_equal(rec.final.cells.probs, run.final.cells.probs)
    assert rec.stats["updates_accepted"] == run.stats["updates_accepted"] > 0
    # the sightings rebuilt from the record agree with the data the loop produced
    s = sightings(rec)
    ds = run.dataset
    ids = rec.checkpoints.ids
    counts = np.array([np.count_nonzero(ds.meas_ids == i) for i in ids])
    np.testing.assert_array_equal(s[-1], counts)


@pytest.mark.parametrize("policy", list(P.POLICIES))
def test_hybrid_converges_under_policy(policy):
    """Under every policy the landmarks sighted at least ``MIN_SIGHTINGS`` times (the ones
    the verdict asks about) converge; the coverage policies also see and converge nearly
    all of them (the circle and random waypoints leave a few landmarks out of range)."""
    assert set(P.POLICIES) == {"circle", "random", "lawnmower", "info"}
    run = run_closed_loop(np.random.default_rng(0), policy=policy, n_steps=250)
    p = _final_p_true(run)
    ds = run.dataset
    mapped = ds.landmark_ids[~np.isin(ds.landmark_ids, ds.anchor_ids)]
    counts = np.array([np.count_nonzero(ds.meas_ids == i) for i in mapped])
    well = counts >= S.MIN_SIGHTINGS
    assert well.sum() >= len(mapped) // 2, (policy, counts)
    assert p[well].mean() >= 0.95 and p[well].min() >= 0.5, (policy, p.round(2))
    if policy in ("info", "lawnmower"):
        assert p.mean() >= 0.9, (policy, p.round(2))


# ============================================================================ analysis
def test_per_sighting_curve_reads_p_after_each_sighting():
    # two landmarks, checkpoints after 0..4 steps
    sight = np.array([[0, 0], [1, 0], [1, 1], [2, 1], [3, 2]])
    p = np.array([[np.nan, np.nan], [0.1, np.nan], [0.5, 0.2], [0.8, 0.3], [0.95, 0.6]])
    out = _per_sighting(p, sight, 4)
    np.testing.assert_array_equal(out[0], [0.1, 0.8, 0.95, np.nan])
    np.testing.assert_array_equal(out[1], [0.2, 0.6, np.nan, np.nan])


def test_specs_validate_policies_and_reserved_parameters():
    specs = separation_specs(["circle", "info"], [0, 1], steps=20)
    assert len(specs) == 4
    assert all(s.seed == s.dataset.seed and s.record_every == 1 for s in specs)
    with pytest.raises(ValueError, match="unknown policy"):
        separation_specs(["spiral"], [0])
    with pytest.raises(ValueError, match="more than once"):
        separation_specs(["info", "info"], [0])
    with pytest.raises(ValueError, match="set by the experiment"):
        separation_specs(["info"], [0], params={"mapper_seed": 2})


def _policy_curves(policy, frac_time, p_sight, frac_well):
    """Constructed curves of one policy over one run: checkpoints after 0, 10, 20, 30
    steps, sighting numbers 1..4."""
    row = lambda v: np.asarray([v], dtype=float)  # noqa: E731
    return S.PolicyCurves(
        policy=policy, seeds=[0], steps=np.array([0, 10, 20, 30], dtype=np.int64),
        frac_time=row(frac_time), p_time=row(frac_time), k=np.arange(1, 5),
        frac_sight=row(p_sight), p_sight=row(p_sight), n_mapped=6, sighted=row(6.0),
        well_sighted=row(5.0), frac_well=row(frac_well), p_well=row(0.93),
        sight_rate=row(0.1), gate_rejected=row(0.02))


def test_separation_verdict_holds_and_names_the_fastest_policy():
    curves = {"circle": _policy_curves("circle", [0, 0.3, 0.8, 0.95], [0.3, 0.6, 0.91, 0.95],
                                       0.95),
              "info": _policy_curves("info", [0, 0.5, 0.92, 1.0], [0.4, 0.95, 0.97, 0.99],
                                     0.92)}
    held, sentence = S.verdict(curves)
    assert held is True
    assert sentence.startswith("Separation principle held (1 run(s) per policy)")
    assert f"sighted at least {S.MIN_SIGHTINGS} times" in sentence
    assert "was circle 0.95, info 0.92 (needed >= 0.9 under every policy)" in sentence
    assert "reached 0.9 after circle 3, info 2 sightings (spread 2-3)" in sentence
    assert "per step info was fastest" in sentence and "circle 30, info 20" in sentence
    assert "as expected, the information-driven policy" in sentence


def test_separation_verdict_fails_when_one_policy_does_not_converge():
    curves = {"circle": _policy_curves("circle", [0, 0.3, 0.5, 0.6], [0.3, 0.5, 0.6, 0.7],
                                       0.8),
              "info": _policy_curves("info", [0, 0.5, 0.92, 1.0], [0.4, 0.95, 0.97, 0.99],
                                     math.nan)}
    held, sentence = S.verdict(curves)
    assert held is False
    assert sentence.startswith("Separation principle did not hold")
    assert (f"was circle 0.80, info - (none sighted {S.MIN_SIGHTINGS} times)" in sentence)
    assert "after circle not reached, info 2 sightings" in sentence
    assert "circle not reached, info 20" in sentence
    # the fastest policy is not the information-driven one: said so
    curves["circle"] = _policy_curves("circle", [0, 0.95, 1.0, 1.0], [0.95, 1, 1, 1], 0.95)
    held, sentence = S.verdict(curves)
    assert held is False and "per step circle was fastest" in sentence
    assert "unlike the expectation, not the information-driven policy" in sentence


def test_separation_verdict_when_nothing_converged_or_ran():
    curves = {"random": _policy_curves("random", [0, 0.1, 0.2, 0.3], [0.1, 0.2, 0.3, 0.4],
                                       0.2)}
    held, sentence = S.verdict(curves)
    assert held is False
    assert "per step no policy reached 0.9 of all mapped components converged" in sentence
    assert "(spread -)" in sentence
    held, sentence = S.verdict({})
    assert held is False and "not tested" in sentence


# ============================================================================ command
def test_separation_command_tiny(tmp_path):
    from compare.cli.main import main

    out = tmp_path / "sep"
    argv = ["separation", "--seeds", "2", "--steps", "40", "--policies", "circle", "info",
            "--jobs", "0", "--quiet", "--no-figures", "--out", str(out)]
    assert main(argv) == 0
    text = (out / "report.md").read_text()
    assert "**Verdict.** Separation principle" in text
    assert "| info | 2 |" in text
    assert main(argv + ["--resume"]) == 0
    assert main(argv[:4] + ["41"] + argv[5:] + ["--resume"]) == 2  # other runs: refused
