"""Shared motion and sensor models: values, Jacobians (numerical), gtsam cross-checks."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid import models as m
from tests._hyp import examples


def _random_poses(rng, n):
    return np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n),
                            rng.uniform(-np.pi, np.pi, n)])


class TestWrap:
    def test_range_and_endpoints(self):
        a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, 1e-17, -1e-17])
        w = m.wrap_angle(a)
        assert np.all(w > -np.pi) and np.all(w <= np.pi)
        assert w[0] == np.pi and w[1] == np.pi
        np.testing.assert_allclose(w[2:4], np.pi)
        assert w[4] == 0.0

    @given(st.floats(-1e3, 1e3))
    def test_wrap_is_congruent(self, a):
        w = float(m.wrap_angle(a))
        assert -np.pi < w <= np.pi
        k = (a - w) / (2 * np.pi)
        assert abs(k - round(k)) < 1e-9


class TestCompose:
    def test_matches_gtsam_pose2(self):
        rng = np.random.default_rng(1)
        for pose, u in zip(_random_poses(rng, 50), _random_poses(rng, 50), strict=True):
            ref = gtsam.Pose2(*pose).compose(gtsam.Pose2(*u))
            np.testing.assert_allclose(m.compose(pose, u), [ref.x(), ref.y(), ref.theta()],
                                       atol=1e-12)

    def test_between_inverts_compose(self):
        rng = np.random.default_rng(2)
        a, u = _random_poses(rng, 100), _random_poses(rng, 100)
        np.testing.assert_allclose(m.between(a, m.compose(a, u)), u, atol=1e-12)

    def test_jacobians_numerical(self):
        rng = np.random.default_rng(3)
        for pose, u in zip(_random_poses(rng, 30), _random_poses(rng, 30), strict=True):
            _, J_x, J_u = m.compose_jacobians(pose, u)
            ref = m.compose(pose, u)

            # tangent space of the output: the heading difference must be wrapped
            def g(p, q, ref=ref):
                out = m.compose(p, q)
                out[2] = m.wrap_angle(out[2] - ref[2])
                return out
            np.testing.assert_allclose(J_x, numericalDerivative21(g, pose, u), atol=1e-7)
            np.testing.assert_allclose(J_u, numericalDerivative22(g, pose, u), atol=1e-7)

    def test_batched_equals_single(self):
        rng = np.random.default_rng(4)
        a, u = _random_poses(rng, 7), _random_poses(rng, 7)
        new, Jx, Ju = m.compose_jacobians(a, u)
        for i in range(7):
            n1, jx1, ju1 = m.compose_jacobians(a[i], u[i])
            np.testing.assert_array_equal(new[i], n1)
            np.testing.assert_array_equal(Jx[i], jx1)
            np.testing.assert_array_equal(Ju[i], ju1)


class TestChain:
    @settings(max_examples=examples(30), deadline=None)
    @given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(0, 40))
    def test_chain_equals_repeated_compose(self, seed, n):
        rng = np.random.default_rng(seed)
        start = _random_poses(rng, 1)[0]
        u = np.column_stack([rng.normal(0, 2, n), rng.normal(0, 2, n), rng.normal(0, 1.5, n)])
        chain = m.compose_chain(start, u)
        ref = [start]
        for k in range(n):  # the definition, step by step (test code only)
            ref.append(m.compose(ref[-1], u[k]))
        assert chain.shape == (n + 1, 3)
        np.testing.assert_array_equal(chain[0, :2], start[:2])
        np.testing.assert_allclose(chain[:, :2], np.array(ref)[:, :2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(m.wrap_angle(chain[:, 2] - np.array(ref)[:, 2]), 0.0,
                                   atol=1e-9)

    def test_covariance_propagation_matches_numerical_jacobians(self):
        rng = np.random.default_rng(4)
        x, u = _random_poses(rng, 1)[0], np.array([0.7, -0.3, 0.4])
        L = rng.normal(size=(3, 3))
        P, Q = L @ L.T, np.diag([0.01, 0.02, 0.003])
        new, cov = m.compose_with_covariance(x, P, u, Q)
        h = 1e-6
        Jx = np.column_stack([(m.compose(x + h * e, u) - m.compose(x - h * e, u)) / (2 * h)
                              for e in np.eye(3)])
        Ju = np.column_stack([(m.compose(x, u + h * e) - m.compose(x, u - h * e)) / (2 * h)
                              for e in np.eye(3)])
        np.testing.assert_allclose(new, m.compose(x, u), atol=1e-15)
        np.testing.assert_allclose(cov, Jx @ P @ Jx.T + Ju @ Q @ Ju.T, rtol=1e-7, atol=1e-9)
        np.testing.assert_array_equal(cov, cov.T)


class TestRangeBearing:
    def test_known_values(self):
        z = m.range_bearing([1.0, 5.0, -np.pi / 2], [5.0, 5.0])
        np.testing.assert_allclose(z, [4.0, np.pi / 2])
        z = m.range_bearing([0.0, 0.0, 0.0], [-1.0, -1e-30])
        assert z[1] == pytest.approx(-np.pi) or z[1] == pytest.approx(np.pi)
        assert -np.pi < z[1] <= np.pi

    def test_matches_gtsam_bearing_range_factor(self):
        """Our h(pose, l) gives zero BearingRangeFactor2D error, and our residual equals gtsam's."""
        rng = np.random.default_rng(5)
        noise = gtsam.noiseModel.Unit.Create(2)
        for pose in _random_poses(rng, 40):
            lm = pose[:2] + rng.uniform(-20, 20, 2)
            z = m.range_bearing(pose, lm)
            values = gtsam.Values()
            values.insert(0, gtsam.Pose2(*pose))
            values.insert(1, lm)
            f = gtsam.BearingRangeFactor2D(0, 1, gtsam.Rot2(z[1]), z[0], noise)
            assert f.error(values) < 1e-18
            # a perturbed measurement: gtsam's whitened error = our (wrapped) residual
            zp = z + rng.normal(0, [0.3, 0.2])
            fp = gtsam.BearingRangeFactor2D(0, 1, gtsam.Rot2(zp[1]), zp[0], noise)
            resid = np.array(fp.unwhitenedError(values))  # (bearing, range) order in gtsam
            ours = np.array([m.wrap_angle(z[1] - zp[1]), z[0] - zp[0]])
            np.testing.assert_allclose(resid, ours, atol=1e-9)

    def test_jacobians_numerical(self):
        rng = np.random.default_rng(6)
        for pose in _random_poses(rng, 30):
            lm = pose[:2] + rng.uniform(0.5, 5, 2) * rng.choice([-1, 1], 2)
            z, H_x, H_l = m.range_bearing_jacobians(pose, lm)

            def h(p, q, z=z):
                out = m.range_bearing(p, q)
                out[1] = m.wrap_angle(out[1] - z[1])
                return out
            np.testing.assert_allclose(H_x, numericalDerivative21(h, pose, lm), atol=1e-7)
            np.testing.assert_allclose(H_l, numericalDerivative22(h, pose, lm), atol=1e-7)

    def test_jacobians_agree_with_gtsam(self):
        rng = np.random.default_rng(7)
        for pose in _random_poses(rng, 20):
            lm = pose[:2] + rng.uniform(1, 10, 2)
            _, H_x, H_l = m.range_bearing_jacobians(pose, lm)
            # gtsam: Pose2 Jacobians are in the body tangent (dx_body, dy_body, dtheta)
            Hb_g, Hl_g = np.zeros((1, 3), order="F"), np.zeros((1, 2), order="F")
            Hr_g, Hlr_g = np.zeros((1, 3), order="F"), np.zeros((1, 2), order="F")
            p = gtsam.Pose2(*pose)
            p.bearing(lm, Hb_g, Hl_g)
            p.range(lm, Hr_g, Hlr_g)
            c, s = np.cos(pose[2]), np.sin(pose[2])
            R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # world tangent = R @ body tangent
            np.testing.assert_allclose(H_x @ R, np.vstack([Hr_g, Hb_g]), atol=1e-9)
            np.testing.assert_allclose(H_l, np.vstack([Hlr_g, Hl_g]), atol=1e-9)

    def test_zero_range_raises(self):
        with pytest.raises(ValueError, match="range is zero"):
            m.range_bearing_jacobians([1.0, 2.0, 0.3], [1.0, 2.0])

    @settings(max_examples=examples(50))
    @given(st.floats(0.1, 50), st.floats(-np.pi, np.pi), st.floats(-5, 5), st.floats(-5, 5),
           st.floats(-np.pi, np.pi))
    def test_inverse_roundtrip(self, r, b, x, y, phi):
        pose = np.array([x, y, phi])
        lm = m.inverse_range_bearing(pose, [r, b])
        z = m.range_bearing(pose, lm)
        assert z[0] == pytest.approx(r, rel=1e-9, abs=1e-9)
        assert abs(float(m.wrap_angle(z[1] - b))) < 1e-9

    def test_inverse_jacobians_numerical(self):
        rng = np.random.default_rng(8)
        for pose in _random_poses(rng, 30):
            z = np.array([rng.uniform(0.2, 20), rng.uniform(-np.pi, np.pi)])
            _, G_x, G_z = m.inverse_range_bearing_jacobians(pose, z)
            np.testing.assert_allclose(
                G_x, numericalDerivative21(m.inverse_range_bearing, pose, z), atol=1e-6)
            np.testing.assert_allclose(
                G_z, numericalDerivative22(m.inverse_range_bearing, pose, z), atol=1e-6)

    def test_inverse_jacobian_inverts_forward(self):
        rng = np.random.default_rng(9)
        pose = _random_poses(rng, 1)[0]
        z = np.array([3.0, 0.7])
        lm, _, G_z = m.inverse_range_bearing_jacobians(pose, z)
        _, _, H_l = m.range_bearing_jacobians(pose, lm)
        np.testing.assert_allclose(H_l @ G_z, np.eye(2), atol=1e-12)


class TestRangeOnly:
    def test_matches_gtsam_range_factor(self):
        rng = np.random.default_rng(10)
        noise = gtsam.noiseModel.Unit.Create(1)
        for pose in _random_poses(rng, 20):
            lm = pose[:2] + rng.uniform(-20, 20, 2)
            z = m.range_only(pose, lm)
            values = gtsam.Values()
            values.insert(0, gtsam.Pose2(*pose))
            values.insert(1, lm)
            f = gtsam.RangeFactor2D(0, 1, float(z[0]), noise)
            assert f.error(values) < 1e-18

    def test_jacobians_numerical(self):
        rng = np.random.default_rng(11)
        for pose in _random_poses(rng, 20):
            lm = pose[:2] + rng.uniform(0.5, 5, 2)
            z, H_x, H_l = m.range_only_jacobians(pose, lm)
            assert z.shape == (1,)
            np.testing.assert_allclose(H_x, numericalDerivative21(m.range_only, pose, lm),
                                       atol=1e-7)
            np.testing.assert_allclose(H_l, numericalDerivative22(m.range_only, pose, lm),
                                       atol=1e-7)
