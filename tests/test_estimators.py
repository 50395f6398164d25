"""Estimators E1 / E2 / E2_lsq / E2_printed and the reliable-sensor gate on synthetic streams.

The synthetic streams follow the generative process of the paper: a component's state is
drawn from its stationary distribution ``p*``, the symbol from the current (time-varying,
column-stochastic) observation model's column for that state, so that ``E[e_s | A] = A p*``.
"""

from __future__ import annotations

import numpy as np
import pytest

import hybrid.estimators as est_mod
from hybrid.errors import DataError
from hybrid.estimators import (
    ESTIMATORS,
    DiscreteComponentEstimator,
    EstimatorConfig,
    SimplexSolverWarning,
    UpdateStatus,
    innovation,
    one_hot,
)
from hybrid.simplex import LstsqInfo, project_simplex


# ----------------------------------------------------------------------------- streams
def random_models(rng: np.random.Generator, n: int, n_symbols: int, n_states: int,
                  low: float = 0.6, high: float = 0.95) -> np.ndarray:
    """(n, S, D) column-stochastic models, ``A[j, j] ~ U(low, high)``, the rest Dirichlet(1)."""
    G = rng.exponential(size=(n, n_symbols, n_states))
    j = np.arange(n_states)
    G[:, j, j] = 0.0
    G /= G.sum(axis=1, keepdims=True)
    d = rng.uniform(low, high, size=(n, n_states))
    A = G * (1.0 - d)[:, None, :]
    A[:, j, j] = d
    return A


def categorical(rng: np.random.Generator, P: np.ndarray) -> np.ndarray:
    """One draw per row of the (n, K) probability matrix ``P``."""
    k = (rng.random(P.shape[0])[:, None] > np.cumsum(P, axis=-1)).sum(axis=-1)
    return np.minimum(k, P.shape[-1] - 1)


def sample_symbols(rng: np.random.Generator, A: np.ndarray, pstar: np.ndarray) -> np.ndarray:
    """State ~ p*, symbol ~ A[:, state] (the generative process behind eq. 16)."""
    q = categorical(rng, pstar)
    return categorical(rng, A[np.arange(A.shape[0]), :, q])


def targets(rng: np.random.Generator, n_each: int, D: int) -> np.ndarray:
    """``n_each`` point masses followed by ``n_each`` interior distributions (Dirichlet(3))."""
    pm = np.eye(D)[rng.integers(0, D, n_each)]
    return np.vstack([pm, rng.dirichlet(np.full(D, 3.0), size=n_each)])


def make(D: int, S: int, n: int, **cfg) -> DiscreteComponentEstimator:
    e = DiscreteComponentEstimator(D, S, EstimatorConfig(**cfg))
    e.add_components(np.full(n, D), np.full(n, S))
    return e


def mean_model(D: int, S: int, low: float = 0.6, high: float = 0.95) -> np.ndarray:
    """E[A] of :func:`random_models`."""
    d = 0.5 * (low + high)
    A = np.full((S, D), (1.0 - d) / (S - 1))
    A[np.arange(D), np.arange(D)] = d
    return A


# ----------------------------------------------------------------------------- convergence
N_EACH = 8  # point masses and interior targets per test
T_STEPS = 2000
TOL_MAX = 0.08  # max |P - p*| over every entry of every component after T_STEPS
TOL_PTRUE = 0.94  # min P(true state) for the point masses after T_STEPS


def _run_convergence(D: int, S: int, seed: int):
    rng = np.random.default_rng(seed)
    pstar = targets(rng, N_EACH, D)
    n = pstar.shape[0]
    ests = {k: make(D, S, n, estimator=k) for k in ESTIMATORS}
    idx = np.arange(n)
    early = {}
    for t in range(T_STEPS):
        A = random_models(rng, n, S, D)
        s = sample_symbols(rng, A, pstar)
        for e in ests.values():
            status = e.update(idx, A, s, step=t)
            assert np.all(status == UpdateStatus.ACCEPTED)
        if t == T_STEPS // 4 - 1:
            early = {k: e.estimate() for k, e in ests.items()}
    return pstar, early, {k: e.estimate() for k, e in ests.items()}, ests


def _check_converged(name, pstar, early, final):
    P = final[name]
    err = np.abs(P - pstar)
    assert err.max() <= TOL_MAX, f"{name}: max error {err.max():.3f}"
    pm = pstar[:N_EACH].astype(bool)
    assert P[:N_EACH][pm].min() >= TOL_PTRUE, f"{name}: P(true) {P[:N_EACH][pm].min():.3f}"
    # still converging at the 1/sqrt(t) rate: quadrupling t about halves the mean L1 error
    ratio = np.abs(P - pstar).sum(1).mean() / np.abs(early[name] - pstar).sum(1).mean()
    assert ratio < 0.7, f"{name}: L1 error ratio t=T vs t=T/4 is {ratio:.2f}"


def _check_printed_biased(pstar, final):
    P = final["E2_printed"]
    pm = pstar[:N_EACH].astype(bool)
    assert P[:N_EACH][pm].max() < 0.7  # far from the point mass
    assert np.abs(P - pstar).max() > 0.3


@pytest.mark.parametrize("D,S", [(5, 5), (5, 6), (25, 26)])
def test_estimators_converge(D, S):
    """E1, E2 and E2_lsq reach p* (point mass and interior); eq. 13 as printed does not."""
    pstar, early, final, ests = _run_convergence(D, S, seed=100 + D + S)
    for name in ("E1", "E2", "E2_lsq"):
        _check_converged(name, pstar, early, final)
    _check_printed_biased(pstar, final)
    assert ests["E1"].solver_converged().all()


@pytest.mark.slow
def test_estimators_converge_square_d25():
    pstar, early, final, _ = _run_convergence(25, 25, seed=150)
    for name in ("E1", "E2", "E2_lsq"):
        _check_converged(name, pstar, early, final)
    _check_printed_biased(pstar, final)


def _printed_fixed_point(Abar: np.ndarray, pstar: np.ndarray) -> np.ndarray:
    """Equilibrium of the projected mean ODE of eq. 13: P = Pi(P - h((I + A) P - A p*))."""
    D = Abar.shape[1]
    M = np.eye(Abar.shape[0], D)[:D] + Abar[:D]
    P = np.full(D, 1.0 / D)
    for _ in range(5000):
        P = project_simplex(P - 0.2 * (M @ P - Abar[:D] @ pstar))
    return P


def test_e2_printed_bias_matches_its_fixed_point():
    """Design 2.6: with p* = e_3, D = 5, eq. 13 as printed settles near 0.5 on the true state,
    at the solution of (I + A) P = A p* (projected), while E2 reaches p*."""
    D = S = 5
    n = 12
    rng = np.random.default_rng(7)
    pstar = np.tile(np.eye(D)[2], (n, 1))
    printed, e2 = make(D, S, n, estimator="E2_printed"), make(D, S, n, estimator="E2")
    idx = np.arange(n)
    for t in range(3000):
        A = random_models(rng, n, S, D)
        s = sample_symbols(rng, A, pstar)
        printed.update(idx, A, s, step=t)
        e2.update(idx, A, s, step=t)
    fp = _printed_fixed_point(mean_model(D, S), pstar[0])
    assert 0.45 < fp[2] < 0.6  # the design's "near 0.5"
    P = printed.estimate()
    assert np.all(P[:, 2] < 0.65) and np.all(P[:, 2] > 0.4)
    np.testing.assert_allclose(P.mean(0), fp, atol=0.02)
    assert np.all(e2.estimate()[:, 2] > 0.97)


def test_ragged_components_converge():
    """Mixed D_k in {2, 5, 9} with an 'other' symbol, padded to D_max = 9, S_max = 10."""
    rng = np.random.default_rng(21)
    Dk = np.repeat([2, 5, 9], 4)
    n, Dmax, Smax = Dk.size, 9, 10
    pstar = np.zeros((n, Dmax))
    for i, d in enumerate(Dk):
        pstar[i, :d] = np.eye(d)[rng.integers(d)] if i % 2 else rng.dirichlet(np.full(d, 3.0))
    ests = {k: DiscreteComponentEstimator(Dmax, Smax, EstimatorConfig(estimator=k))
            for k in ("E1", "E2", "E2_lsq")}
    for e in ests.values():
        e.add_components(Dk, Dk + 1)
    idx = np.arange(n)
    for t in range(1500):
        A = np.full((n, Smax, Dmax), np.nan)  # padding garbage must be ignored
        s = np.empty(n, dtype=int)
        for d in (2, 5, 9):
            rows = np.flatnonzero(Dk == d)
            Ad = random_models(rng, rows.size, d + 1, d)
            A[rows, :d + 1, :d] = Ad
            s[rows] = sample_symbols(rng, Ad, pstar[rows, :d])
        for e in ests.values():
            assert np.all(e.update(idx, A, s, step=t) == UpdateStatus.ACCEPTED)
    for name, e in ests.items():
        P = e.estimate()
        assert np.all(P[np.arange(Dmax) >= Dk[:, None]] == 0.0)
        assert np.abs(P - pstar).max() < 0.06, name


# ----------------------------------------------------------------------------- Lemma 1
def _belief_averaged_stream(rng, N, D, S, n_pose, pstar):
    """Models averaged over a random pose belief (eq. 8) and symbols from the true process:
    pose cell ~ belief, state ~ p*, symbol ~ p(. | state, pose cell)."""
    belief = rng.dirichlet(np.ones(n_pose), size=N)  # b_t(s)
    p_isj = random_models(rng, N * n_pose, S, D, low=0.3, high=0.95).reshape(N, n_pose, S, D)
    A = np.einsum("tk,tkij->tij", belief, p_isj)  # eq. 8
    pose = categorical(rng, belief)
    q = categorical(rng, np.broadcast_to(pstar, (N, D)))
    qhat = categorical(rng, p_isj[np.arange(N), pose, :, q])
    return A, qhat


@pytest.mark.parametrize("kind", ["point_mass", "interior"])
def test_lemma1_zero_mean(kind):
    """Eq. 16: E[A^(k) p* - b^(k)] = 0 for belief-averaged models; and the same mean is
    clearly non-zero at a wrong P (the test can fail)."""
    rng = np.random.default_rng(3 if kind == "point_mass" else 4)
    D, S, N = 5, 6, 40000
    pstar = np.eye(D)[1] if kind == "point_mass" else rng.dirichlet(np.full(D, 2.0))
    A, qhat = _belief_averaged_stream(rng, N, D, S, n_pose=6, pstar=pstar)
    r = -innovation(A, qhat, pstar)  # A p* - b
    se = r.std(axis=0, ddof=1) / np.sqrt(N)
    assert np.all(np.abs(r.mean(axis=0)) < 4 * se), (r.mean(0), se)
    wrong = np.roll(pstar, 1)
    rw = -innovation(A, qhat, wrong)
    assert np.max(np.abs(rw.mean(0)) / (rw.std(0, ddof=1) / np.sqrt(N))) > 20


def test_one_hot_and_innovation_values():
    np.testing.assert_array_equal(one_hot([2, 0, 5], 3), [[0, 0, 1], [1, 0, 0], [0, 0, 0]])
    A = np.array([[[0.8, 0.1], [0.2, 0.9]]])
    np.testing.assert_allclose(innovation(A, [1], [0.5, 0.5]), [[-0.45, 0.45]])


# ----------------------------------------------------------------------------- gate
@pytest.mark.parametrize("name", ESTIMATORS)
def test_gate_counts_and_step_sizes(name):
    """Diagonals sometimes below 0.5 + eps: rejections are exact, the step-size index
    advances only on accepted updates (same state as a run fed only the accepted ones)."""
    D, S, n, eps = 4, 5, 6, 0.1
    rng = np.random.default_rng(5)
    pstar = targets(rng, n // 2, D)
    gated = make(D, S, n, estimator=name, gate_epsilon=eps)
    ref = make(D, S, n, estimator=name, gate=False)
    expect_rej = np.zeros(n, dtype=int)
    accepted_models = [[] for _ in range(n)]
    accepted_syms = [[] for _ in range(n)]
    for t in range(300):
        A = random_models(rng, n, S, D, low=0.35, high=0.95)
        s = sample_symbols(rng, A, pstar)
        ok = np.all(np.diagonal(A, axis1=1, axis2=2) > 0.5 + eps, axis=1)
        expect_rej += ~ok
        status = gated.update(np.arange(n), A, s, step=t)
        np.testing.assert_array_equal(status, np.where(ok, UpdateStatus.ACCEPTED,
                                                       UpdateStatus.REJECTED_GATE))
        ref.update(np.flatnonzero(ok), A[ok], s[ok], step=t)
        for i in np.flatnonzero(ok):
            accepted_models[i].append(A[i])
            accepted_syms[i].append(s[i])
    c = gated.counters()
    assert expect_rej.min() > 10 and (300 - expect_rej).min() > 10
    np.testing.assert_array_equal(c.rejected, expect_rej)
    np.testing.assert_array_equal(c.accepted, 300 - expect_rej)
    np.testing.assert_array_equal(c.degenerate, 0)
    np.testing.assert_array_equal(ref.counters().accepted, c.accepted)
    np.testing.assert_array_equal(gated.estimate(), ref.estimate())  # bitwise
    if name == "E1":  # harmonic steps over accepted updates = plain averages
        Ar, br = gated.running_average()
        for i in range(n):
            np.testing.assert_allclose(Ar[i], np.mean(accepted_models[i], axis=0), atol=1e-12)
            np.testing.assert_allclose(br[i], np.bincount(accepted_syms[i], minlength=S)
                                       / len(accepted_syms[i]), atol=1e-12)


def test_gate_off_accepts_everything_and_boundary_is_strict():
    D, S = 3, 4
    e_off = make(D, S, 2, estimator="E2", gate=False)
    e_on = make(D, S, 2, estimator="E2", gate_epsilon=0.05)
    e_zero = make(D, S, 2, estimator="E2")  # eps = 0: strictly greater than 0.5
    rng = np.random.default_rng(0)
    A = random_models(rng, 2, S, D, low=0.1, high=0.4)
    st = e_off.update([0, 1], A, np.array([0, 3]))
    assert np.all(st == UpdateStatus.ACCEPTED)
    assert np.all(e_on.update([0, 1], A, np.array([0, 3])) == UpdateStatus.REJECTED_GATE)
    np.testing.assert_array_equal(e_on.estimate(), np.full((2, D), 1 / 3))  # unchanged
    # boundary: diagonal exactly 0.5 + eps is rejected, a hair above is accepted
    B = np.zeros((2, S, D))
    for k, dval in enumerate([0.55, 0.55 + 1e-9]):
        B[k, np.arange(D), np.arange(D)] = dval
        B[k, D, :] = 1.0 - dval
    np.testing.assert_array_equal(e_on.update([0, 1], B, np.array([1, 1])),
                                  [UpdateStatus.REJECTED_GATE, UpdateStatus.ACCEPTED])
    B[:, np.arange(D), np.arange(D)] = [[0.5], [0.5 + 1e-12]]
    B[:, D, :] = 1.0 - B[:, np.arange(D), np.arange(D)]
    np.testing.assert_array_equal(e_zero.update([0, 1], B, np.array([1, 1])),
                                  [UpdateStatus.REJECTED_GATE, UpdateStatus.ACCEPTED])
    np.testing.assert_array_equal(e_on.counters().rejected, [2, 1])
    np.testing.assert_array_equal(e_on.counters().accepted, [0, 1])


def test_gate_ignores_padded_diagonal():
    e = DiscreteComponentEstimator(4, 5, EstimatorConfig(estimator="E2"))
    e.add_components([2], [3])
    A = np.zeros((1, 5, 4))
    A[0, :3, :2] = [[0.7, 0.1], [0.2, 0.8], [0.1, 0.1]]  # padded diagonal A[2,2], A[3,3] = 0
    assert e.update([0], A, np.array([0]))[0] == UpdateStatus.ACCEPTED


# ----------------------------------------------------------------------------- degenerate
@pytest.mark.parametrize("name", ESTIMATORS)
def test_degenerate_models_skipped_and_counted(name):
    D, S, n = 4, 5, 8
    rng = np.random.default_rng(12)
    pstar = targets(rng, n // 2, D)
    e = make(D, S, n, estimator=name)
    ref = make(D, S, n, estimator=name)
    expect_deg = np.zeros(n, dtype=int)
    for t in range(120):
        A = random_models(rng, n, S, D)
        s = sample_symbols(rng, A, pstar)
        bad = np.zeros(n, dtype=bool)
        if t % 3 == 0:
            A[1, 0, 0] = np.nan
            A[2, 2, 1] = np.inf
            A[3, 4, 2] += A[3, 1, 2] + 0.05  # a negative entry, column sum still one
            A[3, 1, 2] = -0.05
            A[4, :, 3] *= 1.01  # column sums to 1.01
            s[5] = S  # symbol out of range
            s[6] = -1
            bad[1:7] = True
        A[7, 0, 0] -= 1e-12  # rounding-level deviations are accepted
        A[7, 1, 0] += 1e-12
        expect_deg += bad
        status = e.update(np.arange(n), A, s, step=t)
        np.testing.assert_array_equal(status == UpdateStatus.SKIPPED_DEGENERATE, bad)
        ref.update(np.flatnonzero(~bad), A[~bad], s[~bad], step=t)
    np.testing.assert_array_equal(e.counters().degenerate, expect_deg)
    np.testing.assert_array_equal(e.counters().accepted, ref.counters().accepted)
    np.testing.assert_array_equal(e.estimate(), ref.estimate())  # bitwise, every component
    assert np.all(np.isfinite(e.estimate()))


def test_negative_model_entry_beyond_tolerance_is_degenerate():
    e = make(2, 2, 1, estimator="E1")
    A = np.array([[[1.0 + 1e-6, 0.0], [-1e-6, 1.0]]])
    assert e.update([0], A, np.array([0]))[0] == UpdateStatus.SKIPPED_DEGENERATE


# ----------------------------------------------------------------------------- bad input
def test_bad_input_raises_and_leaves_state_unchanged():
    D, S = 3, 4
    e = make(D, S, 13, estimator="E1")
    rng = np.random.default_rng(1)
    A = random_models(rng, 2, S, D)
    e.update([0, 12], A, np.array([0, 1]))
    before = (e.estimate(), e.counters(), e.running_average())
    cases = [
        (dict(indices=[0, 13], models=A, symbols=np.array([0, 1])), "component 13"),
        (dict(indices=[-1, 2], models=A, symbols=np.array([0, 1])), "component -1"),
        (dict(indices=[12, 12], models=A, symbols=np.array([0, 1])), "component 12"),
        (dict(indices=[0, 1], models=A[:, :3], symbols=np.array([0, 1])), "shape"),
        (dict(indices=[0, 1], models=A, symbols=np.array([0, 1, 2])), "symbols"),
        (dict(indices=[0, 1], models=A, symbols=np.array([0.0, 1.0])), "integers"),
        (dict(indices=np.array([0.0, 1.0]), models=A, symbols=np.array([0, 1])), "integers"),
        (dict(indices=[[0, 1]], models=A, symbols=np.array([0, 1])), "1-D"),
    ]
    for kw, words in cases:
        with pytest.raises(DataError, match=words) as exc:
            e.update(**kw, step=7)
        assert "step 7" in str(exc.value)
    after = (e.estimate(), e.counters(), e.running_average())
    np.testing.assert_array_equal(before[0], after[0])
    for f in ("accepted", "rejected", "degenerate"):
        np.testing.assert_array_equal(getattr(before[1], f), getattr(after[1], f))
    np.testing.assert_array_equal(before[2][0], after[2][0])
    with pytest.raises(DataError, match="component 99"):
        e.estimate([99])


def test_add_components_validation():
    e = DiscreteComponentEstimator(4, 5)
    with pytest.raises(DataError, match="n_states"):
        e.add_components([5], [5])
    with pytest.raises(DataError, match="n_symbols"):
        e.add_components([3], [2])
    with pytest.raises(DataError, match="integers"):
        e.add_components([3.0], [4.0])
    with pytest.raises(ValueError, match="max_symbols"):
        DiscreteComponentEstimator(4, 3)
    assert e.n_components == 0


@pytest.mark.parametrize("kw", [dict(estimator="E3"), dict(step_size="sqrt"),
                                dict(step_size="power", step_alpha=0.5),
                                dict(step_size="power", step_alpha=1.2),
                                dict(step_size="power", step_c=2.0),
                                dict(step_size="power", step_c=0.0),
                                dict(step_size="power", step_n0=-1.0),
                                dict(gate_epsilon=0.5), dict(gate_epsilon=-0.1),
                                dict(model_tol=0.0), dict(solver_tol=0.0),
                                dict(solver_max_iter=0), dict(gate="yes")])
def test_config_validation(kw):
    with pytest.raises(ValueError):
        EstimatorConfig(**kw)


def test_power_schedule_values_and_e1_recursion():
    cfg = EstimatorConfig(step_size="power", step_c=2.0, step_n0=3.0, step_alpha=0.75)
    n = np.array([1, 2, 10])
    np.testing.assert_allclose(cfg.step_sizes(n), 2.0 / (n + 3.0) ** 0.75)
    np.testing.assert_allclose(EstimatorConfig().step_sizes(n), 1.0 / n)
    e = DiscreteComponentEstimator(2, 3, cfg)
    e.add_components([2], [3])
    rng = np.random.default_rng(0)
    Aref, bref = np.zeros((3, 2)), np.zeros(3)
    for k in range(1, 6):
        A = random_models(rng, 1, 3, 2)
        s = np.array([k % 3])
        e.update([0], A, s)
        g = 2.0 / (k + 3.0) ** 0.75
        Aref = (1 - g) * Aref + g * A[0]  # eq. 11
        bref = (1 - g) * bref + g * np.eye(3)[s[0]]  # eq. 12
    Ar, br = e.running_average([0])
    np.testing.assert_allclose(Ar[0], Aref, atol=1e-15)
    np.testing.assert_allclose(br[0], bref, atol=1e-15)


def test_e2_single_step_values():
    """One hand-computed step of each E2 form from the uniform start (g = 1)."""
    A = np.array([[[0.8, 0.1], [0.1, 0.7], [0.1, 0.2]]])  # S = 3 (one 'other'), D = 2
    P0 = np.array([0.5, 0.5])
    e = one_hot([0], 3)[0]
    expect = {
        "E2": project_simplex(P0 + (e[:2] - A[0, :2] @ P0)),
        "E2_printed": project_simplex(e[:2] - A[0, :2] @ P0),
        "E2_lsq": project_simplex(P0 + A[0].T @ (e - A[0] @ P0)),
    }
    for name, val in expect.items():
        est = make(2, 3, 1, estimator=name)
        est.update([0], A, np.array([0]))
        np.testing.assert_allclose(est.estimate()[0], val, atol=1e-15, err_msg=name)


# ----------------------------------------------------------------------------- state
def test_initial_estimate_uniform_and_padding_zero():
    e = DiscreteComponentEstimator(5, 6, EstimatorConfig(estimator="E1"))
    e.add_components([1, 3, 5], [2, 3, 6])
    P = e.estimate()
    np.testing.assert_allclose(P, [[1, 0, 0, 0, 0], [1 / 3, 1 / 3, 1 / 3, 0, 0], [0.2] * 5])
    np.testing.assert_array_equal(e.n_states(), [1, 3, 5])
    np.testing.assert_array_equal(e.n_symbols(), [2, 3, 6])


@pytest.mark.parametrize("name", ESTIMATORS)
def test_deterministic_and_query_history_independent(name):
    def run(query_every_step):
        rng = np.random.default_rng(99)
        D, S, n = 5, 6, 10
        pstar = targets(rng, n // 2, D)
        e = make(D, S, n, estimator=name)
        for t in range(100):
            obs = np.flatnonzero(rng.random(n) < 0.5)
            A = random_models(rng, obs.size, S, D, low=0.45)
            e.update(obs, A, sample_symbols(rng, A, pstar[obs]), step=t)
            if query_every_step:
                e.estimate(obs)
        return e.estimate(), e.counters()

    (P1, c1), (P2, c2), (P3, _) = run(False), run(False), run(True)
    np.testing.assert_array_equal(P1, P2)
    np.testing.assert_array_equal(c1.accepted, c2.accepted)
    np.testing.assert_array_equal(P1, P3)


@pytest.mark.parametrize("name", ["E1", "E2"])
def test_independent_of_number_of_components(name):
    """Same observed updates with M = 10 and M = 100,000 activated: identical estimates."""
    D, S, T = 5, 6, 60
    small = make(D, S, 10, estimator=name)
    big = DiscreteComponentEstimator(D, S, EstimatorConfig(estimator=name))
    for _ in range(4):  # activated in chunks, storage grows geometrically
        big.add_components(np.full(25_000, D), np.full(25_000, S))
    assert big.n_components == 100_000
    where = np.arange(10) * 9_999 + 17  # the 10 observed components' indices in the big one
    rng = np.random.default_rng(4)
    pstar = targets(rng, 5, D)
    for t in range(T):
        obs = np.flatnonzero(rng.random(10) < 0.6)
        A = random_models(rng, obs.size, S, D)
        s = sample_symbols(rng, A, pstar[obs])
        np.testing.assert_array_equal(small.update(obs, A, s, step=t),
                                      big.update(where[obs], A, s, step=t))
    np.testing.assert_array_equal(small.estimate(), big.estimate(where))
    np.testing.assert_array_equal(small.counters().accepted, big.counters(where).accepted)
    others = np.setdiff1d(np.arange(0, 100_000, 997), where)
    np.testing.assert_array_equal(big.estimate(others), np.full((others.size, D), 0.2))
    assert np.all(big.counters(others).accepted == 0)


def test_growth_preserves_state():
    D, S = 3, 4
    e = make(D, S, 5, estimator="E1")
    rng = np.random.default_rng(0)
    for _ in range(10):
        A = random_models(rng, 5, S, D)
        e.update(np.arange(5), A, rng.integers(0, S, 5))
    P, (Ar, br) = e.estimate(), e.running_average()
    new = e.add_components(np.full(1000, D), np.full(1000, S))
    np.testing.assert_array_equal(new, np.arange(5, 1005))
    np.testing.assert_array_equal(e.estimate(np.arange(5)), P)
    np.testing.assert_array_equal(e.running_average(np.arange(5))[0], Ar)
    np.testing.assert_array_equal(e.running_average(np.arange(5))[1], br)
    np.testing.assert_allclose(e.estimate(new), 1 / 3)


def test_empty_update_is_a_no_op():
    e = make(3, 4, 2, estimator="E1")
    out = e.update(np.zeros(0, dtype=int), np.zeros((0, 4, 3)), np.zeros(0, dtype=int))
    assert out.shape == (0,)
    assert np.all(e.counters().accepted == 0)


def test_unconverged_e1_solve_is_flagged(monkeypatch):
    """A solve that misses its tolerance is reported (warning + flags), never silent."""
    real = est_mod.simplex_lstsq

    def fake(A, b, mask, **kw):
        P, info = real(A, b, mask, **kw)
        conv = np.zeros_like(info.converged)
        conv[1:] = True
        return P, LstsqInfo(info.iterations, np.where(conv, info.gap, 1.0), info.kkt_residual,
                            info.objective, conv, info.tol)

    monkeypatch.setattr(est_mod, "simplex_lstsq", fake)
    e = make(3, 4, 3, estimator="E1")
    rng = np.random.default_rng(0)
    e.update([0, 1, 2], random_models(rng, 3, 4, 3), np.array([0, 1, 2]))
    with pytest.warns(SimplexSolverWarning, match="component 0"):
        e.estimate()
    np.testing.assert_array_equal(e.solver_converged(), [False, True, True])
    np.testing.assert_array_equal(e.last_solve.indices, [0, 1, 2])
    assert not e.last_solve.info.converged[0]


def test_e1_running_average_only_for_e1():
    with pytest.raises(ValueError, match="E1"):
        make(3, 3, 1, estimator="E2").running_average()


def test_gate_margin_raises_the_threshold_per_observation():
    """The front end's stated near-field model error is added to the gate's 0.5 + eps."""
    from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig, UpdateStatus
    est = DiscreteComponentEstimator(2, 2, EstimatorConfig())
    est.add_components(np.array([2, 2]))
    A = np.array([[[0.52, 0.48], [0.48, 0.52]]] * 2)
    st = est.update(np.array([0, 1]), A, np.array([0, 1]), gate_margin=np.array([0.0, 0.03]))
    assert st.tolist() == [UpdateStatus.ACCEPTED, UpdateStatus.REJECTED_GATE]
    with pytest.raises(DataError, match="gate_margin"):
        est.update(np.array([0]), A[:1], np.array([0]), gate_margin=np.array([-0.1]))
