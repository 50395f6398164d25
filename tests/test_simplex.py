"""Simplex projection and simplex-constrained least squares: properties and references."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import minimize

from hybrid.simplex import frank_wolfe_gap, project_simplex, simplex_lstsq
from tests._hyp import examples

# ----------------------------------------------------------------------------- strategies
finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@st.composite
def vectors_and_masks(draw, max_rows=4, max_d=12):
    rows = draw(st.integers(1, max_rows))
    d = draw(st.integers(1, max_d))
    v = draw(hnp.arrays(float, (rows, d), elements=finite))
    mask = draw(hnp.arrays(bool, (rows, d)))
    mask[np.arange(rows), draw(st.integers(0, d - 1))] = True  # at least one valid entry
    return v, mask


@st.composite
def lstsq_problems(draw, max_n=3, max_d=6, max_m=8):
    n = draw(st.integers(1, max_n))
    d = draw(st.integers(1, max_d))
    m = draw(st.integers(1, max_m))
    A = draw(hnp.arrays(float, (n, m, d), elements=st.floats(-3.0, 3.0)))
    b = draw(hnp.arrays(float, (n, m), elements=st.floats(-3.0, 3.0)))
    mask = draw(hnp.arrays(bool, (n, d)))
    mask[np.arange(n), draw(st.integers(0, d - 1))] = True
    return A, b, mask


def _brute_force(A, b):
    """Exact simplex LS by enumerating supports (KKT on each support); small D only."""
    d = A.shape[1]
    best_f, best_p = np.inf, None
    for r in range(1, d + 1):
        for F in itertools.combinations(range(d), r):
            F = list(F)
            K = np.zeros((r + 1, r + 1))
            K[:r, :r] = A[:, F].T @ A[:, F]
            K[:r, r] = -1.0
            K[r, :r] = 1.0
            rhs = np.r_[A[:, F].T @ b, 1.0]
            x = np.linalg.lstsq(K, rhs, rcond=None)[0][:r]
            if np.all(x >= -1e-12) and abs(K[r, :r] @ x - 1) < 1e-9:
                p = np.zeros(d)
                p[F] = np.maximum(x, 0) / np.maximum(x, 0).sum()
                f = 0.5 * np.sum((A @ p - b) ** 2)
                if f < best_f:
                    best_f, best_p = f, p
    return best_f, best_p


# ----------------------------------------------------------------------------- projection
class TestProjection:
    @settings(max_examples=examples(150), deadline=None)
    @given(vectors_and_masks())
    def test_on_simplex_and_zero_off_mask(self, vm):
        v, mask = vm
        p = project_simplex(v, mask)
        assert p.shape == v.shape
        assert np.all(p >= 0.0)
        assert np.all(p[~mask] == 0.0)
        np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-12)

    @settings(max_examples=examples(150), deadline=None)
    @given(vectors_and_masks())
    def test_idempotent(self, vm):
        v, mask = vm
        p = project_simplex(v, mask)
        np.testing.assert_allclose(project_simplex(p, mask), p, atol=1e-13)

    @settings(max_examples=examples(150), deadline=None)
    @given(vectors_and_masks())
    def test_optimality_variational_inequality(self, vm):
        # p = Pi(v) iff <v - p, q - p> <= 0 for every q in the simplex; the simplex is the
        # convex hull of its vertices, so it suffices to check q = e_i for valid i.
        v, mask = vm
        p = project_simplex(v, mask)
        r = v - p
        vertex_terms = np.where(mask, r, -np.inf)  # <r, e_i>
        lhs = vertex_terms.max(-1) - np.sum(np.where(mask, r * p, 0.0), -1)
        assert np.all(lhs <= 1e-10 * (1 + np.abs(v).max()))

    @settings(max_examples=examples(150), deadline=None)
    @given(vectors_and_masks())
    def test_threshold_characterisation(self, vm):
        # p_i = max(v_i - theta, 0) for one theta per row
        v, mask = vm
        p = project_simplex(v, mask)
        scale = 1e-11 * (1 + np.abs(v).max())
        for row in range(v.shape[0]):
            on = mask[row] & (p[row] > 0)
            assert on.any()
            theta = v[row, on] - p[row, on]
            assert np.ptp(theta) <= scale
            off = mask[row] & (p[row] == 0)
            assert np.all(v[row, off] <= theta.mean() + scale)

    @settings(max_examples=examples(100), deadline=None)
    @given(vectors_and_masks())
    def test_mask_equals_compressed_projection(self, vm):
        v, mask = vm
        p = project_simplex(v, mask)
        for row in range(v.shape[0]):
            np.testing.assert_allclose(p[row, mask[row]], project_simplex(v[row, mask[row]]),
                                       atol=1e-14)

    def test_batched_leading_dims_and_known_values(self):
        v = np.array([[[0.5, 0.5, 0.0], [2.0, 0.0, 0.0]], [[1.0, 1.0, 1.0], [0.2, 0.1, -5.0]]])
        p = project_simplex(v)
        expect = np.array([[[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]],
                           [[1 / 3, 1 / 3, 1 / 3], [0.55, 0.45, 0.0]]])
        np.testing.assert_allclose(p, expect, atol=1e-15)
        # broadcast mask, ignored NaN off the mask
        vm = np.array([[0.3, np.nan, 0.9]])
        np.testing.assert_allclose(project_simplex(vm, np.array([True, False, True])),
                                   [[0.2, 0.0, 0.8]], atol=1e-15)

    def test_matches_scipy_qp(self):
        rng = np.random.default_rng(3)
        for _ in range(20):
            v = rng.normal(size=6) * 2
            res = minimize(lambda x, v=v: 0.5 * np.sum((x - v) ** 2), np.full(6, 1 / 6),
                           jac=lambda x, v=v: x - v, method="SLSQP", bounds=[(0, 1)] * 6,
                           constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1,
                                         "jac": lambda x: np.ones_like(x)}],
                           options={"ftol": 1e-15, "maxiter": 500})
            np.testing.assert_allclose(project_simplex(v), res.x, atol=1e-6)

    @pytest.mark.parametrize("bad", [np.array([np.nan, 1.0]), np.array([np.inf, 0.0]),
                                     np.zeros((2, 0))])
    def test_bad_input(self, bad):
        with pytest.raises(ValueError):
            project_simplex(bad)

    def test_empty_mask_row_rejected(self):
        with pytest.raises(ValueError, match="at least one"):
            project_simplex(np.ones((2, 3)), np.array([[True, False, False], [False] * 3]))
        with pytest.raises(ValueError, match="boolean"):
            project_simplex(np.ones(3), np.array([1, 0, 1]))


# ----------------------------------------------------------------------------- lstsq
def _grad(A, b, P):
    return np.einsum("nmd,nm->nd", A, np.einsum("nmd,nd->nm", A, P) - b)


class TestSimplexLstsq:
    @settings(max_examples=examples(150), deadline=None)
    @given(lstsq_problems())
    def test_kkt_conditions(self, prob):
        A, b, mask = prob
        P, info = simplex_lstsq(A, b, mask, tol=1e-11)
        assert info.all_converged
        assert np.all(P >= 0) and np.all(P[~mask] == 0)
        np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-12)
        Am = np.where(mask[:, None, :], A, 0.0)
        g = _grad(Am, b, P)
        lam = np.min(np.where(mask, g, np.inf), axis=-1, keepdims=True)
        # g_i >= lambda everywhere (by construction of lambda) and complementarity:
        # sum_i p_i (g_i - lambda) <= tol, so g_i = lambda (to tol / p_i) where p_i > 0.
        comp = np.sum(np.where(mask, P * (g - lam), 0.0), -1)
        assert np.all(comp <= 1e-11 + 1e-14 * (1 + np.abs(g).max()))
        np.testing.assert_allclose(comp, info.gap, atol=1e-12)
        big = mask & (P > 1e-3)
        assert np.all(np.abs(g - lam)[big] <= 1e-8 + 1e-12 * np.abs(g).max())

    @settings(max_examples=examples(80), deadline=None)
    @given(lstsq_problems(max_n=2, max_d=5, max_m=7))
    def test_matches_support_enumeration(self, prob):
        A, b, mask = prob
        P, info = simplex_lstsq(A, b, mask, tol=1e-12)
        for i in range(A.shape[0]):
            cols = np.flatnonzero(mask[i])
            f_ref, _ = _brute_force(A[i][:, cols], b[i])
            assert info.objective[i] <= f_ref + 1e-11 * (1 + f_ref)
            assert info.objective[i] >= f_ref - 1e-9 * (1 + f_ref)  # the reference is exact

    def test_matches_brute_force_solution_when_unique(self):
        rng = np.random.default_rng(11)
        A = rng.random((300, 6, 5))  # full column rank almost surely: unique minimiser
        b = rng.random((300, 6)) * 1.5 - 0.25
        P, info = simplex_lstsq(A, b)
        assert info.all_converged
        for i in range(A.shape[0]):
            _, p_ref = _brute_force(A[i], b[i])
            np.testing.assert_allclose(P[i], p_ref, atol=1e-9)

    def test_matches_scipy_slsqp(self):
        rng = np.random.default_rng(5)
        A = rng.random((30, 8, 6))
        b = rng.random((30, 8))
        P, info = simplex_lstsq(A, b)
        for i in range(30):
            res = minimize(lambda x, i=i: 0.5 * np.sum((A[i] @ x - b[i]) ** 2), np.full(6, 1 / 6),
                           jac=lambda x, i=i: A[i].T @ (A[i] @ x - b[i]), method="SLSQP",
                           bounds=[(0, 1)] * 6,
                           constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1,
                                         "jac": lambda x: np.ones_like(x)}],
                           options={"ftol": 1e-15, "maxiter": 1000})
            f_scipy = 0.5 * np.sum((A[i] @ np.clip(res.x, 0, None) - b[i]) ** 2)
            assert info.objective[i] <= f_scipy + 1e-12
            np.testing.assert_allclose(P[i], res.x, atol=1e-5)

    def test_ragged_equals_compressed(self):
        rng = np.random.default_rng(2)
        d = 9
        A = rng.random((40, d + 1, d))
        b = rng.dirichlet(np.ones(d + 1), size=40)
        k = rng.integers(1, d + 1, size=40)
        mask = np.arange(d) < k[:, None]
        A_garbage = np.where(mask[:, None, :], A, 1e6)  # off-mask columns must be ignored
        P, info = simplex_lstsq(A_garbage, b, mask)
        assert info.all_converged and np.all(P[~mask] == 0)
        for i in range(40):
            Pi, _ = simplex_lstsq(A[i:i + 1, :, :k[i]], b[i:i + 1])
            np.testing.assert_allclose(P[i, :k[i]], Pi[0], atol=1e-8)

    def test_batch_independence_and_determinism(self):
        rng = np.random.default_rng(9)
        A = rng.random((50, 10, 9))
        b = rng.random((50, 10))
        P, info = simplex_lstsq(A, b)
        P2, info2 = simplex_lstsq(A, b)
        assert np.array_equal(P, P2) and np.array_equal(info.gap, info2.gap)
        sub = np.array([3, 17, 41])
        Ps, _ = simplex_lstsq(A[sub], b[sub])
        np.testing.assert_allclose(Ps, P[sub], atol=1e-14)

    def test_rank_deficient_and_degenerate_models(self):
        rng = np.random.default_rng(4)
        A = rng.random((20, 6, 5))
        A[:, :, 4] = A[:, :, 3]  # duplicate columns: minimiser not unique
        A[0] = 0.0  # every point optimal
        b = rng.random((20, 6))
        P, info = simplex_lstsq(A, b)
        assert info.all_converged
        for i in range(1, 20):
            f_ref, _ = _brute_force(A[i, :, :4], b[i])  # merge the duplicate column
            assert abs(info.objective[i] - f_ref) <= 1e-9

    def test_unconverged_is_flagged(self):
        # plain FISTA with a 3-iteration budget cannot solve these
        rng = np.random.default_rng(0)
        A = rng.random((4, 12, 10))
        b = rng.random((4, 12))
        P, info = simplex_lstsq(A, b, max_iter=3, active_set=False)
        assert not info.all_converged
        assert np.all(info.gap[~info.converged] > info.tol)
        assert np.all(info.iterations == 3)
        np.testing.assert_allclose(P.sum(-1), 1.0)
        # the gap really certifies f(P) - f*
        _, full = simplex_lstsq(A, b, tol=1e-13)
        assert np.all(info.objective - full.objective <= info.gap + 1e-13)
        assert np.all(info.objective - full.objective >= -1e-13)

    def test_plain_fista_reaches_tolerance(self):
        rng = np.random.default_rng(8)
        d = 6
        A = rng.random((30, d + 1, d))
        b = rng.dirichlet(np.ones(d + 1), size=30)
        P, info = simplex_lstsq(A, b, active_set=False, tol=1e-12, max_iter=20000)
        P2, info2 = simplex_lstsq(A, b, tol=1e-12)
        assert info.all_converged and info2.all_converged
        assert np.all(info.iterations >= info2.iterations)
        assert info.iterations.sum() > info2.iterations.sum()  # the refinement saves iterations
        np.testing.assert_allclose(P, P2, atol=1e-4)

    def test_point_mass_and_exact_fit(self):
        D = 7
        A = np.tile(np.eye(D + 1, D), (3, 1, 1))
        b = np.zeros((3, D + 1))
        b[0, 2] = 1.0  # exact point mass
        b[1, :D] = np.arange(1, D + 1) / np.arange(1, D + 1).sum()  # exact interior
        b[2, D] = 1.0  # all mass on the "other" row: uniform is optimal
        P, info = simplex_lstsq(A, b)
        assert info.all_converged
        np.testing.assert_allclose(P[0], np.eye(D)[2], atol=1e-12)
        np.testing.assert_allclose(P[1], b[1, :D], atol=1e-12)
        np.testing.assert_allclose(P[2], np.full(D, 1 / D), atol=1e-12)

    def test_frank_wolfe_gap_zero_at_optimum_positive_elsewhere(self):
        g = np.array([[1.0, 1.0, 3.0]])
        mask = np.ones((1, 3), bool)
        assert frank_wolfe_gap(g, np.array([[0.5, 0.5, 0.0]]), mask)[0] == 0.0
        assert frank_wolfe_gap(g, np.array([[0.0, 0.5, 0.5]]), mask)[0] == pytest.approx(1.0)

    @pytest.mark.parametrize("kw", [dict(A=np.ones((2, 3)), b=np.ones((2, 3))),
                                    dict(A=np.ones((2, 3, 4)), b=np.ones((2, 4))),
                                    dict(A=np.full((1, 2, 2), np.nan), b=np.ones((1, 2)))])
    def test_bad_input(self, kw):
        with pytest.raises(ValueError):
            simplex_lstsq(**kw)
