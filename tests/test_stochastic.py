"""Stationary random environments (design 2.8): generative model, eq. 8 models, E1/E2
against the static-world and discretised-p* Bayesian grids, and ``splam stochastic``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.occupancy_grid import LogOddsGrid, PStarGrid
from compare.experiments import stochastic as S
from hybrid.data import Grid, Step
from hybrid.errors import DataError
from tests._hyp import examples

#: the small world of the recovery tests: 4 x 4 cells of 1.5 m, the paper's circle,
#: 4 known anchors; every cell is read in most of the 400 steps
SMALL = dict(side=6.0, cell_size=1.5, trajectory="circle", lane_spacing=2.0, n_anchors=4)
SMALL_STEPS = 400
#: E1/E2 (and the discretised-p* Bayes grid) must end with a mean absolute error of p*
#: below this on the small world (measured 0.03-0.07 over seeds 0-2)
RECOVERY_BOUND = 0.1
#: ... and no cell off by more than this (measured at most 0.15)
MAX_ERROR_BOUND = 0.25


# ============================================================================ model
@settings(max_examples=examples(50), deadline=None)
@given(st.lists(st.floats(0.0, 10.0), min_size=1, max_size=20),
       st.floats(0.5, 1.0), st.floats(0.0, 1.0), st.floats(0.1, 5.0))
def test_confusion_columns_are_distributions_and_accuracy_falls_with_range(r, p_near, frac,
                                                                           radius):
    p_far = 0.5 + frac * (p_near - 0.5)
    sensor = S.OccupancySensor(radius=radius, p_near=p_near, p_far=p_far)
    r = np.sort(np.asarray(r))
    C = sensor.confusion(r)
    assert C.shape == (r.size, 3, 2)
    assert np.all(C >= -1e-15)
    np.testing.assert_allclose(C.sum(axis=1), 1.0, atol=1e-12)
    inside = r <= radius
    np.testing.assert_array_equal(C[~inside, S.NOT_OBSERVED], 1.0)
    np.testing.assert_array_equal(C[inside, S.NOT_OBSERVED], 0.0)
    diag = C[inside, S.OCCUPIED, S.OCCUPIED]
    assert np.all(np.diff(diag) <= 1e-12)  # non-increasing with range
    np.testing.assert_allclose(C[inside, S.FREE, S.FREE], diag)
    assert np.all(diag >= p_far - 1e-12) and np.all(diag <= p_near + 1e-12)


def test_generative_model_matches_a_monte_carlo_of_its_definition():
    """Symbol frequencies of :func:`sense` over many steps against ``C(r) [1 - p*, p*]``."""
    T = 40_000
    sensor = S.OccupancySensor(radius=3.0, p_near=0.95, p_far=0.65)
    centres = np.array([[0.5, 0.0], [0.0, 1.5], [2.9, 0.0], [0.0, -3.5], [1.0, 1.0]])
    p_star = np.array([0.2, 0.5, 0.9, 0.4, 0.0])
    rng = np.random.default_rng(3)
    occ = S.draw_occupancy(p_star, T, rng)
    np.testing.assert_allclose(occ.mean(axis=0), p_star,
                               atol=5 * math.sqrt(0.25 / T))
    lag = np.mean((occ[1:, :3] - p_star[:3]) * (occ[:-1, :3] - p_star[:3]), axis=0)
    assert np.all(np.abs(lag) < 5 * 0.25 / math.sqrt(T))  # independent over steps
    sym = S.sense(np.zeros((T, 2)), centres, occ, sensor, rng)
    r = np.hypot(centres[:, 0], centres[:, 1])
    expected = np.einsum("ksj,kj->ks", sensor.confusion(r),
                         np.stack([1.0 - p_star, p_star], axis=1))
    freq = np.stack([(sym == s).mean(axis=0) for s in range(S.N_SYMBOLS)], axis=1)
    tol = 5 * np.sqrt(np.maximum(expected * (1 - expected), 1e-12) / T) + 1e-12
    assert np.all(np.abs(freq - expected) <= tol), (freq, expected)


def test_dataset_symbols_follow_the_true_pose_and_are_deterministic():
    ds = S.stochastic_dataset(np.random.default_rng(5), n_steps=60, **SMALL)
    again = S.stochastic_dataset(np.random.default_rng(5), n_steps=60, **SMALL)
    other = S.stochastic_dataset(np.random.default_rng(6), n_steps=60, **SMALL)
    np.testing.assert_array_equal(ds.occ_symbols, again.occ_symbols)
    np.testing.assert_array_equal(ds.p_star, again.p_star)
    assert not np.array_equal(ds.occ_symbols, other.occ_symbols)
    c = ds.occ_grid.centres(np.arange(ds.occ_grid.n_cells))
    x = ds.true_poses[1:, :2]
    r = np.hypot(x[:, None, 0] - c[None, :, 0], x[:, None, 1] - c[None, :, 1])
    np.testing.assert_array_equal(ds.occ_symbols == S.NOT_OBSERVED, r > ds.occ_sensor.radius)
    info = ds.info
    assert isinstance(info, S.OccupancyInfo) and not hasattr(info, "p_star")
    stp = ds.step(7)
    assert isinstance(stp, S.OccupancyStep)
    np.testing.assert_array_equal(stp.symbols, ds.occ_symbols[7])
    cut = ds.truncated(20)
    assert isinstance(cut, S.OccupancyDataset) and cut.occ_symbols.shape == (20, 16)


def test_observation_models_average_the_confusion_over_the_pose_belief():
    """eq. 8 on a fine pose grid against a Monte Carlo over positions of the same Gaussian."""
    sensor = S.OccupancySensor(radius=3.0, p_near=0.95, p_far=0.65)
    mean = np.array([3.02, 2.97])
    cov = np.array([[0.04, 0.01], [0.01, 0.02]])
    centres = np.array([[3.0, 3.0], [4.5, 3.0], [5.9, 3.1], [3.0, 0.1], [6.3, 3.0],
                        [7.0, 7.0]])
    pose_grid = Grid(-1.0, -1.0, 9.0, 9.0, 500, 500)  # 0.02 m cells
    A = S.observation_models(mean, cov, centres, sensor, pose_grid)
    rng = np.random.default_rng(0)
    xs = rng.multivariate_normal(mean, cov, size=200_000)
    r = np.hypot(centres[:, None, 0] - xs[None, :, 0], centres[:, None, 1] - xs[None, :, 1])
    A_mc = sensor.confusion(r).mean(axis=1)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(A, A_mc, atol=0.01)
    assert A[5, S.NOT_OBSERVED, 0] == 1.0  # far away: nothing to learn
    assert 0.05 < A[2, S.NOT_OBSERVED, 0] < 0.95  # on the rim: uncertain whether in range


# ============================================================================ baselines
def _perfect(symbols: np.ndarray) -> np.ndarray:
    return np.where(symbols[:, None] == 1, [[0.0, 1.0]], [[1.0, 0.0]])


def test_pstar_grid_is_the_discretised_posterior():
    rng = np.random.default_rng(1)
    c = 0.8
    lik_rows = []
    g = PStarGrid(2, n_bins=41)
    z = rng.random((30, 2)) < 0.35
    for t in range(30):
        lik = np.where(z[t][:, None], [[1 - c, c]], [[c, 1 - c]])
        lik_rows.append(lik)
        g.update([0, 1], lik)
    p = (np.arange(41) + 0.5) / 41
    L = np.stack(lik_rows)  # (T, 2 cells, 2)
    ref = np.prod(L[:, :, :1] * (1 - p) + L[:, :, 1:] * p, axis=0)  # (2, G)
    ref /= ref.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(g.posterior(), ref, rtol=1e-9)
    np.testing.assert_allclose(g.mean(), ref @ p, rtol=1e-9)
    perfect = PStarGrid(1, n_bins=101)
    s = np.array([1, 0, 0, 1, 1, 1, 0])
    for v in s:
        perfect.update([0], _perfect(np.array([v])))
    q = (np.arange(101) + 0.5) / 101
    w = q ** s.sum() * (1 - q) ** (s.size - s.sum())
    assert perfect.mean()[0] == pytest.approx((w @ q) / w.sum(), rel=1e-9)


def test_log_odds_is_the_static_posterior_and_saturates_on_a_random_cell():
    rng = np.random.default_rng(2)
    c, T = 0.8, 3000
    p_star = np.array([0.3, 0.7, 0.45])
    g = LogOddsGrid(3)
    b = PStarGrid(3)
    ref = np.zeros(3)
    for _ in range(T):
        occ = rng.random(3) < p_star
        ok = rng.random(3) < c
        z = np.where(ok, occ, ~occ)
        lik = np.where(z[:, None], [[1 - c, c]], [[c, 1 - c]])
        g.update(np.arange(3), lik)
        b.update(np.arange(3), lik)
        ref += np.log(lik[:, 1] / lik[:, 0])
    np.testing.assert_allclose(g.log_odds, ref, rtol=1e-9, atol=1e-9)
    pr = g.probabilities()
    assert pr[0] < 1e-3 and pr[1] > 1 - 1e-3  # pinned although p* = 0.3 and 0.7
    np.testing.assert_allclose(b.mean(), p_star, atol=0.05)  # the p* model is not
    clamped = LogOddsGrid(1, l_max=2.0)
    for _ in range(50):
        clamped.update([0], [[0.2, 0.8]])
    assert clamped.log_odds[0] == 2.0


def test_grid_updates_reject_bad_likelihoods_naming_the_cell():
    g = LogOddsGrid(4)
    with pytest.raises(DataError, match=r"step 3: cell 2: likelihoods"):
        g.update([1, 2], [[0.5, 0.5], [np.nan, 0.2]], step=3)
    with pytest.raises(DataError, match="cell 9 outside"):
        PStarGrid(4).update([9], [[0.5, 0.5]])
    with pytest.raises(DataError, match="more than once"):
        g.update([1, 1], [[0.5, 0.5], [0.5, 0.5]])
    assert np.all(g.log_odds == 0.0)


# ============================================================================ recovery
@pytest.fixture(scope="module")
def small_runs():
    ds = S.stochastic_dataset(np.random.default_rng(0), n_steps=SMALL_STEPS, **SMALL)
    out = {}
    for m in S.METHODS:
        mp = S.OccupancyMapper(ds.info, S.OccupancyMapperConfig(method=m),
                               rng=np.random.default_rng(0))
        for step in ds.steps():
            mp.step(step)
        mp.finish()
        out[m] = mp.stats()
    return ds, out


@pytest.mark.parametrize("method", ["E1", "E2", "bayes"])
def test_stationary_estimators_recover_p_star(small_runs, method):
    ds, runs = small_runs
    err = np.abs(runs[method]["p_hat"] - ds.p_star)
    assert err.mean() < RECOVERY_BOUND
    assert err.max() < MAX_ERROR_BOUND
    hist = runs[method]["history"]
    first = np.mean(np.abs(hist[0] - ds.p_star))
    assert err.mean() < 0.5 * first  # it learned: from the uniform start to p*


def test_static_world_grid_saturates_where_e1_does_not(small_runs):
    ds, runs = small_runs
    mid = (ds.p_star > 0.1) & (ds.p_star < 0.9)
    assert mid.sum() >= 8

    def frac(p):
        return float(np.mean((p[mid] < 0.05) | (p[mid] > 0.95)))

    assert frac(runs["logodds"]["p_hat"]) >= 0.75
    assert frac(runs["E1"]["p_hat"]) <= 0.1
    assert np.mean(np.abs(runs["logodds"]["p_hat"] - ds.p_star)) > 2 * RECOVERY_BOUND


def test_gate_rejects_rim_readings_and_runs_are_reproducible(small_runs):
    ds, runs = small_runs
    assert 0.0 < runs["E1"]["gate_rejected_frac"] < 0.5
    assert math.isnan(runs["logodds"]["gate_rejected_frac"])
    short = S.stochastic_dataset(np.random.default_rng(0), n_steps=40, **SMALL)
    maps = []
    for _ in range(2):
        mp = S.OccupancyMapper(short.info, S.OccupancyMapperConfig(method="E2"),
                               rng=np.random.default_rng(4))
        for step in short.steps():
            mp.step(step)
        maps.append(mp.stats()["p_hat"])
    np.testing.assert_array_equal(maps[0], maps[1])


# ============================================================================ bad input
def test_bad_p_star_raises_naming_the_cell():
    with pytest.raises(ValueError, match=r"p_star of cell 2 is nan"):
        S.check_p_star([0.1, 0.5, np.nan])
    with pytest.raises(ValueError, match=r"cell 0 is 1.5"):
        S.check_p_star([1.5])
    with pytest.raises(ValueError, match=r"cell 1 is -0.1"):
        S.draw_occupancy([0.2, -0.1], 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="3 values for 16 cells"):
        S.stochastic_dataset(np.random.default_rng(0), n_steps=5, p_star=(0.1, 0.2, 0.3),
                             **SMALL)
    with pytest.raises(ValueError, match="p_near"):
        S.OccupancySensor(p_near=0.4, p_far=0.3)
    with pytest.raises(ValueError, match="multiple of cell_size"):
        S.check_params({"side": 5.0, "cell_size": 1.5})
    with pytest.raises(ValueError, match="unknown parameter"):
        S.check_params({"sides": 5.0})


def test_mapper_rejects_other_data_and_bad_symbols():
    from compare.data.simulate import ScalingConfig, scaling_scenario

    plain = scaling_scenario(ScalingConfig(n_landmarks=4, n_anchors=4, side=20.0,
                                           n_steps=5), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="stochastic-environment dataset"):
        S.OccupancyMapper(plain.info)
    ds = S.stochastic_dataset(np.random.default_rng(0), n_steps=5, **SMALL)
    mp = S.OccupancyMapper(ds.info)
    good = ds.step(0)
    bad = S.OccupancyStep(**{k: getattr(good, k) for k in Step.__dataclass_fields__},
                          symbols=np.where(np.arange(16) == 3, 7, 0).astype(np.int8))
    with pytest.raises(DataError, match=r"step 0: cell 3: symbol 7"):
        mp.step(bad)
    with pytest.raises(DataError, match="step 0: an occupancy step needs"):
        mp.step(Step(**{k: getattr(good, k) for k in Step.__dataclass_fields__}))
    assert mp.stats()["occ_observations"] == 0.0  # nothing applied
    with pytest.raises(ValueError, match="method must be one of"):
        S.OccupancyMapperConfig(method="EKF")


# ============================================================================ command
def test_specs_validate_methods_and_reserved_parameters():
    specs = S.stochastic_specs([0, 1], methods=["E1", "logodds"], steps=10)
    assert [(dict(s.config)["method"], s.seed) for s in specs] == [("E1", 0), ("E1", 1),
                                                             ("logodds", 0), ("logodds", 1)]
    assert len({s.run_id for s in specs}) == 4
    with pytest.raises(ValueError, match="unknown method"):
        S.stochastic_specs([0], methods=["E3"])
    with pytest.raises(ValueError, match="more than once"):
        S.stochastic_specs([0], methods=["E1", "E1"])
    with pytest.raises(ValueError, match="set by --steps"):
        S.stochastic_specs([0], params={"n_steps": 3})
    with pytest.raises(ValueError, match="set by --methods"):
        S.stochastic_specs([0], method_config={"method": "E2"})


def test_stochastic_command_tiny(tmp_path):
    from compare.cli.main import main

    out = tmp_path / "sto"
    argv = ["stochastic", "--seeds", "2", "--steps", "30", "--jobs", "0", "--quiet",
            "--out", str(out)] + [f"--param={k}={v}" for k, v in SMALL.items()]
    assert main(argv) == 0
    text = (out / "report.md").read_text()
    assert "**Verdict.** Stationary random environment" in text
    for label in S.METHOD_LABELS.values():
        assert f"| {label} | 2 |" in text
    assert (out / "figures" / "stochastic_maps.png").exists()
    assert (out / "figures" / "stochastic_error.png").exists()
    res = json.loads((out / "results.json").read_text())
    assert len(res["runs"]) == 8 and all(r["status"] == "ok" for r in res["runs"])
    before = sorted(p.stat().st_mtime_ns for p in (out / "runs").iterdir())
    assert main(argv + ["--resume"]) == 0
    assert sorted(p.stat().st_mtime_ns for p in (out / "runs").iterdir()) == before
    assert main(["stochastic", "--seeds", "3"] + argv[3:] + ["--resume"]) == 2  # other runs
    bad = tmp_path / "bad"
    i = argv.index("--out")
    for extra in ("--param=p_near=1.5", "--param=p_star=[0.5, 0.2]", "--param=p_star=[0.5"):
        assert main(argv[:i + 1] + [str(bad)] + argv[i + 2:] + [extra]) == 2, extra
        assert not bad.exists() or not any(bad.iterdir())  # nothing ran


def test_readme_command_runs_tiny(tmp_path, monkeypatch):
    from compare.cli.main import main
    from tests.test_readme import README, readme_commands, tiny_argv

    cmds = [c for c in readme_commands(README.read_text()) if c.tokens[1:2] == ("stochastic",)]
    assert cmds, "README shows no `splam stochastic` command"
    monkeypatch.chdir(tmp_path)
    for c in cmds:
        argv = tiny_argv(c.tokens, tmp_path)
        assert main(argv) == 0, argv


@pytest.mark.slow
def test_stochastic_command_through_dask(tmp_path):
    distributed = pytest.importorskip("distributed")
    from compare.cli.main import main

    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        argv = ["stochastic", "--seeds", "1", "--steps", "20", "--methods", "E2", "logodds",
                "--quiet", "--no-figures", "--out", str(out),
                "--scheduler", cluster.scheduler_address]
        assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert [r["status"] for r in res["runs"]] == ["ok", "ok"]
    assert "**Verdict.** Stationary random environment" in (out / "report.md").read_text()


# ============================================================================ verdict
def _curves(method, final_mae, saturated):
    """Constructed results of one method over ``len(final_mae)`` runs (3 checkpoints)."""
    n = len(final_mae)
    fm = np.asarray(final_mae, dtype=float)
    return S.MethodCurves(
        method=method, seeds=list(range(n)), steps=np.array([0, 50, 100], dtype=np.int64),
        mae=np.column_stack([np.full(n, 0.5), (0.5 + fm) / 2, fm]),
        sat=np.tile(np.asarray(saturated, dtype=float)[:, None], (1, 3)),
        final_mae=fm, final_rmse=1.5 * fm, saturated=np.asarray(saturated, dtype=float),
        gate_rejected=np.full(n, 0.01), step_us=np.full(n, 40.0), p_hat=np.full(4, 0.5))


def test_verdict_holds_when_e1_e2_recover_and_log_odds_saturates():
    curves = {"E1": _curves("E1", [0.04, 0.06], [0.0, 0.0]),
              "E2": _curves("E2", [0.05, 0.07], [0.0, 0.02]),
              "logodds": _curves("logodds", [0.3, 0.32], [0.7, 0.8])}
    held, sentence = S.verdict(curves)
    assert held is True
    assert sentence.startswith("Stationary random environment held (2 run(s) per method)")
    assert "E1 mean absolute error of p* 0.050 (RMSE 0.075)" in sentence
    assert "E2 mean absolute error of p* 0.060" in sentence
    assert "log-odds mean absolute error of p* 0.310" in sentence
    assert "E1 0.00, E2 0.01, log-odds 0.75" in sentence
    assert f"E1/E2 error < {S.RECOVERY_MAE:g}" in sentence


@pytest.mark.parametrize("case", ["e2_error", "no_saturation", "no_e1_e2"])
def test_verdict_fails_when_a_part_of_the_claim_fails(case):
    curves = {"E1": _curves("E1", [0.04, 0.06], [0.0, 0.0]),
              "E2": _curves("E2", [0.05, 0.07], [0.0, 0.0]),
              "logodds": _curves("logodds", [0.3, 0.32], [0.7, 0.8])}
    if case == "e2_error":
        curves["E2"] = _curves("E2", [0.08, 0.14], [0.0, 0.0])    # mean 0.11 >= 0.1
    elif case == "no_saturation":
        curves["logodds"] = _curves("logodds", [0.3, 0.3], [0.4, 0.5])  # 0.45 < 0.5
    else:
        curves = {"logodds": curves["logodds"], "bayes": _curves("bayes", [0.02], [0.0])}
    held, sentence = S.verdict(curves)
    assert held is False
    assert sentence.startswith("Stationary random environment did not hold")
    if case == "e2_error":
        assert "E2 mean absolute error of p* 0.110" in sentence
    elif case == "no_saturation":
        assert "log-odds 0.45" in sentence
    else:
        assert "(1/2 run(s) per method)" in sentence and "Bayes p* mean absolute" in sentence


def test_verdict_without_runs_says_not_tested():
    assert S.verdict({}) == (False, "Stationary random environment: not tested (no "
                                    "successful run).")
