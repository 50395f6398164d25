"""``HybridMapper``: the paper's hybrid Bayesian/frequentist mapper on the common contract.

Bayesian part: an EKF over the pose and the anchors (eq. 3). Frequentist part:
every other landmark is a discrete component whose state is the map cell that
holds it; its stationary distribution ``p*_k`` (a point mass on the true cell)
is estimated by E1 (eqs. 10-12, the paper's choice in section 3) or E2 (the
corrected eq. 13) from the observed cells and the belief-averaged observation
models ``A^(k)`` (eq. 8), behind the reliable-sensor gate (assumption A1).

Per step the work is proportional to the number of landmarks measured in that
step: nothing loops over the map in Python, and the total map size enters only
through array look-ups.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from hybrid.bivariate import bvn_cdf
from hybrid.cells import candidate_blocks
from hybrid.contract import CellDistribution, LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, Grid, Step, symmetric_part
from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig
from hybrid.frontend import DiscreteFrontEnd, DiscretisationConfig, StepObservations
from hybrid.localization import LocalizationConfig
from hybrid.models import inverse_range_bearing_jacobians
from hybrid.validation import check_fields, param

__all__ = ["HybridConfig", "HybridMapper", "HybridOnlineConfig", "HybridOnlineMapper",
           "SubCellEstimate", "cell_distribution_estimates", "gaussian_cell_estimates"]


@dataclass(frozen=True)
class HybridConfig:
    """Parameters of :class:`HybridMapper`.

    Attributes
    ----------
    discretisation : DiscretisationConfig
        Map grid, candidate sets, observation model and the anchor EKF.
    estimator : EstimatorConfig
        E1 / E2 variant, step sizes and the reliable-sensor gate
        (``gate=True``, ``gate_epsilon`` by default).
    """

    discretisation: DiscretisationConfig = field(default_factory=DiscretisationConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)


def cell_distribution_estimates(ids: NDArray[np.int64], P: NDArray[np.float64],
                                cand: NDArray[np.int64], n_valid: NDArray[np.int64],
                                grid: Grid) -> LandmarkEstimates:
    """Landmark estimates from distributions over candidate cells.

    Parameters
    ----------
    ids : ndarray of int64, shape (n,)
        Landmark ids (any order; the result is sorted by id).
    P : ndarray, shape (n, D)
        Probabilities over the candidates (valid first, zero on padding).
    cand : ndarray of int64, shape (n, D)
        Candidate map cells, valid first, ``-1`` padding.
    n_valid : ndarray of int64, shape (n,)
    grid : Grid
        The map grid.

    Returns
    -------
    LandmarkEstimates
        ``mean``: probability-weighted mean of cell centres; ``argmax``: centre
        of the most probable cell; ``cov``: covariance of the landmark position
        under "cell drawn from P, position uniform in the cell" (spread of the
        centres plus ``w^2 / 12`` per axis); ``cells``: the distribution.
    """
    order = np.argsort(ids, kind="stable")
    ids, P, cand, n_valid = ids[order], P[order], cand[order], n_valid[order]
    n, D = cand.shape
    valid = cand >= 0
    centres = np.zeros((n, D, 2))
    if n:
        centres[valid] = grid.centres(cand[valid])
    w = P / np.maximum(P.sum(axis=1, keepdims=True), 1e-300)
    mean = np.einsum("nd,ndk->nk", w, centres)
    best = np.argmax(np.where(valid, w, -1.0), axis=1)
    argmax = centres[np.arange(n), best]
    d = centres - mean[:, None, :]
    cov = np.einsum("nd,ndi,ndj->nij", w, d, d)
    wx, wy = grid.cell_size
    cov[:, 0, 0] += wx * wx / 12.0
    cov[:, 1, 1] += wy * wy / 12.0
    offsets = np.concatenate([[0], np.cumsum(n_valid)]).astype(np.int64)
    dist = CellDistribution(grid=grid, offsets=offsets, cells=cand[valid], probs=w[valid])
    return LandmarkEstimates(ids=ids.astype(np.int64), mean=mean, cov=cov, argmax=argmax,
                             cells=dist)


class HybridMapper(Mapper):
    """The hybrid Bayesian/frequentist mapper (paper section 2).

    Parameters
    ----------
    info : DatasetInfo
    config : HybridConfig, optional
    rng : numpy.random.Generator, optional
        Unused (the method is deterministic given the data); accepted for the contract.
    """

    name: ClassVar[str] = "hybrid"
    config_class: ClassVar[type] = HybridConfig

    def __init__(self, info: DatasetInfo, config: HybridConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        config = self.config
        self.front = DiscreteFrontEnd(info, config.discretisation)
        D = self.front.D
        # states 0..D_k-1, symbols 0..D with D "other" (hybrid.frontend, "Layout")
        self.estimator = DiscreteComponentEstimator(D, D + 1, config.estimator)
        if config.discretisation.block_moves:  # criterion (a): the estimate's border mass
            self.front.block_mass = self.estimator.estimate
        self._last_step = -1

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Consume one step (EKF on the anchors, then E1/E2 on the other landmarks).

        :meth:`Mapper.step` has validated the step (:meth:`hybrid.data.DatasetInfo.check_step`),
        the only check on this path: the front end, the observation models and the
        estimator trust it.
        """
        self._back_end(self.front.process(step), step)

    def _back_end(self, obs: StepObservations, step: Step) -> NDArray[np.int8]:
        """E1/E2 on one step's observations; returns the estimator's status per
        observation (:class:`hybrid.estimators.UpdateStatus`)."""
        if len(obs.new):  # the front end's new components, in its index order
            self.estimator.add_components(self.front.n_states[obs.new],
                                          np.full(len(obs.new), self.front.D + 1))
        if len(obs.moved):  # blocks that moved: restart (estimators.reset_components)
            self.estimator.reset_components(obs.moved, obs.moved_n_states)
        status = self.estimator.update(obs.components, obs.A, obs.symbols, step=step.index,
                                       gate_margin=obs.model_error, check_input=False)
        self._last_step = step.index
        return status

    def warm_up(self) -> None:
        """Compile or load the observation model's kernels (numba) before the first step
        (:meth:`hybrid.frontend.DiscreteFrontEnd.warm_up`); no state changes."""
        self.front.warm_up()

    def pose(self) -> PoseEstimate:
        """EKF pose mean (3,) and covariance (3, 3)."""
        return PoseEstimate(self.front.ekf.pose_mean, self.front.ekf.pose_cov)

    def landmarks(self) -> LandmarkEstimates:
        """Every mapped landmark: distribution over its candidate cells and point estimates.

        The anchors are not map components (see :meth:`anchors`).
        """
        f = self.front
        P = self.estimator.estimate() if f.n_components else np.zeros((0, f.D))
        return cell_distribution_estimates(f.component_ids, P, f.candidates, f.n_states,
                                           f.map_grid)

    def anchors(self) -> LandmarkEstimates:
        """The anchors placed so far from the EKF (eq. 3): ids (n,), positions (n, 2) and
        covariances (n, 2, 2); known anchors, once measured, at their a-priori positions
        with zero covariance."""
        ids, pos, cov = self.front.ekf.anchor_estimates()
        return LandmarkEstimates(ids, pos, cov).subset(self.anchors_measured())

    def stats(self) -> dict[str, float]:
        """Gate and update counters, A1 and domain diagnostics, the observability diagnostic.

        Keys (all floats): ``components``; ``updates_accepted``, ``updates_rejected_gate``,
        ``updates_degenerate`` (estimator counts); ``gate_rejected_frac`` (rejected over
        accepted + rejected); ``a1_violated_frac`` (fraction of observations whose
        ``A^(k)`` has a diagonal entry <= 0.5), ``a1_min_diagonal_mean`` (mean of each
        observation's smallest diagonal entry), ``a1_failing_landmarks`` (landmarks
        reported by :class:`hybrid.frontend.ReliableSensorWarning`), ``map_cell`` (map
        cell side); ``first_sightings_outside_domain``, ``steps_pose_outside_domain``,
        ``belief_outside_mass_last`` / ``_max``; ``anchor_measurements``;
        ``observability_*`` (:meth:`hybrid.localization.AnchorEKF.diagnostics`);
        ``block_moves`` (candidate blocks moved, ``DiscretisationConfig.block_moves``) and
        ``updates_discarded_by_moves`` (accepted updates the moved components' restarts
        discarded; they are still counted in ``updates_accepted``, which counts every
        accepted update of the run).
        """
        f = self.front
        c = self.estimator.counters() if f.n_components else None
        discarded = int(self.estimator.reset_counts()[1].sum()) if c else 0
        out = {
            "components": float(f.n_components),
            "updates_accepted": float(c.accepted.sum() + discarded) if c else 0.0,
            "updates_rejected_gate": float(c.rejected.sum()) if c else 0.0,
            "updates_degenerate": float(c.degenerate.sum()) if c else 0.0,
            "first_sightings_outside_domain": float(f.n_outside),
            "anchor_measurements": float(f.n_anchor_measurements),
            "belief_outside_mass_last": float(f.last_outside_mass),
            "belief_outside_mass_max": float(f.max_outside_mass),
            "steps_pose_outside_domain": float(f.n_steps_pose_outside),
        }
        tried = out["updates_accepted"] + out["updates_rejected_gate"]
        out["gate_rejected_frac"] = out["updates_rejected_gate"] / tried if tried else 0.0
        out["block_moves"] = float(f.n_block_moves)
        out["updates_discarded_by_moves"] = float(discarded)
        out.update(f.a1_summary())
        out.update({f"observability_{k}": v
                    for k, v in f.ekf.diagnostics(max(self._last_step, 0)).items()})
        return out


def gaussian_cell_estimates(ids: NDArray[np.int64], mean: NDArray[np.float64],
                            cov: NDArray[np.float64], grid: Grid, halfwidth: int = 1
                            ) -> LandmarkEstimates:
    """Gaussian landmark estimates with their mass on the map cells around them.

    Parameters
    ----------
    ids : ndarray of int64, shape (n,)
    mean : ndarray, shape (n, 2)
    cov : ndarray, shape (n, 2, 2)
    grid : Grid
    halfwidth : int
        The distribution covers the ``(2 w + 1)^2`` block around the cell of the mean.

    Returns
    -------
    LandmarkEstimates
        ``mean`` and ``cov`` as given, ``argmax`` the centre of the most probable cell,
        ``cells`` each Gaussian's probability of every cell of its block (bivariate normal
        rectangle probabilities), renormalised over the block.
    """
    order = np.argsort(ids, kind="stable")
    ids, mean, cov = ids[order], mean[order], cov[order]
    n = len(ids)
    inside = grid.contains(mean) if n else np.zeros(0, dtype=bool)
    xy = np.where(inside[:, None], mean, np.clip(mean, [grid.x_min, grid.y_min],
                                                 [grid.x_max - 1e-9, grid.y_max - 1e-9]))
    cells, mask = candidate_blocks(grid, xy, halfwidth)
    D = cells.shape[1] if n else (2 * halfwidth + 1) ** 2
    cells = cells.reshape(n, D)
    mask = mask.reshape(n, D)
    c = np.where(mask, cells, 0)
    lo = np.stack([grid.x_min + (c % grid.nx) * grid.cell_size[0],
                   grid.y_min + (c // grid.nx) * grid.cell_size[1]], axis=-1)
    hi = lo + np.asarray(grid.cell_size)
    # per-landmark standardisation, then rectangle probabilities by inclusion-exclusion
    sx = np.sqrt(np.maximum(cov[:, 0, 0], 1e-300))[:, None]
    sy = np.sqrt(np.maximum(cov[:, 1, 1], 1e-300))[:, None]
    rho = np.clip(cov[:, 0, 1][:, None] / (sx * sy), -1 + 1e-12, 1 - 1e-12)
    rho = np.broadcast_to(rho, lo[..., 0].shape)
    mx, my = mean[:, :1], mean[:, 1:]
    h0, h1 = (lo[..., 0] - mx) / sx, (hi[..., 0] - mx) / sx
    k0, k1 = (lo[..., 1] - my) / sy, (hi[..., 1] - my) / sy
    p = (bvn_cdf(h1, k1, rho) - bvn_cdf(h0, k1, rho) - bvn_cdf(h1, k0, rho)
         + bvn_cdf(h0, k0, rho))
    p = np.where(mask, np.maximum(p, 0.0), 0.0)
    tot = p.sum(axis=1, keepdims=True)
    p = np.where(tot > 0, p / np.where(tot > 0, tot, 1.0), mask / mask.sum(axis=1, keepdims=True))
    order2 = np.argsort(~mask, axis=1, kind="stable")
    cells = np.take_along_axis(np.where(mask, cells, -1), order2, axis=1)
    p = np.take_along_axis(p, order2, axis=1)
    nv = mask.sum(axis=1)
    best = np.argmax(p, axis=1)
    argmax = grid.centres(cells[np.arange(n), best]) if n else np.zeros((0, 2))
    valid = cells >= 0
    offsets = np.concatenate([[0], np.cumsum(nv)]).astype(np.int64)
    dist = CellDistribution(grid=grid, offsets=offsets, cells=cells[valid], probs=p[valid])
    return LandmarkEstimates(ids=ids.astype(np.int64), mean=mean, cov=cov,
                             argmax=np.asarray(argmax).reshape(n, 2), cells=dist)


def _merge_with_cells(a: LandmarkEstimates, b: LandmarkEstimates) -> LandmarkEstimates:
    """The union of two disjoint estimate sets that both have covariances, argmax and cell
    distributions, sorted by id."""
    if not len(b):
        return a
    if not len(a):
        return b
    assert a.cells is not None and b.cells is not None
    assert a.cov is not None and b.cov is not None
    assert a.argmax is not None and b.argmax is not None
    ids = np.concatenate([a.ids, b.ids])
    order = np.argsort(ids, kind="stable")
    na, nb = np.diff(a.cells.offsets), np.diff(b.cells.offsets)
    counts = np.concatenate([na, nb])[order]
    starts = np.concatenate([a.cells.offsets[:-1], b.cells.offsets[:-1] + len(a.cells.cells)])
    flat_cells = np.concatenate([a.cells.cells, b.cells.cells])
    flat_probs = np.concatenate([a.cells.probs, b.cells.probs])
    st = starts[order]
    idx = np.repeat(st - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + \
        np.arange(int(counts.sum()))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    dist = CellDistribution(grid=a.cells.grid, offsets=offsets, cells=flat_cells[idx],
                            probs=flat_probs[idx])
    return LandmarkEstimates(ids=ids[order], mean=np.concatenate([a.mean, b.mean])[order],
                             cov=np.concatenate([a.cov, b.cov])[order],
                             argmax=np.concatenate([a.argmax, b.argmax])[order], cells=dist)


def _online_discretisation() -> DiscretisationConfig:
    return DiscretisationConfig(relative_pose=True, online_anchor_spacing=1.0,
                                localization=LocalizationConfig(step_tol=1e-8))


@dataclass(frozen=True)
class HybridOnlineConfig(HybridConfig):
    """:class:`HybridConfig` with the extensions of design 2.12 on (the comparison
    defaults of ``hybrid_online``): the relative pose covariance in the mapping step and
    the gate, online anchors one sensor range apart, and the EKF core's Gauss-Newton
    stop at ``step_tol=1e-8``. The active window
    (``discretisation.active_radius``, :meth:`hybrid.localization.AnchorEKF.set_active_radius`)
    is off: it trades accuracy for cost at scale (``coverage``, joint anchors, seed 0,
    aligned landmark RMSE / CPU per step: M = 3,000 off 0.073 m / 11.2 ms, 8 R 0.103 m /
    6.2 ms, 5 R 0.114 m / 4.6 ms, 3 R 0.13-0.16 m / 3.5-4.1 ms; M = 10,000 off 0.114 m,
    3 R 0.31 m, 5 R 0.39 m).

    Attributes
    ----------
    subcell : bool
        Report the anchor-relative sub-cell position (:class:`SubCellEstimate`) as each
        component's point estimate (default); False: the paper's cell-centre mean.
    subcell_sightings : {"accepted", "all"}
        Which sightings the sub-cell estimate averages: every sighting after the first
        (default), or only those the estimator accepted whose projection fell inside the
        block. The gate protects the cell estimator's convergence (A1); the mean position
        does not need it: on Victoria Park, where the gate rejects 96% of the updates,
        "accepted" leaves most components at their first sighting (landmark RMSE against
        the reference 9.3 m, "all" 7.0 m); on ``coverage`` with joint anchors both give
        the same map (M = 300, aligned RMSE 0.070 m).
    subcell_frame : {"anchor", "world"}
        Where the sub-cell estimate keeps its sightings: as offsets from the component's
        reference anchor, re-projected from that anchor's current estimate so that the
        component follows it when the Bayesian part moves it (default), or in the world
        frame of the time (to measure what following the anchors is worth). Victoria Park
        from its 4 anchors, landmark RMSE against the converged reference: EKF core 7.0 m
        (anchor) against 8.7 m (world); iSAM2 core 9.1 m against 7.7 m: with the
        smoother, which moves the anchors and the past poses together, the reference
        anchors (up to one spacing away, about 20 m there) add their own rotation error
        over that lever arm.
    promote_after : int or None
        Promotion (known anchors only; off by default): a component whose most probable
        cell exceeds ``promote_prob`` after at least this many accepted updates becomes a
        fixed pseudo-anchor of the Bayesian part at its point estimate, its position
        covariance added to the noise of its measurements, and leaves the frequentist
        estimator (its distribution is frozen). With jointly estimated anchors (or online
        anchors) the component's sightings were projected from poses that the same anchor
        measurements then correct: its position would be counted twice, so it is refused.
    promote_prob : float
        Threshold on the most probable cell for promotion.
    """

    discretisation: DiscretisationConfig = field(default_factory=_online_discretisation)
    subcell: bool = True
    subcell_sightings: str = param("all", one_of=("accepted", "all"))
    subcell_frame: str = param("anchor", one_of=("anchor", "world"))
    promote_after: int | None = param(None, integer=True, interval="[1, inf)", optional=True)
    promote_prob: float = param(0.95, interval="(0.5, 1)")

    def __post_init__(self) -> None:
        check_fields(self)


class SubCellEstimate:
    """Anchor-relative sub-cell position of each component (an extension beyond the paper).

    For every sighting after the first (``subcell_sightings``), the projected point is
    stored as an offset from the component's reference anchor (the
    anchor nearest its first sighting; none: the world frame) at that anchor's estimate of
    the time. The estimate is the reference anchor's *current* position plus the mean
    offset, so that a component follows its anchor when the Bayesian part moves it. Its
    covariance is the mean projected pose covariance (``G_x P G_x^T``, correlated between
    sightings, not averaged down) plus the mean projected sensor noise over the number of
    sightings (``G_z R G_z^T / n``, independent) plus the anchor's own covariance. The cell
    probabilities and the paper's estimators are not touched.

    Consistency (coverage, M = 100, 4 seeds): with jointly estimated anchors the NEES
    against the truth averages 1.8-2.0 (2 expected); with known anchors 0.7-0.9
    (conservative: the pose errors of sightings far apart in time are less correlated
    than "fully"). Treating them as independent instead gave 2.9-3.0 with known anchors
    and 48-63 with joint ones.
    """

    def __init__(self) -> None:
        self.ref = np.zeros(0, dtype=np.int64)      # reference anchor id, -1: world frame
        self.n = np.zeros(0)
        self.s1 = np.zeros((0, 2))
        self.pose_part = np.zeros((0, 2, 2))
        self.noise_part = np.zeros((0, 2, 2))

    def grow(self, m: int) -> None:
        """Room for ``m`` components."""
        k = len(self.n)
        if m <= k:
            return
        new = max(m, 2 * k, 16)
        for name, shape in (("n", ()), ("s1", (2,)), ("pose_part", (2, 2)),
                            ("noise_part", (2, 2))):
            old = getattr(self, name)
            arr = np.zeros((new,) + shape)
            arr[:k] = old
            setattr(self, name, arr)
        ref = np.full(new, -1, dtype=np.int64)
        ref[:k] = self.ref
        self.ref = ref


class HybridOnlineMapper(HybridMapper):
    """The hybrid mapper with the extensions beyond the paper that make it work with a few
    jointly estimated anchors (design 2.12): online anchors and the relative pose
    covariance (:class:`hybrid.frontend.DiscretisationConfig`).

    The map it reports holds every landmark that is not one of the dataset's anchors: its
    frequentist components (cell distributions) and its online anchors (the EKF's
    Gaussian estimate, with that Gaussian's mass on the map cells around it as the cell
    distribution, :func:`gaussian_cell_estimates`).
    """

    name: ClassVar[str] = "hybrid_online"
    config_class: ClassVar[type] = HybridOnlineConfig

    def __init__(self, info: DatasetInfo, config: HybridOnlineConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        self.subcell = SubCellEstimate() if self.config.subcell else None
        self.n_promoted = 0
        if self.config.promote_after is not None:
            d = self.config.discretisation
            if d.localization.core != "ekf":
                raise ValueError("promotion (promote_after) is implemented for the EKF core "
                                 "(discretisation.localization.core='ekf')")
            if self.front.ekf.joint or d.online_anchor_spacing is not None:
                raise ValueError(
                    "promotion (promote_after) needs anchors known a priori and no online "
                    "anchors: with jointly estimated anchors a promoted landmark's position, "
                    "projected from poses those anchors correct, would be counted twice "
                    "(design 2.12: NEES up to 2,776); set "
                    "discretisation.localization.joint_anchors=False on data with known "
                    "anchors and discretisation.online_anchor_spacing=None")

    def _update(self, step: Step) -> None:
        obs = self.front.process(step)
        status = self._back_end(obs, step)
        if self.config.promote_after is not None:
            self._promote(obs, status)
        sc = self.subcell
        if sc is None:
            return
        ekf = self.front.ekf
        if len(obs.new):
            sc.grow(int(obs.new[-1]) + 1)
            aids, apos = ekf.anchor_positions()
            if len(apos) and obs.new_xy is not None and self.config.subcell_frame == "anchor":
                d2 = ((obs.new_xy[:, None, :] - apos[None]) ** 2).sum(axis=2)
                sc.ref[obs.new] = aids[np.argmin(d2, axis=1)]
        if self.config.subcell_sightings == "all":
            ok = np.ones(len(status), dtype=bool)
        else:
            ok = (status == 0) & (obs.symbols < self.front.D)   # accepted, inside the block
        if not ok.any():
            return
        assert obs.z is not None and obs.z_cov is not None and obs.pose_cov is not None
        assert obs.pose_mean is not None
        k = obs.components[ok]
        xy, G_x, G_z = inverse_range_bearing_jacobians(obs.pose_mean, obs.z[ok])
        ref = sc.ref[k]
        origin = np.zeros((len(k), 2))
        has_ref = ref >= 0
        if has_ref.any():
            origin[has_ref] = ekf.positions_of(ref[has_ref])
        sc.n[k] += 1.0
        off = xy - origin
        sc.s1[k] += off
        sc.pose_part[k] += G_x @ obs.pose_cov @ np.swapaxes(G_x, 1, 2)
        sc.noise_part[k] += G_z @ obs.z_cov[ok] @ np.swapaxes(G_z, 1, 2)

    def _promote(self, obs: StepObservations, status: NDArray[np.int8]) -> None:
        """Promotion (see :class:`HybridOnlineConfig`) of this step's accepted components."""
        cfg = self.config
        k = obs.components[status == 0]
        if not len(k):
            return
        k = k[self.estimator.counters(k).accepted >= cfg.promote_after]
        if not len(k):
            return
        P = self.estimator.estimate(k)
        k = k[P.max(axis=1) > cfg.promote_prob]
        if not len(k):
            return
        est = self._subcell(self._component_estimates(k))
        assert est.cov is not None
        self.front.promote(est.ids, est.mean, est.cov)
        self.n_promoted += len(k)

    def _component_estimates(self, k: NDArray[np.intp]) -> LandmarkEstimates:
        """Cell-distribution estimates of the front-end components ``k`` (sorted by id)."""
        f = self.front
        P = self.estimator.estimate(k)
        return cell_distribution_estimates(f._comp_lid[k], P, f._cand[k], f._ncand[k],
                                           f.map_grid)

    def _subcell(self, comps: LandmarkEstimates) -> LandmarkEstimates:
        """The components' estimates with the sub-cell mean and covariance where a
        component has accepted sightings (the cell-centre estimate elsewhere)."""
        sc = self.subcell
        f = self.front
        if sc is None or not len(comps):
            return comps
        sc.grow(f.n_components)
        # comps is sorted by id; the front end's components by index
        order = np.argsort(f.component_ids, kind="stable")
        idx = order[np.searchsorted(f.component_ids[order], comps.ids)]
        n = sc.n[idx]
        has = n > 0
        if not has.any():
            return comps
        ids, apos, acov = self._anchor_arrays()
        ref = sc.ref[idx]
        use_ref = has & (ref >= 0)
        origin = np.zeros((len(idx), 2))
        ocov = np.zeros((len(idx), 2, 2))
        j = np.searchsorted(ids, ref[use_ref])
        origin[use_ref] = apos[j]
        ocov[use_ref] = acov[j]
        nn = np.maximum(n, 1.0)
        mean = comps.mean.copy()
        cov = comps.cov.copy() if comps.cov is not None else np.zeros((len(idx), 2, 2))
        mean[has] = origin[has] + sc.s1[idx][has] / nn[has, None]
        cov[has] = (sc.pose_part[idx][has] / nn[has, None, None]
                    + sc.noise_part[idx][has] / (nn[has, None, None] ** 2) + ocov[has])
        return LandmarkEstimates(comps.ids, mean, symmetric_part(cov), comps.argmax,
                                 comps.cells)

    def _anchor_arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                      NDArray[np.float64]]:
        """Ids (sorted), current positions and covariances of every anchor, known or
        placed (:meth:`hybrid.localization.AnchorEKF.anchor_estimates`)."""
        return self.front.ekf.anchor_estimates()

    def landmarks(self) -> LandmarkEstimates:
        """Frequentist components and online anchors, sorted by id (see the class)."""
        comps = self._subcell(super().landmarks())
        ids, pos, cov = self.front.ekf.anchor_estimates()
        online = np.isin(ids, np.fromiter(self.front.ekf.online_ids, dtype=np.int64,
                                          count=len(self.front.ekf.online_ids)))
        if not online.any():
            return comps
        anch = gaussian_cell_estimates(ids[online], pos[online], cov[online],
                                       self.front.map_grid)
        return _merge_with_cells(comps, anch)

    def anchors(self) -> LandmarkEstimates:
        """The dataset's anchors placed so far (online anchors are in :meth:`landmarks`)."""
        return super().anchors().subset(np.asarray(self.info.anchor_ids, dtype=np.int64))

    def stats(self) -> dict[str, float]:
        """:meth:`HybridMapper.stats` and ``online_anchors`` (anchors it added) and
        ``anchors_in_state`` (jointly estimated anchors in the EKF)."""
        out = super().stats()
        out["online_anchors"] = float(self.front.n_online_anchors)
        out["promoted"] = float(self.n_promoted)
        out["anchors_in_state"] = float(self.front.ekf.n_joint_anchors)
        return out
