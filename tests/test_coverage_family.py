"""The coverage scaling family (issue 6/9, sections 2-3).

What the family claims, checked on small members: constant landmark density in a
growing square, anchors known a priori on the lane lattice (constant anchor density,
so K/M stays constant), at least two anchors in view at nearly every step, a
lawnmower that sees every landmark with a run that grows with the area, a final part
of the run with the map full, and bit-identical data per seed. Then the hybrid maps
a small member as well as the paper scenario asks (P(true cell), RMSE, ATE).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from compare.data.simulate import (
    ANCHOR_SPACING_FACTOR,
    COVERAGE_DENSITY,
    COVERAGE_PASSES,
    ScalingConfig,
    anchors_in_view,
    coverage_lane_spacing,
    lane_lattice_anchors,
    map_growth,
    scaling_family,
    scaling_scenario,
)
from hybrid.data import Dataset

SIZES = (200, 800)


@pytest.fixture(scope="module")
def members() -> dict[int, tuple[ScalingConfig, Dataset]]:
    out = {}
    for M in SIZES:
        cfg = scaling_family("coverage", M)
        out[M] = cfg, scaling_scenario(cfg, rng=np.random.default_rng(3))
    return out


def loop_growth(ds: Dataset, which) -> tuple[np.ndarray, np.ndarray]:
    """Reference for map_growth: a plain loop over the steps."""
    which = set(int(i) for i in which)
    seen: set[int] = set()
    n_map, n_seen = [], []
    for t in range(ds.n_steps):
        ids = {int(i) for i in ds.meas_ids[ds.meas_offsets[t]:ds.meas_offsets[t + 1]]} & which
        seen |= ids
        n_map.append(len(seen))
        n_seen.append(len(ids))
    return np.array(n_map), np.array(n_seen)


# ---------------------------------------------------------------- the rule
class TestRule:
    @pytest.mark.parametrize("M", SIZES)
    def test_counts_ids_side_and_density(self, members, M):
        cfg, ds = members[M]
        K = cfg.n_anchors
        assert cfg.family == "coverage" and cfg.trajectory == "lawnmower"
        assert cfg.anchor_layout == "lanes" and cfg.anchors_known
        assert len(ds.landmark_ids) == M + K
        np.testing.assert_array_equal(ds.anchor_ids, np.arange(K))
        np.testing.assert_array_equal(ds.anchor_positions, ds.true_landmarks[:K])
        side = cfg.cell_size * round(math.sqrt(M / COVERAGE_DENSITY) / cfg.cell_size)
        assert cfg.side == side
        assert abs(M / side**2 - COVERAGE_DENSITY) < 0.01 * COVERAGE_DENSITY
        assert ds.meta["n_mapped"] == M and ds.meta["family"] == "coverage"
        assert ds.meta["k_over_m"] == pytest.approx(K / M)

    @pytest.mark.parametrize("M", SIZES)
    def test_anchor_count_follows_the_stated_rule(self, members, M):
        cfg, _ = members[M]
        R, L = cfg.max_range, cfg.side
        n_lanes = 2 * math.ceil(L / (2 * R))
        n_cols = math.ceil(L / (ANCHOR_SPACING_FACTOR * R))
        assert cfg.lane_spacing == pytest.approx(L / n_lanes)
        assert cfg.n_anchors == (n_lanes // 2) * n_cols

    def test_anchor_density_and_k_over_m_stay_constant(self):
        ratios = []
        for M in (1000, 4000, 10_000, 40_000):
            cfg = scaling_family("coverage", M)
            ratios.append(cfg.n_anchors / M)
            s = cfg.lane_spacing
            a = cfg.side / math.ceil(cfg.side / (ANCHOR_SPACING_FACTOR * cfg.max_range))
            # K / area is the lattice density 1 / (2 s a) up to the rounding of the side
            assert cfg.n_anchors / cfg.side**2 == pytest.approx(1 / (2 * s * a), rel=1e-9)
        assert max(ratios) / min(ratios) < 1.15
        assert 0.14 < min(ratios) and max(ratios) < 0.2  # the README figure: about 17 %

    def test_lattice_geometry(self, members):
        cfg, ds = members[800]
        a = lane_lattice_anchors(cfg)
        lanes = cfg.lane_ys()
        assert lanes.size % 2 == 0
        np.testing.assert_allclose(np.diff(lanes), cfg.lane_spacing)
        rows = np.unique(a[:, 1])
        # one row midway between each pair of lanes (snapped to a cell centre)
        want = 0.5 * (lanes[0::2] + lanes[1::2])
        np.testing.assert_allclose(rows, want, atol=0.5 * cfg.cell_size)
        off = np.mod(a, cfg.cell_size)
        np.testing.assert_allclose(off, 0.5 * cfg.cell_size)  # cell centres
        xs = np.unique(a[:, 0])
        assert np.diff(xs).max() <= ANCHOR_SPACING_FACTOR * cfg.max_range + cfg.cell_size
        # the two-in-view condition along a lane: sqrt((s/2)^2 + a^2) <= R
        pitch = cfg.side / xs.size
        assert math.hypot(0.5 * cfg.lane_spacing, pitch) <= cfg.max_range

    def test_lane_spacing_helper(self):
        assert coverage_lane_spacing(100.0, 6.0) == pytest.approx(100 / 18)
        assert coverage_lane_spacing(12.0, 6.0) == pytest.approx(6.0)
        with pytest.raises(ValueError, match="max_range"):
            coverage_lane_spacing(100.0, 0.0)

    def test_anchor_spacing_and_range_change_the_lattice(self):
        dense = scaling_family("coverage", 1000)
        sparse = scaling_family("coverage", 1000, anchor_spacing=10.0)
        assert sparse.n_anchors == 9 * 10 < dense.n_anchors
        short = scaling_family("coverage", 1000, max_range=4.0)
        assert short.lane_spacing <= 4.0 and short.n_anchors > dense.n_anchors

    def test_family_sets_what_it_sets(self):
        for field, value in (("n_anchors", 9), ("side", 50.0), ("trajectory", "circle"),
                             ("lane_spacing", 3.0), ("anchor_layout", "lattice")):
            with pytest.raises(ValueError, match=field):
                scaling_family("coverage", 1000, **{field: value})

    def test_lanes_layout_checks_the_anchor_count(self):
        cfg = scaling_family("coverage", 200)
        with pytest.raises(ValueError, match=f"{cfg.n_anchors} lattice points"):
            dataclasses.replace(cfg, n_anchors=cfg.n_anchors + 1)

    def test_density_family_uses_the_same_rule(self):
        cfg = scaling_family("density", 5000)
        ref = scaling_family("coverage", 1000)  # the same 100 m square
        assert cfg.side == ref.side and cfg.n_anchors == ref.n_anchors
        assert cfg.n_landmarks == 5000 + cfg.n_anchors
        np.testing.assert_array_equal(lane_lattice_anchors(cfg), lane_lattice_anchors(ref))


# ---------------------------------------------------------------- the data
class TestData:
    @pytest.mark.parametrize("M", SIZES)
    def test_two_anchors_in_view_at_nearly_every_step(self, members, M):
        _, ds = members[M]
        k = anchors_in_view(ds)
        assert k.shape == (ds.n_steps,)
        assert np.mean(k >= 2) >= 0.95  # the misses are lane-end turns
        assert np.mean(k >= 1) >= 0.995
        assert ds.meta["frac_steps_two_anchors_in_view"] == pytest.approx(np.mean(k >= 2))

    @pytest.mark.parametrize("M", SIZES)
    def test_every_landmark_is_seen_and_the_map_is_full_at_the_end(self, members, M):
        _, ds = members[M]
        n_map, n_seen = map_growth(ds)
        assert n_map[-1] == M and ds.meta["n_mapped_seen"] == M
        full = ds.meta["map_full_step"]
        assert n_map[full] == M and (full == 0 or n_map[full - 1] < M)
        # the reverse pass: the last part of the run (at least 15 %) has the map full
        assert full < 0.85 * ds.n_steps
        # the number seen per step stays bounded (about density * pi R^2)
        assert 0.5 * 11.3 < n_seen.mean() < 1.5 * 11.3

    def test_run_length_grows_with_the_area(self, members):
        (c1, d1), (c4, d4) = members[SIZES[0]], members[SIZES[1]]
        area = (c4.side / c1.side) ** 2
        assert 0.8 * area < d4.n_steps / d1.n_steps < 1.2 * area
        # one pass is about side^2 / lane spacing metres, driven at 1 m per step
        one = c4.side**2 / c4.lane_spacing / (c4.speed * c4.dt)
        assert 0.9 * COVERAGE_PASSES * one < d4.n_steps < 1.15 * COVERAGE_PASSES * one

    def test_deterministic_per_seed(self):
        cfg = scaling_family("coverage", 200)
        a = scaling_scenario(cfg, rng=np.random.default_rng(5))
        b = scaling_scenario(cfg, rng=np.random.default_rng(5))
        for f in dataclasses.fields(Dataset):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y), f.name
            else:
                assert x == y, f.name
        c = scaling_scenario(cfg, rng=np.random.default_rng(6))
        assert not np.array_equal(a.true_landmarks, c.true_landmarks)
        assert not np.array_equal(a.meas_z, c.meas_z)

    def test_joint_anchors_are_labelled(self):
        cfg = scaling_family("coverage", 200, anchors_known=False)
        ds = scaling_scenario(cfg, rng=np.random.default_rng(0))
        assert ds.anchor_positions is None
        assert "joint anchors" in ds.name and "O(K^2)" in ds.meta["anchors"]
        known = scaling_scenario(scaling_family("coverage", 200), rng=np.random.default_rng(0))
        assert "known anchors" in known.name and known.meta["anchors"] == "known a priori"
        np.testing.assert_array_equal(ds.meas_z, known.meas_z)  # same data otherwise


# ---------------------------------------------------------------- map_growth
class TestMapGrowth:
    @pytest.mark.parametrize("include_anchors", [False, True])
    def test_matches_a_loop(self, members, include_anchors):
        _, ds = members[200]
        ids = ds.landmark_ids if include_anchors else np.setdiff1d(ds.landmark_ids,
                                                                  ds.anchor_ids)
        n_map, n_seen = map_growth(ds, include_anchors=include_anchors)
        ref_map, ref_seen = loop_growth(ds, ids)
        np.testing.assert_array_equal(n_map, ref_map)
        np.testing.assert_array_equal(n_seen, ref_seen)
        assert n_map.dtype == np.int64 and np.all(np.diff(n_map) >= 0)
        np.testing.assert_array_equal(anchors_in_view(ds), loop_growth(ds, ds.anchor_ids)[1])

    def test_repeated_ids_in_a_step_count_once_and_empty_data(self, members):
        _, ds = members[200]
        K = len(ds.anchor_ids)
        T = ds.n_steps
        # step 0: ids K, K, K+1 and anchor 0; step 2: K+1, K+2; nothing else
        ids = np.array([K, K, K + 1, 0, K + 1, K + 2], dtype=np.int64)
        offsets = np.full(T + 1, 6, dtype=np.int64)
        offsets[0], offsets[1], offsets[2] = 0, 4, 4
        toy = dataclasses.replace(ds, meas_offsets=offsets, meas_ids=ids,
                                  meas_z=np.ones((6, 2)), meas_cov=ds.meas_cov[:6])
        n_map, n_seen = map_growth(toy)
        assert n_seen[:3].tolist() == [2, 0, 2] and n_seen[3:].sum() == 0
        assert n_map[:3].tolist() == [2, 2, 3] and n_map[-1] == 3
        assert anchors_in_view(toy)[:2].tolist() == [1, 0]
        empty = dataclasses.replace(ds, meas_offsets=np.zeros(T + 1, dtype=np.int64),
                                    meas_ids=np.zeros(0, dtype=np.int64),
                                    meas_z=np.zeros((0, 2)), meas_cov=np.zeros((0, 2, 2)))
        n_map, n_seen = map_growth(empty)
        assert n_map.shape == n_seen.shape == (T,) and not n_map.any() and not n_seen.any()


# ---------------------------------------------------------------- accuracy
def test_hybrid_maps_a_small_member_well():
    """Issue 6/9 section 3 at small M: P(true cell) >= 0.9, RMSE <= half a cell."""
    from compare.run.runner import run_method

    cfg = scaling_family("coverage", 300)
    ds = scaling_scenario(cfg, rng=np.random.default_rng(1))
    m = run_method("hybrid", ds, record_every=None).metrics
    assert m["p_true_cell_mean"] >= 0.9
    assert m["lm_rmse"] <= 0.5 * cfg.cell_size
    assert m["ate_rmse"] <= 0.5 * cfg.cell_size  # the pose stays well inside a cell


@pytest.mark.slow
def test_hybrid_pose_within_twice_ekf_slam():
    """Issue 6/9 section 3: the hybrid's ATE within 2x of EKF-SLAM's (known anchors)."""
    from compare.run.runner import run_method

    ds = scaling_scenario(scaling_family("coverage", 300), rng=np.random.default_rng(1))
    hyb = run_method("hybrid", ds, record_every=None).metrics
    ekf = run_method("ekf_slam", ds, record_every=None,
                     config={"use_anchor_positions": True}).metrics
    assert hyb["ate_rmse"] <= 2.0 * ekf["ate_rmse"]
