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

from hybrid.contract import CellDistribution, LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, Grid, Step
from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig
from hybrid.frontend import DiscreteFrontEnd, DiscretisationConfig

__all__ = ["HybridConfig", "HybridMapper", "cell_distribution_estimates"]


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
        obs = self.front.process(step)
        if len(obs.new):  # the front end's new components, in its index order
            self.estimator.add_components(self.front.n_states[obs.new],
                                          np.full(len(obs.new), self.front.D + 1))
        if len(obs.moved):  # blocks that moved: restart (estimators.reset_components)
            self.estimator.reset_components(obs.moved, obs.moved_n_states)
        self.estimator.update(obs.components, obs.A, obs.symbols, step=step.index,
                              gate_margin=obs.model_error, check_input=False)
        self._last_step = step.index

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
