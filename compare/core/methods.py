"""Registry of every mapper on the common contract, by command-line name.

Classes are imported lazily so that listing the names costs nothing.
"""

from __future__ import annotations

import dataclasses
import importlib
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np

from compare.data.configs import config_type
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


def mapper_rng(seed: int) -> np.random.Generator:
    """The mapper's generator: independent of the dataset's stream for the same seed."""
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(1,)))


# ============================================================================ resolution
def _import_object(target: str) -> Any:
    module, _, name = target.partition(":")
    if not module or not name:
        raise ValueError(f"expected 'package.module:Name', got {target!r}")
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def resolve_method(method: str) -> type[Mapper]:
    """The mapper class of a registry name or a ``"package.module:Class"`` spec.

    Raises
    ------
    KeyError
        An unknown registry name (naming the known ones).
    TypeError
        A ``module:Class`` target that is not a :class:`Mapper` subclass.
    """
    if ":" in method:
        cls = _import_object(method)
    else:
        cls = get_method(method)
    if not (isinstance(cls, type) and issubclass(cls, Mapper)):
        raise TypeError(f"{method!r} is not a Mapper subclass")
    return cls


def _field_default(target: type, name: str) -> Any:
    """The default value of field ``name`` of dataclass ``target`` (None without one)."""
    f = next(f for f in dataclasses.fields(target) if f.name == name)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _build_dataclass(target: type, values: Mapping[str, Any], base: Any = None) -> Any:
    """``target`` with the fields in ``values`` set; a dict given for a nested dataclass
    field overrides that field's *default* (the parent's ``default_factory``, e.g.
    ``HybridOnlineConfig.discretisation``, not the nested class's own defaults), and
    ``base`` (an instance) is the value overridden when given."""
    names = {f.name for f in dataclasses.fields(target)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown {target.__name__} fields {sorted(unknown)}; known: "
                         f"{sorted(names)}")
    try:
        hints = typing.get_type_hints(target)
    except Exception:  # noqa: BLE001
        hints = {}
    kw = {}
    for k, v in values.items():
        sub = next((t for t in (hints.get(k), *typing.get_args(hints.get(k)))
                    if isinstance(t, type) and dataclasses.is_dataclass(t)), None)
        if sub is not None and isinstance(v, Mapping):
            sub_base = getattr(base, k) if base is not None else _field_default(target, k)
            kw[k] = _build_dataclass(sub, v, sub_base if isinstance(sub_base, sub) else None)
        else:
            kw[k] = v
    return dataclasses.replace(base, **kw) if base is not None else target(**kw)


def build_config(cls: type[Mapper], config: Any) -> Any:
    """The config object for ``cls`` from ``None``, a config instance or a dict of fields.

    The config dataclass is ``cls.config_class``. Nested dataclass fields may be given as
    dicts.
    """
    if config is None or (isinstance(config, Mapping | tuple) and len(config) == 0):
        return None
    if isinstance(config, tuple):
        config = dict(config)
    if not isinstance(config, Mapping):
        return config
    target = config_type(cls)
    if target is None:
        raise TypeError(f"{cls.__name__} declares no config dataclass (config_class); "
                        f"cannot apply {dict(config)}")
    return _build_dataclass(target, config)
