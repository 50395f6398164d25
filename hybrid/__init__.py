"""The hybrid Bayesian/frequentist mapper of Chakravorty & Saha, and the shared models.

Submodules
----------
models : planar motion and sensor models with Jacobians (shared by every method)
data : the Dataset / Step / Grid data model
contract : the Mapper contract every method implements
errors : project exceptions
"""

from hybrid.contract import CellDistribution, LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import Dataset, DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError, EstimationError, FileFormatError, SplamError

__all__ = [
    "CellDistribution", "Dataset", "DatasetInfo", "DataError", "EstimationError",
    "FileFormatError", "Grid", "LandmarkEstimates", "Mapper", "PoseEstimate", "SensorKind",
    "SplamError", "Step",
]
