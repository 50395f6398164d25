"""The hybrid method's Bayesian counterpart on exactly the same discretisation.

Same anchor EKF, pose belief, candidate cells and belief-averaged observation
models ``A^(k)`` as :class:`hybrid.mapper.HybridMapper` (one shared
:class:`hybrid.frontend.DiscreteFrontEnd`); only the map update differs. Instead
of stochastic approximation (E1/E2), each landmark keeps a posterior over its
candidate cells, multiplied at each sighting by the likelihood row of the
observed symbol and renormalised:

    post_k(j) <- post_k(j) * A^(k)[qhat, j] / sum_j' post_k(j') A^(k)[qhat, j'].

With ``DiscretisationConfig.block_moves`` (off by default) a landmark whose candidate
block moves restarts from the uniform prior over its new block, as the hybrid's
estimator restarts (the old posterior was formed against the old block); the
posterior is the mass that criterion (a) of the moves inspects.

This treats successive observations as conditionally independent given the
cell, which they are not (they share the pose error): the comparison with the
hybrid isolates frequentist versus Bayesian mapping on identical inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, Step
from hybrid.frontend import DiscreteFrontEnd, DiscretisationConfig
from hybrid.mapper import cell_distribution_estimates

__all__ = ["DiscreteBayesConfig", "DiscreteBayesMapper"]


@dataclass(frozen=True)
class DiscreteBayesConfig:
    """Parameters of :class:`DiscreteBayesMapper`.

    Attributes
    ----------
    discretisation : DiscretisationConfig
        Shared with the hybrid mapper (map grid, candidates, observation model, EKF).
    """

    discretisation: DiscretisationConfig = field(default_factory=DiscretisationConfig)


class DiscreteBayesMapper(Mapper):
    """Posterior over candidate cells per landmark (the "Bayesian counterpart").

    Parameters
    ----------
    info : DatasetInfo
    config : DiscreteBayesConfig, optional
    rng : numpy.random.Generator, optional
        Unused (deterministic); accepted for the contract.
    """

    name: ClassVar[str] = "discrete_bayes"

    config_class: ClassVar[type] = DiscreteBayesConfig

    def __init__(self, info: DatasetInfo, config: DiscreteBayesConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        config = self.config
        self.front = DiscreteFrontEnd(info, config.discretisation)
        self._post = np.zeros((0, self.front.D))
        self.n_updates = 0
        self.n_impossible = 0  # observations with zero likelihood under every candidate
        if config.discretisation.block_moves:  # criterion (a): the posterior's border mass
            self.front.block_mass = lambda idx: self._post[idx]

    def _update(self, step: Step) -> None:
        """Consume one step: EKF on the anchors, Bayes update of the observed landmarks."""
        obs = self.front.process(step)
        if len(obs.new):
            m = self.front.n_components
            if m > len(self._post):
                grown = np.zeros((max(m, 2 * len(self._post)), self.front.D))
                grown[:len(self._post)] = self._post
                self._post = grown
            n = self.front.n_states[obs.new]
            valid = np.arange(self.front.D) < n[:, None]
            self._post[obs.new] = np.where(valid, 1.0 / n[:, None], 0.0)  # uniform prior
        if len(obs.moved):  # a moved block restarts from the uniform prior
            n = obs.moved_n_states
            valid = np.arange(self.front.D) < n[:, None]
            self._post[obs.moved] = np.where(valid, 1.0 / n[:, None], 0.0)
        if len(obs.components) == 0:
            return
        k = obs.components
        like = obs.A[np.arange(len(k)), obs.symbols, :]           # row of the observed symbol
        post = self._post[k] * like
        total = post.sum(axis=1)
        ok = np.isfinite(total) & (total > 0)
        self._post[k[ok]] = post[ok] / total[ok, None]
        self.n_updates += int(ok.sum())
        self.n_impossible += int((~ok).sum())

    def pose(self) -> PoseEstimate:
        """EKF pose mean (3,) and covariance (3, 3)."""
        return PoseEstimate(self.front.ekf.pose_mean, self.front.ekf.pose_cov)

    def landmarks(self) -> LandmarkEstimates:
        """Posterior over candidate cells and point estimates for every mapped landmark."""
        f = self.front
        return cell_distribution_estimates(f.component_ids, self._post[:f.n_components].copy(),
                                           f.candidates, f.n_states, f.map_grid)

    def anchors(self) -> LandmarkEstimates:
        """The anchors placed so far from the shared front end's EKF (zero covariance when
        known a priori)."""
        ids, pos, cov = self.front.ekf.anchor_estimates()
        return LandmarkEstimates(ids, pos, cov).subset(self.anchors_measured())

    def stats(self) -> dict[str, float]:
        """Update counters and the shared front end's A1 and domain diagnostics.

        ``a1_violated_frac`` is the fraction of this mapper's updates made with a model
        violating A1 (it has no gate); ``block_moves`` counts candidate blocks moved
        (``DiscretisationConfig.block_moves``); see :meth:`hybrid.mapper.HybridMapper.stats`.
        """
        return {**self.front.a1_summary(), "components": float(self.front.n_components),
                "updates": float(self.n_updates),
                "impossible_observations": float(self.n_impossible),
                "first_sightings_outside_domain": float(self.front.n_outside),
                "steps_pose_outside_domain": float(self.front.n_steps_pose_outside),
                "block_moves": float(self.front.n_block_moves)}
