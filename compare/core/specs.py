"""Run recipes: what a run is (:class:`DatasetSpec`, :class:`RunSpec`); how its method and
configuration are resolved is :mod:`compare.core.methods`' (:func:`resolve_method`,
:func:`build_config`), how its dataset is built :func:`compare.data.scenarios.build_dataset`.

A *run* is one method on one dataset with one seed. The dataset is given as a
recipe (scenario name, seed, parameters) so that a worker process rebuilds
exactly the same data from a few bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["DatasetSpec", "RunSpec", "short_hash", "distinct_choices"]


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
        ``"paper"`` (:func:`compare.data.simulate.paper_scenario`, ``params`` are
        :class:`~compare.data.simulate.PaperScenarioConfig` fields), ``"scaling"``
        (:func:`compare.data.simulate.scaling_family`: ``params`` must hold ``family``
        and ``size``, the rest are overrides), ``"victoria"``, ``"plaza1"``,
        ``"plaza2"`` (:mod:`compare.data.datasets`, ``params`` passed to the loader),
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


@dataclass(frozen=True)
class RunSpec:
    """One method on one dataset with one seed.

    Attributes
    ----------
    method : str
        A name of :data:`compare.core.methods.METHODS` or ``"package.module:Class"``.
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
