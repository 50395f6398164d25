"""Bivariate normal helpers and the compiled lattice kernel (hybrid.bivariate).

References: scipy's ``owens_t`` (Patefield-Tandy, an independent implementation),
Owen's closed forms ``T(0, a) = atan(a) / (2 pi)`` and ``T(h, 1) = Phi(h) Phi(-h) / 2``,
the factorisation of an uncorrelated Gaussian into two 1-D box convolutions, and the
numpy reference path (scipy-based), which the numba kernel must match to 1e-12.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.special import ndtr
from scipy.special import owens_t as scipy_owens_t

from hybrid import bivariate as bv
from tests._hyp import examples

needs_numba = pytest.mark.skipif(bv._nb is None, reason="numba not installed")

finite_h = st.floats(-60.0, 60.0, allow_nan=False)
tiny_or_big = st.floats(1e-300, 1e300, allow_nan=False).map(float)
any_a = st.one_of(st.floats(-50.0, 50.0, allow_nan=False), tiny_or_big,
                  tiny_or_big.map(lambda x: -x),
                  st.sampled_from([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, 1 + 1e-15, 1 - 1e-15]))


# ----------------------------------------------------------------------------- Owen's T
@needs_numba
@settings(max_examples=examples(400), deadline=None)
@given(h=st.one_of(finite_h, st.sampled_from([0.0, 1e-300, 9.0, 40.0, np.inf, -np.inf])), a=any_a)
def test_owens_t_kernel_matches_scipy(h, a):
    ours = float(bv.owens_t(h, a, kernel="numba"))
    ref = float(scipy_owens_t(h, a))
    assert abs(ours - ref) <= 1e-12, (h, a, ours, ref)


@needs_numba
def test_owens_t_kernel_dense_grid_and_closed_forms():
    rng = np.random.default_rng(3)
    h = np.concatenate([rng.uniform(-12, 12, 20000), rng.normal(0, 0.5, 20000)])
    a = np.concatenate([rng.uniform(-3, 3, 20000), 10.0 ** rng.uniform(-8, 8, 20000)])
    err = np.abs(bv.owens_t(h, a, kernel="numba") - scipy_owens_t(h, a))
    assert err.max() < 1e-15
    x = np.linspace(-6, 6, 101)
    np.testing.assert_allclose(bv.owens_t(0.0, x, kernel="numba"),
                               np.arctan(x) / (2 * np.pi), rtol=0, atol=1e-16)
    np.testing.assert_allclose(bv.owens_t(x, 1.0, kernel="numba"),
                               0.5 * ndtr(x) * ndtr(-x), rtol=0, atol=1e-16)
    assert np.all(bv.owens_t(x, 0.0, kernel="numba") == 0.0)
    with pytest.raises(ValueError, match="NaN"):
        bv.owens_t(np.nan, 1.0, kernel="numba")


# ----------------------------------------------------------------------------- Phi2 tail cut
corr = st.one_of(st.floats(-0.999999, 0.999999),
                 st.sampled_from([0.0, 0.3, -0.3, 0.75, -0.75, 0.925, -0.925, 0.9999999]))


subnormal = st.sampled_from([5e-324, -5e-324, 1e-310, -1e-310, 2.2250738585072014e-308])


@needs_numba
@settings(max_examples=examples(400), deadline=None)
@given(h=st.one_of(st.floats(-12, 12), subnormal,
                   st.sampled_from([0.0, 1e-300, -9.0, 9.0])),
       k=st.one_of(st.floats(-12, 12), subnormal,
                   st.sampled_from([0.0, -1e-300, -9.0, 9.0])), r=corr)
# Found by hypothesis on another machine: the numpy path's a_k = (h - r k) / (k q)
# underflowed to 0 at a subnormal k (0.25 instead of 1/3).
@example(h=0.0, k=5e-324, r=0.5)
@example(h=0.0, k=5e-324, r=0.95)   # the same underflow in the kernel's Owen branch
@example(h=5e-324, k=0.0, r=-0.5)
def test_phi2_kernel_matches_numpy(h, k, r):
    q = np.sqrt((1 - r) * (1 + r))
    a = float(bv.bvn_cdf_tail_cut(h, k, r, q, kernel="numba"))
    b = float(bv.bvn_cdf_tail_cut(h, k, r, q, kernel="numpy"))
    assert abs(a - b) <= 1e-12, (h, k, r, a, b)


@pytest.mark.parametrize("kern", ["numpy"] + (["numba"] if bv._nb is not None else []))
@pytest.mark.parametrize("r", [-0.99, -0.95, -0.5, 0.0, 0.3, 0.5, 0.8, 0.95, 0.99])
@pytest.mark.parametrize("tiny", [5e-324, -5e-324, 1e-310, -1e-310, 1e-300])
def test_phi2_continuous_at_subnormal_arguments(kern, r, tiny):
    """``Phi2(0, tiny; r)`` and ``Phi2(tiny, 0; r)`` equal ``Phi2(0, 0; r) = 1/4 +
    asin(r) / (2 pi)`` to 1e-15 (the density is bounded: the change is below |tiny|)."""
    q = np.sqrt((1 - r) * (1 + r))
    ref = 0.25 + np.arcsin(r) / (2 * np.pi)
    for h, k in ((0.0, tiny), (tiny, 0.0), (tiny, tiny), (tiny, -tiny)):
        got = float(bv.bvn_cdf_tail_cut(h, k, r, q, kernel=kern))
        assert abs(got - ref) <= 1e-15, (kern, h, k, r, got, ref)


def test_tail_cut_agrees_with_full_cdf():
    rng = np.random.default_rng(5)
    h, k = rng.uniform(-15, 15, (2, 5000))
    r = rng.uniform(-0.999, 0.999, 5000)
    q = np.sqrt((1 - r) * (1 + r))
    full = bv.bvn_cdf(h, k, r)
    for kern in ("numpy",) + (("numba",) if bv._nb is not None else ()):
        assert np.abs(bv.bvn_cdf_tail_cut(h, k, r, q, kernel=kern) - full).max() < 1e-15


# ----------------------------------------------------------------------------- cell lattice
def _lattice(rng, U, nx, ny, scale):
    X = np.sort(rng.normal(0, 2, (U, nx)), axis=1)
    Y = np.sort(rng.normal(0, 2, (U, ny)), axis=1)
    mx, my = rng.normal(0, 0.5, (2, U))
    sx, sy = scale * rng.uniform(0.05, 1.0, (2, U))
    r = rng.uniform(-1, 1, U) ** 3
    r[:5] = [0.999999, -0.999999, 0.95, 0.5, 0.0][: min(5, U)]
    q = np.sqrt((1 - r) * (1 + r))
    return X, Y, mx, my, sx, sy, r, q


@needs_numba
@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), nx=st.integers(3, 9), ny=st.integers(3, 9),
       scale=st.floats(0.01, 3.0), wx=st.floats(0.1, 2.0), wy=st.floats(0.1, 2.0))
def test_cell_probs_kernel_matches_numpy_on_random_lattices(seed, nx, ny, scale, wx, wy):
    args = _lattice(np.random.default_rng(seed), 40, nx, ny, scale)
    a = bv.cell_probs(*args, wx, wy, kernel="numba")
    b = bv.cell_probs(*args, wx, wy, kernel="numpy")
    assert a.shape == b.shape == (40, ny - 2, nx - 2)
    assert np.abs(a - b).max() <= 1e-12


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_cell_probs_uncorrelated_factorise_into_1d_box_convolutions(kernel):
    # r = 0: P(cell) = p_x * p_y with p the 1-D second difference of
    # psi1(X) = E[(X - e)^+] = s (h Phi(h) + phi(h)), divided by the cell side.
    rng = np.random.default_rng(11)
    U, w = 30, 0.5
    X = np.broadcast_to((np.arange(9) - 4) * w, (U, 9))
    Y = X + 0.0
    mx, my = rng.uniform(-0.3, 0.3, (2, U))
    sx, sy = rng.uniform(0.02, 1.5, (2, U))
    zero = np.zeros(U)

    def one_d(m, s):
        h = (X - m[:, None]) / s[:, None]
        psi1 = s[:, None] * (h * ndtr(h) + bv.npdf(h))
        return (psi1[:, :-2] - 2 * psi1[:, 1:-1] + psi1[:, 2:]) / w

    ref = one_d(my, sy)[:, :, None] * one_d(mx, sx)[:, None, :]
    got = bv.cell_probs(X, Y, mx, my, sx, sy, zero, zero + 1.0, w, w, kernel=kernel)
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-13)


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_cell_probs_sum_to_one_on_a_covering_lattice(kernel):
    # A uniform cell convolved with a Gaussian: the probabilities over a lattice covering
    # +-12 sd sum to one (telescoping of the second differences).
    w = 0.25
    X = ((np.arange(-60, 61)) * w)[None, :]
    r = np.array([0.0, 0.6, -0.97])
    got = bv.cell_probs(X, X, np.array([0.1, -0.2, 0.0]), np.array([0.0, 0.3, 0.05]),
                        np.full(3, 0.4), np.array([0.3, 0.8, 0.5]), r,
                        np.sqrt((1 - r) * (1 + r)), w, w, kernel=kernel)
    np.testing.assert_allclose(got.sum(axis=(1, 2)), 1.0, atol=1e-12)


def test_kernel_selection_errors():
    with pytest.raises(ValueError, match="kernel must be one of"):
        bv.cell_probs(np.zeros((1, 3)), np.zeros((1, 3)), [0.0], [0.0], [1.0], [1.0], [0.0],
                      [1.0], 1.0, 1.0, kernel="fortran")
    code = "import hybrid.bivariate as b; print(b.KERNEL)"
    root = str(Path(__file__).resolve().parents[1])    # the tree under test, first on the path
    env = {**os.environ, "PYTHONPATH": root}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**env, "SPLAM_KERNEL": "cuda"}, cwd=root)
    assert res.returncode != 0 and "SPLAM_KERNEL must be one of" in res.stderr
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**env, "SPLAM_KERNEL": "numpy"}, cwd=root)
    assert res.returncode == 0 and res.stdout.strip() == "numpy"


# ----------------------------------------------------------------------------- end to end
@needs_numba
@pytest.mark.parametrize("geometry", ["column", "block"])
@pytest.mark.parametrize("heading_kernels", [1, 9])
def test_observation_models_kernel_matches_numpy_path(monkeypatch, geometry, heading_kernels):
    # The compiled lattice, error moments and direction moments against the numpy path,
    # for both versions of eq. 8, correlated pose-heading covariance.
    from hybrid.belief import pose_belief
    from hybrid.cells import candidate_blocks
    from hybrid.data import Grid
    from hybrid.obsmodel import (
        ObsModelOptions,
        observation_models_faithful,
        observation_models_fast,
    )

    grid = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)
    rng = np.random.default_rng(7)
    cand, _ = candidate_blocks(grid, rng.uniform(0.5, 9.5, (12, 2)), 2)
    R = np.broadcast_to(np.diag([0.05 ** 2, np.deg2rad(1.0) ** 2]), (12, 2, 2))
    mu = np.array([5.0, 5.0, 0.3])
    P = np.array([[0.04, 0.01, 0.0012], [0.01, 0.04, -0.0006], [0.0012, -0.0006, 0.1 ** 2]])
    b = pose_belief(mu[:2], P[:2, :2], grid, min_mass=1e-3)
    out = {}
    for kern in ("numba", "numpy"):
        monkeypatch.setattr(bv, "KERNEL", kern)
        opt = ObsModelOptions(geometry=geometry, heading_kernels=heading_kernels)
        out[kern] = (observation_models_fast(grid, mu, P, cand, R, opt).A,
                     observation_models_faithful(grid, mu, P, b, cand, R, opt).A)
    for a, c in zip(out["numba"], out["numpy"], strict=True):
        assert np.abs(a - c).max() <= 1e-12
