"""Registry of every mapper on the common contract, by command-line name.

Classes are imported lazily so that listing the names costs nothing.
"""

from __future__ import annotations

import importlib

from hybrid.contract import Mapper

#: command-line name -> "module:Class"
METHODS: dict[str, str] = {
    "hybrid": "hybrid.mapper:HybridMapper",
    "hybrid_online": "hybrid.mapper:HybridOnlineMapper",
    "ekf_slam": "baselines.ekf_slam:EKFSLAM",
    "isam2": "baselines.gtsam_smoothers:ISAM2Mapper",
    "batch": "baselines.gtsam_smoothers:BatchMapper",
    "fastslam": "baselines.fastslam:FastSLAM",
    "discrete_bayes": "baselines.discrete_bayes:DiscreteBayesMapper",
    "dead_reckoning": "baselines.dead_reckoning:DeadReckoning",
}


#: Configuration the harness applies unless the user overrides it, so that every method in
#: a comparison has the same prior information: the a-priori anchor positions the hybrid
#: mapper and the gtsam smoothers use are also handed to EKF-SLAM and FastSLAM (whose own
#: defaults keep every landmark unknown, the textbook full-Bayesian set-up).
#: The batch smoother starts from iSAM2's solution (its class default too, pinned here
#: because its solution is the reference on data without ground truth): from dead
#: reckoning Levenberg-Marquardt stalls in a bad local minimum on long runs (Victoria Park).
COMPARISON_DEFAULTS: dict[str, dict] = {
    "ekf_slam": {"use_anchor_positions": True},
    "fastslam": {"use_anchor_positions": True},
    "batch": {"init": "isam2"},
}


def get_method(name: str) -> type[Mapper]:
    """The mapper class registered under ``name``.

    Raises
    ------
    KeyError
        Naming the known methods when ``name`` is not one of them.
    """
    try:
        target = METHODS[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)


def available_methods() -> list[str]:
    """Names whose module imports (all of them once the project is complete)."""
    out = []
    for name in METHODS:
        try:
            get_method(name)
        except (ImportError, AttributeError):
            continue
        out.append(name)
    return out
