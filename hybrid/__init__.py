"""The hybrid Bayesian/frequentist mapper of Chakravorty & Saha, and the shared models.

Paper equation to code
----------------------
==========  ===============================================================================
eq. 3       Bayesian part, pose and anchor belief: :class:`hybrid.localization.AnchorEKF`
            (``predict``, ``update``), run per step by
            :meth:`hybrid.frontend.DiscreteFrontEnd.process`
b_t(s)      the pose belief on the pose cells (design 2.2): :func:`hybrid.belief.pose_belief`
eq. 8       belief-averaged observation model ``A^(k)``:
            :func:`hybrid.obsmodel.observation_models_faithful` (the sum over pose cells),
            :func:`hybrid.obsmodel.observation_models_fast` (belief folded into one
            Gaussian), options :class:`hybrid.obsmodel.ObsModelOptions`; the cell
            probabilities of each error Gaussian (the ``Psi`` lattice):
            :func:`hybrid.bivariate.cell_probs`
eq. 9       observed symbol and observation vector: :func:`hybrid.obsmodel.observed_symbols`
            (projection :func:`hybrid.models.inverse_range_bearing`),
            :func:`hybrid.estimators.one_hot`
eqs. 10-12  estimator E1 (running averages, simplex least squares):
            :meth:`hybrid.estimators.DiscreteComponentEstimator.update` /
            :meth:`~hybrid.estimators.DiscreteComponentEstimator.estimate`,
            :func:`hybrid.simplex.simplex_lstsq`
eq. 13      estimator E2 and the printed form: ``DiscreteComponentEstimator.update`` with
            ``EstimatorConfig(estimator="E2" | "E2_printed" | "E2_lsq")``, projection
            :func:`hybrid.simplex.project_simplex`
eq. 16      Lemma 1, the innovation ``b - A P``: :func:`hybrid.estimators.innovation`
A1          the reliable-sensor gate: ``EstimatorConfig(gate=True)``; cell size for it
            :func:`hybrid.obsmodel.a1_cell_size`
eq. 17      motion model: :func:`hybrid.models.compose`, :func:`hybrid.models.compose_chain`
eq. 18      range-bearing measurement: :func:`hybrid.models.range_bearing` and its inverse
            :func:`hybrid.models.inverse_range_bearing`
section 2   the whole mapper on the common contract: :class:`hybrid.mapper.HybridMapper`
            (its full-Bayesian counterpart on the same discretisation, not an equation of
            the paper: :class:`baselines.discrete_bayes.DiscreteBayesMapper`)
==========  ===============================================================================

Submodules
----------
models : planar motion and sensor models with Jacobians (shared by every method)
data : the Dataset / Step / Grid data model; ``DatasetInfo.check_step`` validates a step
contract : the Mapper contract every method implements
errors : project exceptions
validation : declarative rules for configuration fields
checks : the Mapper contract as runnable checks
ranging : range-only initialisation of a landmark from ranges (shared by every method)
localization : the anchor EKF (eq. 3)
ekf_kernel : the anchor EKF update's Gauss-Newton loop, compiled (numba)
isam_core : the same Bayesian part in gtsam iSAM2 (sparse, incremental; for many joint anchors)
belief : the pose belief on the grid
bivariate : the bivariate normal CDF and the ``Psi`` cell-probability lattice
cells : candidate blocks of map cells
obsmodel : observed symbols and the observation models ``A^(k)`` (eq. 8)
frontend : the discretisation shared by the hybrid mapper and discrete Bayes
simplex : projection onto and least squares over the probability simplex
estimators : E1 / E2 for independent discrete components (eqs. 10-13)
mapper : :class:`hybrid.mapper.HybridMapper`
"""

from hybrid.contract import CellDistribution, LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import Dataset, DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError, EstimationError, FileFormatError, SplamError

__all__ = [
    "CellDistribution", "Dataset", "DatasetInfo", "DataError", "EstimationError",
    "FileFormatError", "Grid", "LandmarkEstimates", "Mapper", "PoseEstimate", "SensorKind",
    "SplamError", "Step",
]
