"""Run recipes: what a run is (:class:`DatasetSpec`, :class:`RunSpec`) and how its method
and configuration are resolved (:func:`resolve_method`, :func:`build_config`).

A *run* is one method on one dataset with one seed. The dataset is given as a
recipe (scenario name, seed, parameters) so that a worker process rebuilds
exactly the same data from a few bytes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import re
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hybrid.contract import Mapper
from hybrid.data import Dataset

__all__ = ["DatasetSpec", "RunSpec", "resolve_method", "build_config", "config_type", "short_hash",
           "distinct_choices"]


def distinct_choices(values: Iterable[str], known: Iterable[str], what: str) -> list[str]:
    """``values`` as a list, checked to be known names given once each.

    Raises
    ------
    ValueError
        ``"unknown <what> 'x'; known: a, b"`` or ``"<what> x given more than once"``.
    """
    values, known = list(values), list(known)
    bad = [v for v in values if v not in known]
    if bad:
        raise ValueError(f"unknown {what} {bad[0]!r}; known: {', '.join(known)}")
    dup = sorted({v for v in values if values.count(v) > 1})
    if dup:
        raise ValueError(f"{what} {', '.join(dup)} given more than once")
    return values

def _freeze(params: Mapping[str, Any] | Iterable | None) -> tuple[tuple[str, Any], ...]:
    if params is None:
        return ()
    items = params.items() if isinstance(params, Mapping) else params
    out = []
    for k, v in sorted(items):
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        out.append((str(k), v))
    return tuple(out)


def short_hash(obj: Any) -> str:
    """An 8-hex-digit digest of a JSON-able object (stable across runs)."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "-", s).strip("-")[:60]


def _short(value: Any) -> str:
    """A parameter value for labels: long sequences as ``[n: first, ...]``."""
    text = str(value)
    if isinstance(value, tuple | list) and len(text) > 24:
        first = value[0] if value else ""
        return f"[{len(value)}: {_short(first)}, ...]"
    return text


@dataclass(frozen=True)
class DatasetSpec:
    """A recipe that builds a :class:`Dataset` deterministically.

    Attributes
    ----------
    source : str
        ``"paper"`` (:func:`compare.simulate.paper_scenario`, ``params`` are
        :class:`~compare.simulate.PaperScenarioConfig` fields), ``"scaling"``
        (:func:`compare.simulate.scaling_family`: ``params`` must hold ``family``
        and ``size``, the rest are overrides), ``"victoria"``, ``"plaza1"``,
        ``"plaza2"`` (:mod:`compare.datasets`, ``params`` passed to the loader),
        a path to a saved ``.npz`` dataset, or ``"package.module:function"``
        called as ``function(rng=..., **params)``.
    seed : int
        Seed of the dataset's random generator (simulation noise).
    params : tuple of (str, value)
        Parameters, as sorted pairs (use :meth:`make` to pass a dict).
    steps : int or None
        Keep only the first ``steps`` steps.
    """

    source: str
    seed: int = 0
    params: tuple[tuple[str, Any], ...] = ()
    steps: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"dataset source must be a non-empty string, got {self.source!r}")
        if self.steps is not None and (int(self.steps) != self.steps or self.steps < 1):
            raise ValueError(f"steps must be a positive integer or None, got {self.steps}")
        object.__setattr__(self, "params", _freeze(self.params))
        if self.source == "scaling":
            p = dict(self.params)
            if "family" not in p or "size" not in p:
                raise ValueError("a scaling dataset needs params 'family' and 'size'")

    @classmethod
    def make(cls, source: str, seed: int = 0, steps: int | None = None,
             **params: Any) -> DatasetSpec:
        """Build a spec from keyword parameters."""
        return cls(source=source, seed=int(seed), params=_freeze(params), steps=steps)

    @property
    def param_dict(self) -> dict[str, Any]:
        """The parameters as a dict."""
        return dict(self.params)

    @property
    def size(self) -> int | None:
        """Scaling size (number of landmarks), when the recipe has one."""
        s = self.param_dict.get("size")
        return None if s is None else int(s)

    @property
    def family(self) -> str | None:
        """Scaling family, when the recipe has one."""
        return self.param_dict.get("family")

    def label(self, with_seed: bool = False) -> str:
        """Human-readable name, e.g. ``paper(n_anchors=3)`` or ``scaling(density, 1000)``.

        A long list value shows as its length and first item, e.g. ``anchor_ids=[8: 32, ...]``
        (the run id's hash tells such recipes apart).
        """
        p = self.param_dict
        if self.source == "scaling":
            rest = {k: v for k, v in p.items() if k not in ("family", "size")}
            s = f"scaling({p['family']}, {p['size']}"
            s += "".join(f", {k}={_short(v)}" for k, v in rest.items()) + ")"
        else:
            name = Path(self.source).name if os.sep in self.source else self.source
            s = name + (f"({', '.join(f'{k}={_short(v)}' for k, v in p.items())})" if p else "")
        if self.steps is not None:
            s += f"[:{self.steps}]"
        return s + (f" seed {self.seed}" if with_seed else "")

    def key(self, with_seed: bool = True) -> str:
        """Short unique file-name-safe identifier."""
        d = self.to_dict()
        if not with_seed:
            d.pop("seed")
        return f"{_slug(self.label())}-{short_hash(d)}" + (f"-s{self.seed}" if with_seed else "")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"source": self.source, "seed": self.seed, "params": dict(self.params),
                "steps": self.steps}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DatasetSpec:
        """Inverse of :meth:`to_dict`."""
        return cls(source=d["source"], seed=int(d.get("seed", 0)),
                   params=_freeze(d.get("params") or {}), steps=d.get("steps"))

    def build(self) -> Dataset:
        """The dataset, deterministic in ``seed`` (:func:`compare.scenarios.build_dataset`)."""
        from compare.scenarios import build_dataset

        return build_dataset(self.source, self.seed, self.param_dict, self.steps)

    def check(self) -> None:
        """Validate the recipe without building data (:func:`compare.scenarios.check_dataset`)."""
        from compare.scenarios import check_dataset

        check_dataset(self.source, self.param_dict, self.steps)


@dataclass(frozen=True)
class RunSpec:
    """One method on one dataset with one seed.

    Attributes
    ----------
    method : str
        A name of :data:`compare.methods.METHODS` or ``"package.module:Class"``.
    dataset : DatasetSpec
    seed : int
        Seed of the mapper's random generator (independent of the dataset's).
    config : tuple of (str, value)
        Overrides of the method's config dataclass fields (empty: defaults).
    label : str or None
        Display name (e.g. ``"hybrid (no gate)"``); defaults to the method name.
    record_every : int or None
        Record landmark estimates every this many steps (and after the last
        step); None: about :data:`DEFAULT_CHECKPOINTS` checkpoints.
    error_threshold : float or None
        Convergence threshold on a landmark's error; None: half the smaller
        side of the dataset's domain-grid cell.
    p_threshold : float
        Convergence threshold on P(true cell) for discrete methods.
    """

    method: str
    dataset: DatasetSpec
    seed: int = 0
    config: tuple[tuple[str, Any], ...] = ()
    label: str | None = None
    record_every: int | None = None
    error_threshold: float | None = None
    p_threshold: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "config", _freeze(self.config))
        if self.record_every is not None and (int(self.record_every) != self.record_every
                                              or self.record_every < 1):
            raise ValueError(f"record_every must be a positive integer or None, got "
                             f"{self.record_every}")
        if not (0.0 <= self.p_threshold < 1.0):
            raise ValueError(f"p_threshold must be in [0, 1), got {self.p_threshold}")

    @property
    def display(self) -> str:
        """The method's name in tables and figures."""
        if self.label:
            return self.label
        return self.method.rsplit(":", 1)[-1] if ":" in self.method else self.method

    @property
    def run_id(self) -> str:
        """Unique, file-name-safe, stable identifier of the run."""
        tag = short_hash(self.to_dict())
        return f"{_slug(self.display)}__{self.dataset.key()}__m{self.seed}-{tag}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"method": self.method, "dataset": self.dataset.to_dict(), "seed": self.seed,
                "config": dict(self.config), "label": self.label,
                "record_every": self.record_every, "error_threshold": self.error_threshold,
                "p_threshold": self.p_threshold}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunSpec:
        """Inverse of :meth:`to_dict`."""
        return cls(method=d["method"], dataset=DatasetSpec.from_dict(d["dataset"]),
                   seed=int(d.get("seed", 0)), config=_freeze(d.get("config") or {}),
                   label=d.get("label"), record_every=d.get("record_every"),
                   error_threshold=d.get("error_threshold"),
                   p_threshold=float(d.get("p_threshold", 0.5)))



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
        from compare.methods import get_method

        cls = get_method(method)
    if not (isinstance(cls, type) and issubclass(cls, Mapper)):
        raise TypeError(f"{method!r} is not a Mapper subclass")
    return cls


def config_type(cls: type) -> type | None:
    """The config dataclass a mapper class declares (``cls.config_class``), or None."""
    explicit = getattr(cls, "config_class", None)
    return explicit if isinstance(explicit, type) else None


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
