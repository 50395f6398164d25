"""Candidate blocks that move (``DiscretisationConfig.block_moves``, issue 17 deliverable 4).

A deviation from the paper, off by default: a landmark whose first sighting was
off by more than the block's half-width can recover when its later sightings
keep projecting outside the block (criterion (b)) or its estimate piles on a
border cell (criterion (a)); the moved component restarts in the estimator.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.discrete_bayes import DiscreteBayesConfig, DiscreteBayesMapper
from hybrid.data import Dataset, Grid, SensorKind
from hybrid.errors import DataError
from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig
from hybrid.frontend import DiscretisationConfig
from hybrid.mapper import HybridConfig, HybridMapper
from hybrid.models import range_bearing

ANCHORS = np.array([[4.0, 5.0], [5.0, 6.2], [5.0, 3.8], [3.9, 6.0]])
POSE = np.array([5.0, 5.0, 0.1])
LID = 50  # the mapped landmark's id (anchors are 10..40)


def _stream(landmark, bias, *, n_steps=60, seed=0, sigma_r=0.01, sigma_b=0.002):
    """A vehicle standing still at ``POSE``, four known anchors measured at every step,
    and one mapped landmark at ``landmark`` measured from step 1 on; its first measurement
    points to ``landmark + bias``, the later ones are unbiased (noise ``sigma_r``,
    ``sigma_b``). The pose is known to millimetres, so every error is the first sighting's.
    """
    rng = np.random.default_rng(seed)
    ids = np.array([10, 20, 30, 40, LID], dtype=np.int64)
    R = np.diag([sigma_r ** 2, sigma_b ** 2])
    offsets, mids, zs = [0], [], []
    for t in range(n_steps):
        pts = ANCHORS if t == 0 else np.vstack([ANCHORS, landmark + (bias if t == 1 else 0.0)])
        z = range_bearing(POSE, pts) + rng.standard_normal((len(pts), 2)) * [sigma_r, sigma_b]
        mids.append(ids[:len(pts)])
        zs.append(z)
        offsets.append(offsets[-1] + len(pts))
    n = offsets[-1]
    truth = np.vstack([ANCHORS, landmark])
    return Dataset(
        name="test-block-moves", sensor=SensorKind.RANGE_BEARING, initial_pose=POSE.copy(),
        initial_cov=np.eye(3) * 1e-8, odometry=np.zeros((n_steps, 3)),
        odometry_cov=np.broadcast_to(np.eye(3) * 1e-10, (n_steps, 3, 3)).copy(),
        meas_offsets=np.asarray(offsets, dtype=np.int64),
        meas_ids=np.concatenate(mids), meas_z=np.concatenate(zs),
        meas_cov=np.broadcast_to(R, (n, 2, 2)).copy(), landmark_ids=ids,
        anchor_ids=ids[:4], domain=Grid(0.0, 0.0, 10.0, 10.0, 20, 20), max_range=5.0,
        true_poses=np.broadcast_to(POSE, (n_steps + 1, 3)).copy(), true_landmarks=truth,
        anchor_positions=ANCHORS.copy())


def _config(moves, estimator="E1", **kw):
    if moves:
        kw.setdefault("block_border_mass", 0.5)  # criterion (a) on (off by default)
    return HybridConfig(discretisation=DiscretisationConfig(block_moves=moves, **kw),
                        estimator=EstimatorConfig(estimator=estimator))


def _block_centre(est):
    """The cell at the centre of the (unclipped) candidate block."""
    g = est.cells.grid
    return int(g.cell_index(g.centres(est.cells.cells).mean(axis=0)))


def _run(ds, mapper):
    for step in ds.steps():
        mapper.step(step)
    est = mapper.landmarks()
    assert est.ids.tolist() == [LID]
    true_cell = est.cells.grid.cell_index(ds.true_landmark(est.ids))
    return est, true_cell


# landmark 0.05 inside the right edge of cell (12, 10); 1.5 cells = 0.75 m further right it
# is in cell (14, 10): the 3 x 3 block around that misses the true cell
FAR = (np.array([6.45, 5.2]), np.array([0.75, 0.0]))
# 1.5 cells off but only one cell index off: the true cell is on the block's border
NEAR = (np.array([6.05, 5.2]), np.array([0.75, 0.0]))


@pytest.mark.parametrize("estimator", ["E1", "E2"])
def test_first_sighting_off_by_1p5_cells_recovers_only_with_moves(estimator):
    ds = _stream(*FAR)
    off = HybridMapper(ds.info, _config(False, estimator))
    est, true_cell = _run(ds, off)
    assert true_cell[0] not in est.cells.cells  # never representable
    assert off.stats()["block_moves"] == 0.0
    on = HybridMapper(ds.info, _config(True, estimator))
    est, true_cell = _run(ds, on)
    st = on.stats()
    assert st["block_moves"] == 1.0
    assert true_cell[0] in est.cells.cells
    assert est.cells.grid.cell_index(est.argmax)[0] == true_cell[0]
    assert est.cells.prob_of_cell(true_cell)[0] > 0.95
    # the new block is centred on the true cell (the mean of the window's projections)
    assert _block_centre(est) == true_cell[0]
    # history restarted at the move: the window's first 9 sightings (all "other") were
    # accepted updates and are discarded; the 10th moved the block and is no update
    resets, discarded = on.estimator.reset_counts()
    assert resets.tolist() == [1] and discarded.tolist() == [9]
    acc = on.estimator.counters().accepted
    assert acc.tolist() == [(ds.n_steps - 1) - 1 - 10]  # sightings - registration - window
    assert st["updates_accepted"] == acc.sum() + discarded.sum()
    assert st["updates_discarded_by_moves"] == 9.0
    assert on.front.block_move_counts.tolist() == [1]


def test_estimate_on_a_border_cell_moves_the_block_there():
    """Criterion (a): the true cell is in the block but on its border; once the estimate
    piles there, the block re-centres on it (and is not moved again)."""
    ds = _stream(*NEAR)
    off = HybridMapper(ds.info, _config(False))
    est_off, true_cell = _run(ds, off)
    assert est_off.cells.grid.cell_index(est_off.argmax)[0] == true_cell[0]
    assert _block_centre(est_off) != true_cell[0]  # the true cell is on the border
    on = HybridMapper(ds.info, _config(True))
    est, true_cell = _run(ds, on)
    assert on.stats()["block_moves"] == 1.0
    assert _block_centre(est) == true_cell[0]   # centred on it now
    assert est.cells.prob_of_cell(true_cell)[0] > 0.95
    # criterion (a) off (its default, or no mass provider): nothing moves, exactly the
    # fixed-block result
    for quiet in (HybridMapper(ds.info, _config(True, block_border_mass=1.0)),
                  HybridMapper(ds.info, _config(True))):
        if quiet.config.discretisation.block_border_mass < 1.0:
            quiet.front.block_mass = None
        est_q, _ = _run(ds, quiet)
        assert quiet.stats()["block_moves"] == 0.0
        np.testing.assert_array_equal(est_q.cells.probs, est_off.cells.probs)


def test_discrete_bayes_restarts_moved_posteriors():
    ds = _stream(*FAR)
    for moves in (False, True):
        m = DiscreteBayesMapper(ds.info, DiscreteBayesConfig(
            discretisation=DiscretisationConfig(block_moves=moves)))
        est, true_cell = _run(ds, m)
        assert m.stats()["block_moves"] == float(moves)
        assert (est.cells.prob_of_cell(true_cell)[0] > 0.95) == moves


def test_option_off_is_the_paper_method_and_no_move_changes_nothing():
    """With moves on but no window closing (or none moving) the run is bit-identical to
    the default, fixed-block run: the machinery only acts through a move."""
    ds = _stream(*NEAR, n_steps=40, seed=3)
    runs = [HybridMapper(ds.info, cfg) for cfg in (
        HybridConfig(), _config(False), _config(True, block_move_after=10 ** 6))]
    outs = []
    for m in runs:
        est, _ = _run(ds, m)
        outs.append((est.mean, est.cells.probs, m.pose().mean, m.pose().cov))
        st = m.stats()
        assert st["block_moves"] == 0.0 and st["updates_discarded_by_moves"] == 0.0
    for o in outs[1:]:
        for a, b in zip(outs[0], o, strict=True):
            np.testing.assert_array_equal(a, b)
    assert not DiscretisationConfig().block_moves


def test_failed_step_leaves_the_move_state_unchanged():
    """A step that raises (a mapped landmark measured twice) changes no window counter."""
    from hybrid.data import Step
    ds = _stream(*FAR)
    m = HybridMapper(ds.info, _config(True))
    for step in ds.steps(0, 6):
        m.step(step)
    f = m.front
    before = (f._mv_n.copy(), f._mv_other.copy(), f._mv_sum.copy(), f.candidates)
    good = ds.step(6)
    k = int(np.flatnonzero(good.landmark_ids == LID)[0])
    bad = Step(index=6, odometry=good.odometry, odometry_cov=good.odometry_cov,
               landmark_ids=np.append(good.landmark_ids, LID),
               z=np.vstack([good.z, good.z[k:k + 1]]),
               z_cov=np.concatenate([good.z_cov, good.z_cov[k:k + 1]]))
    with pytest.raises(DataError, match="measured twice"):
        m.step(bad)
    after = (f._mv_n, f._mv_other, f._mv_sum, f.candidates)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
    m.step(good)
    assert f._mv_n[0] == before[0][0] + 1


@pytest.mark.parametrize("estimator", ["E1", "E2", "E2_lsq"])
def test_reset_components_restarts_history(estimator):
    """The chosen handling of the running averages: a moved component restarts as if new
    (count 0, E1's A_k and b_k zero, uniform estimate on the new D_k); others untouched."""
    est = DiscreteComponentEstimator(4, 5, EstimatorConfig(estimator=estimator))
    est.add_components(np.array([4, 4, 3]), np.array([5, 5, 5]))
    A = np.zeros((3, 5, 4))
    A[:, np.arange(4), np.arange(4)] = 0.9
    A[:, 4, :] = 0.1
    for _ in range(5):
        est.update([0, 1, 2], A, np.array([1, 2, 0]))
    keep_P = est.estimate([1])
    if estimator == "E1":
        keep_avg = est.running_average([1])
    est.reset_components(np.array([0, 2]), np.array([2, 4]))
    c = est.counters()
    assert c.accepted.tolist() == [0, 5, 0]
    resets, discarded = est.reset_counts()
    assert resets.tolist() == [1, 0, 1] and discarded.tolist() == [5, 0, 5]
    assert est.n_states().tolist() == [2, 4, 4]
    P = est.estimate()
    np.testing.assert_array_equal(P[0], [0.5, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(P[2], [0.25] * 4)
    np.testing.assert_array_equal(P[1], keep_P[0])
    if estimator == "E1":
        Ar, br = est.running_average()
        assert not Ar[[0, 2]].any() and not br[[0, 2]].any()
        np.testing.assert_array_equal(Ar[1], keep_avg[0][0])
        np.testing.assert_array_equal(br[1], keep_avg[1][0])
    # the next accepted update has g_1 = 1: the estimate jumps to that observation's fit
    A2 = A[:1].copy()
    A2[0, :, 2:] = 0.0
    A2[0, 2:4, :2] = 0.0
    A2[0, 4, :2] = 0.1
    est.update([0], A2, np.array([1]))
    assert est.counters([0]).accepted.tolist() == [1]
    assert est.estimate([0])[0, 1] > 0.5
    with pytest.raises(DataError, match="not active"):
        est.reset_components([7], [2])
    with pytest.raises(DataError, match="n_states"):
        est.reset_components([0], [5])
    with pytest.raises(DataError, match="more than once"):
        est.reset_components([0, 0], [2, 2])


def test_block_move_config_rules():
    with pytest.raises(ValueError, match=r"DiscretisationConfig\.block_other_frac"):
        DiscretisationConfig(block_other_frac=0.0)
    with pytest.raises(ValueError, match=r"DiscretisationConfig\.block_move_after"):
        DiscretisationConfig(block_move_after=0)
    with pytest.raises(ValueError, match=r"DiscretisationConfig\.block_border_mass"):
        DiscretisationConfig(block_border_mass=0.0)
    assert DiscretisationConfig().block_border_mass == 1.0  # criterion (a) off by default
