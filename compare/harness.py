"""The comparison harness: one run, and sweeps of runs in worker processes.

A *run* is one method on one dataset with one seed (:class:`RunSpec`). The
dataset is given as a recipe (:class:`DatasetSpec`: scenario name, seed,
parameters) so that a worker process rebuilds exactly the same data from a
few bytes. :func:`run_method` executes a run in the current process;
:func:`run_sweep` executes many, each in a fresh worker process, writing each
result as it finishes.

What is measured
----------------
* Time: ``time.perf_counter_ns`` around the contract's ``step`` call only.
  Construction and ``finish`` are timed separately; recording poses and
  landmark estimates happens outside the timed region.
* Memory: the resident-set high-water mark of the worker process. On Linux it
  is reset (``/proc/self/clear_refs``) after the dataset is built, so
  ``peak_rss_mb`` is the peak while the mapper ran (it includes the
  interpreter, the imported libraries and the dataset, which are reported as
  ``baseline_rss_mb``; ``mapper_rss_mb`` is the difference). Elsewhere
  ``resource.getrusage(...).ru_maxrss`` (the process's lifetime peak). The
  method used is recorded in ``memory_method``. Each run gets a fresh process
  (``ProcessPoolExecutor(mp_context=spawn, max_tasks_per_child=1)`` locally; a
  subprocess per run on Dask workers) so that one method's memory cannot hide
  another's.
* Accuracy: :mod:`compare.metrics` against the ground truth when the dataset
  has it (no alignment: simulation shares the frame by construction; the
  SE(2)-aligned ATE is reported beside it as ``ate_rmse_se2``); for datasets
  without ground truth the report compares against the ``batch`` run of the
  same dataset (``ref_*`` metrics, SE(2)-aligned trajectory). Anchor
  landmarks are excluded from the map metrics (they are the paper's Theta,
  not Q) and reported as ``anchor_rmse`` when estimated.

Sweeps
------
Results are written atomically (temporary file + ``os.replace``) to
``<out>/runs/<run_id>.json`` as each run finishes, and the aggregate files are
rewritten after each, so an interrupted sweep keeps everything it finished and
``resume=True`` skips runs already recorded. A run that raises is
recorded as ``failed`` with the error and its traceback (``resume`` keeps it
unless ``retry_failed``); a worker process that
dies (e.g. killed for memory) breaks the process pool, and every run that was
in it is retried once in a pool of its own so that only the culprit is
recorded as failed. Scaling sweeps with a ``budget`` run each method's sizes
in increasing order and skip (status ``skipped``, with the reason) a size
whose projected run time exceeds the budget: the time of the previous size
times ``(size / previous) ** slope``, the slope being the log-log slope of the
method's measured run times over its last two sizes, or ``prior_slope``
(default 2, i.e. conservative) when only one size has been measured.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import traceback
import typing
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from compare import metrics as M
from compare.methods import COMPARISON_DEFAULTS
from hybrid.contract import Mapper
from hybrid.data import Dataset

__all__ = [
    "DatasetSpec", "RunSpec", "RunResult", "resolve_method", "build_config", "run_method",
    "execute", "run_sweep", "project_time", "load_results", "to_tum", "scaling_specs",
]

#: Per-landmark curves and final distributions are kept for at most this many landmarks.
CURVE_CAP = 400
#: Default number of checkpoints at which landmark estimates are recorded.
DEFAULT_CHECKPOINTS = 100
#: The reference method for datasets without ground truth.
REFERENCE_METHOD = "batch"

STATUS_OK, STATUS_FAILED, STATUS_SKIPPED = "ok", "failed", "skipped"


# ============================================================================ specs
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


def _short_hash(obj: Any) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "-", s).strip("-")[:60]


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
        """Human-readable name, e.g. ``paper(n_anchors=3)`` or ``scaling(density, 1000)``."""
        p = self.param_dict
        if self.source == "scaling":
            rest = {k: v for k, v in p.items() if k not in ("family", "size")}
            s = f"scaling({p['family']}, {p['size']}"
            s += "".join(f", {k}={v}" for k, v in rest.items()) + ")"
        else:
            name = Path(self.source).name if os.sep in self.source else self.source
            s = name + (f"({', '.join(f'{k}={v}' for k, v in p.items())})" if p else "")
        if self.steps is not None:
            s += f"[:{self.steps}]"
        return s + (f" seed {self.seed}" if with_seed else "")

    def key(self, with_seed: bool = True) -> str:
        """Short unique file-name-safe identifier."""
        d = self.to_dict()
        if not with_seed:
            d.pop("seed")
        return f"{_slug(self.label())}-{_short_hash(d)}" + (f"-s{self.seed}" if with_seed else "")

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
        """Build the dataset (deterministic in ``seed``)."""
        rng = np.random.default_rng(self.seed)
        p = self.param_dict
        src = self.source
        if src == "paper":
            from compare.simulate import PaperScenarioConfig, paper_scenario

            ds = paper_scenario(PaperScenarioConfig(**p), rng=rng)
        elif src == "scaling":
            from compare.simulate import scaling_family, scaling_scenario

            family, size = p.pop("family"), int(p.pop("size"))
            ds = scaling_scenario(scaling_family(family, size, **p), rng=rng)
        elif src.lower() in ("victoria", "plaza1", "plaza2"):
            from compare import datasets

            low = src.lower()
            ds = (datasets.victoria_park(**p) if low == "victoria"
                  else datasets.plaza(int(low[-1]), **p))
        elif ":" in src and not Path(src).exists() and not re.match(r"^[A-Za-z]:[\\/]", src):
            fn = _import_object(src)
            ds = fn(rng=rng, **p)
            if not isinstance(ds, Dataset):
                raise TypeError(f"dataset factory {src!r} returned {type(ds).__name__}, "
                                f"expected Dataset")
        else:
            from compare.datasets import load_named

            if p:
                raise ValueError(f"dataset {src!r} takes no parameters, got {sorted(p)}")
            ds = load_named(src)
        if self.steps is not None and self.steps < ds.n_steps:
            ds = ds.truncated(self.steps)
        return ds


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
        tag = _short_hash(self.to_dict())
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


@dataclass
class RunResult:
    """Everything one run produced (JSON-able through :meth:`to_dict`).

    Attributes
    ----------
    spec : RunSpec
    status : {"ok", "failed", "skipped"}
    metrics : dict of str to float
        Scalar metrics (see :func:`run_method`); NaN where not applicable.
    stats : dict of str to float
        The mapper's own counters (``Mapper.stats()``).
    arrays : dict of str to ndarray
        Per-step and per-checkpoint series and the final estimates (for the
        report's figures and the TUM trajectory).
    info : dict
        Dataset description, memory method, worker host.
    error, traceback, reason : str or None
        Why the run failed or was skipped.
    """

    spec: RunSpec
    status: str = STATUS_OK
    metrics: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None
    reason: str | None = None

    @property
    def run_id(self) -> str:
        """The spec's run id."""
        return self.spec.run_id

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (arrays become nested lists, non-finite numbers ``None``)."""
        return _jsonable({"run_id": self.run_id, "spec": self.spec.to_dict(),
                          "status": self.status, "metrics": self.metrics, "stats": self.stats,
                          "info": self.info, "error": self.error, "traceback": self.traceback,
                          "reason": self.reason, "arrays": self.arrays})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunResult:
        """Inverse of :meth:`to_dict` (``None`` numbers come back as NaN)."""
        return cls(spec=RunSpec.from_dict(d["spec"]), status=d["status"],
                   metrics={k: (float("nan") if v is None else v)
                            for k, v in (d.get("metrics") or {}).items()},
                   stats=dict(d.get("stats") or {}), info=dict(d.get("info") or {}),
                   arrays={k: _from_json_array(v) for k, v in (d.get("arrays") or {}).items()},
                   error=d.get("error"), traceback=d.get("traceback"), reason=d.get("reason"))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "fc":
            obj = x.astype(object)
            obj[~np.isfinite(x)] = None
            return obj.tolist()
        return x.tolist()
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _from_json_array(v: Any) -> Any:
    if isinstance(v, list):
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            return v
        if a.size and np.all(np.isfinite(a)) and np.all(a == np.round(a)) and _all_ints(v):
            return a.astype(np.int64)
        return a
    return v


def _all_ints(v: Any) -> bool:
    if isinstance(v, list):
        return all(_all_ints(x) for x in v)
    return isinstance(v, int) and not isinstance(v, bool)


# ============================================================================ methods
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


def _config_type(cls: type) -> type | None:
    explicit = getattr(cls, "config_class", None)
    if isinstance(explicit, type):
        return explicit
    try:
        hint = typing.get_type_hints(cls.__init__).get("config")
    except Exception:  # noqa: BLE001 - unresolvable annotations: no config type known
        return None
    for t in (hint, *typing.get_args(hint)):
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            return t
    return None


def _build_dataclass(target: type, values: Mapping[str, Any]) -> Any:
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
        kw[k] = _build_dataclass(sub, v) if sub is not None and isinstance(v, Mapping) else v
    return target(**kw)


def build_config(cls: type[Mapper], config: Any) -> Any:
    """The config object for ``cls`` from ``None``, a config instance or a dict of fields.

    The config dataclass is ``cls.config_class`` when the class declares one,
    otherwise the dataclass in the annotation of ``__init__``'s ``config``.
    Nested dataclass fields may be given as dicts.
    """
    if config is None or (isinstance(config, Mapping | tuple) and len(config) == 0):
        return None
    if isinstance(config, tuple):
        config = dict(config)
    if not isinstance(config, Mapping):
        return config
    target = _config_type(cls)
    if target is None:
        raise TypeError(f"{cls.__name__} declares no config dataclass (config_class or the "
                        f"annotation of __init__'s config); cannot apply {dict(config)}")
    return _build_dataclass(target, config)


def _mapper_rng(seed: int) -> np.random.Generator:
    """The mapper's generator: independent of the dataset's stream for the same seed."""
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(1,)))


# ============================================================================ memory
def _status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's resident-set high-water mark (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_kb("VmHWM") is not None
    except OSError:
        return False


def _ru_maxrss_mb() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


# ============================================================================ one run
def to_tum(poses: NDArray[np.float64], times: NDArray[np.float64] | None = None) -> str:
    """A trajectory in TUM format: ``timestamp x y z qx qy qz qw`` per line.

    Parameters
    ----------
    poses : ndarray, shape (T, 3)
        Planar poses ``(x, y, phi)``; ``z = 0`` and the quaternion is a rotation
        by ``phi`` about the z axis.
    times : ndarray, shape (T,), optional
        Time stamps in seconds; the pose index when omitted or not finite.
    """
    p = np.asarray(poses, dtype=float)
    t = np.arange(len(p), dtype=float) if times is None else np.asarray(times, dtype=float)
    if len(t) != len(p) or not np.all(np.isfinite(t)):
        t = np.arange(len(p), dtype=float)
    half = 0.5 * p[:, 2]
    rows = np.column_stack([t, p[:, 0], p[:, 1], np.zeros(len(p)), np.zeros(len(p)),
                            np.zeros(len(p)), np.sin(half), np.cos(half)])
    return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows)


class _Tracker:
    """Per-landmark error / P(true cell) at checkpoints, with O(L) convergence state."""

    def __init__(self, truth_ids, truth_xy, grid_threshold, p_threshold, keep_curves):
        self.ids = truth_ids
        self.xy = truth_xy
        self.thr = grid_threshold
        self.p_thr = p_threshold
        self.keep = keep_curves
        L = len(truth_ids)
        self.steps: list[int] = []
        self.rmse: list[float] = []
        self.coverage: list[float] = []
        self.p_mean: list[float] = []
        self.curves: list[NDArray] = []
        self.p_curves: list[NDArray] = []
        self.last_bad = np.full(L, -1, dtype=np.int64)      # last checkpoint failing
        self.last_bad_p = np.full(L, -1, dtype=np.int64)
        self.discrete = False

    def record(self, step_count: int, est, *, replace_last: bool = False) -> None:
        """Record the estimates after ``step_count`` steps (``replace_last``: overwrite the
        last checkpoint, used for the state after ``finish()``)."""
        if replace_last and self.steps:
            self.steps.pop()
            self.rmse.pop()
            self.coverage.pop()
            if self.discrete:
                self.p_mean.pop()
                if self.keep:
                    self.p_curves.pop()
            if self.keep:
                self.curves.pop()
            self.last_bad, self.last_bad_p = self._prev_bad, self._prev_bad_p
        L = len(self.ids)
        j = len(self.steps)
        self._prev_bad = self.last_bad.copy()
        self._prev_bad_p = self.last_bad_p.copy()
        err = np.full(L, np.nan)
        pos = np.searchsorted(self.ids, est.ids)
        posc = np.minimum(pos, max(L - 1, 0))
        hit = (pos < L) & (self.ids[posc] == est.ids) if L else np.zeros(len(est.ids), bool)
        rows = pos[hit]
        err[rows] = M.landmark_errors(est.mean[hit], self.xy[rows])
        self.steps.append(int(step_count))
        s = M.summarize_errors(err)
        self.rmse.append(s.rmse)
        self.coverage.append(float(np.count_nonzero(np.isfinite(err)) / L) if L else np.nan)
        bad = ~(err < self.thr)
        self.last_bad[bad] = j
        if est.cells is not None:
            self.discrete = True
            truth = np.full((len(est.ids), 2), np.nan)
            truth[hit] = self.xy[rows]
            p = np.full(L, np.nan)
            p[rows] = M.prob_true_cell(est.cells, truth)[hit]
            self.p_mean.append(float(np.nanmean(p)) if np.isfinite(p).any() else np.nan)
            self.last_bad_p[~(p > self.p_thr)] = j
            if self.keep:
                self.p_curves.append(p)
        if self.keep:
            self.curves.append(err)

    def convergence(self, p: bool = False) -> NDArray[np.int64]:
        last = self.last_bad_p if p else self.last_bad
        S = len(self.steps)
        steps = np.asarray(self.steps, dtype=np.int64)
        first = last + 1
        return np.where(first < S, steps[np.minimum(first, max(S - 1, 0))], -1) if S else \
            np.full(len(last), -1, dtype=np.int64)


def _drive(cls, cfg, ds: Dataset, seed: int, tracker: _Tracker | None, every: int,
           progress: str | None):
    """Construct the mapper, feed every step (timing only ``step``), finish, final estimates."""
    T = ds.n_steps
    t0 = time.perf_counter()
    mapper = cls(ds.info, cfg, rng=_mapper_rng(seed))
    construct_s = time.perf_counter() - t0
    has_cov = bool(getattr(cls, "has_pose_covariance", True))
    poses = np.empty((T + 1, 3))
    covs = np.full((T + 1, 3, 3), np.nan) if has_cov else None
    pe = mapper.pose()
    poses[0] = pe.mean
    if covs is not None and pe.cov is not None:
        covs[0] = pe.cov
    step_ns = np.zeros(T, dtype=np.int64)
    clock = time.perf_counter_ns
    bar = None
    if progress is not None:
        from tqdm.auto import tqdm

        bar = tqdm(total=T, desc=progress, unit="step", leave=False)
    for t in range(T):
        step = ds.step(t)
        a = clock()
        try:
            mapper.step(step)
        except Exception as exc:
            exc.splam_step = t  # type: ignore[attr-defined]
            exc.add_note(f"(splam harness: raised by {cls.__name__}.step at step {t})")
            raise
        step_ns[t] = clock() - a
        pe = mapper.pose()
        poses[t + 1] = pe.mean
        if covs is not None and pe.cov is not None:
            covs[t + 1] = pe.cov
        if tracker is not None and ((t + 1) % every == 0 or t == T - 1):
            tracker.record(t + 1, mapper.landmarks())
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    t0 = time.perf_counter()
    mapper.finish()
    finish_s = time.perf_counter() - t0
    final = mapper.landmarks()
    if tracker is not None and T > 0:
        tracker.record(T, final, replace_last=True)  # smoothers change estimates at finish
    return mapper, construct_s, finish_s, poses, covs, step_ns, final


def run_method(method: str, dataset: Dataset | DatasetSpec, *, seed: int = 0,
               config: Any = None, record_every: int | None = 1, label: str | None = None,
               error_threshold: float | None = None, p_threshold: float = 0.5,
               progress: bool = False) -> RunResult:
    """Run one method over a whole dataset in this process and measure it.

    Parameters
    ----------
    method : str
        Registry name or ``"package.module:Class"``.
    dataset : Dataset or DatasetSpec
        The data, or the recipe that builds it.
    seed : int
        Seed of the mapper's generator.
    config : dataclass instance, dict of fields, or None
    record_every : int or None
        Checkpoint interval for landmark estimates (None: about 100 checkpoints).
    label : str, optional
        Display name.
    error_threshold, p_threshold : float
        Convergence thresholds (see :class:`RunSpec`).
    progress : bool
        Show a tqdm bar over the steps.

    Returns
    -------
    RunResult
        ``metrics`` holds ``step_median_us``, ``step_p95_us``, ``step_total_s``,
        ``construct_s``, ``finish_s``, ``wall_s``, ``peak_rss_mb``,
        ``baseline_rss_mb``, ``mapper_rss_mb`` and, with ground truth, the landmark
        metrics of :func:`compare.metrics.landmark_accuracy` (``lm_*``,
        ``p_true_cell_*``), ``ate_rmse`` (final trajectory, no alignment),
        ``ate_rmse_se2``, ``heading_rmse``, ``online_ate_rmse`` (the pose after each
        step), ``pose_nees_mean``, ``lm_nees_mean``, ``anchor_rmse``,
        ``conv_frac`` / ``conv_step_median`` / ``conv_step_max`` (error below
        threshold) and ``conv_p_*`` (P(true cell) above threshold). Exceptions
        propagate (:func:`execute` turns them into a failed result).
    """
    t_wall = time.perf_counter()
    if isinstance(dataset, DatasetSpec):
        spec_ds = dataset
        t0 = time.perf_counter()
        ds = dataset.build()
        dataset_s = time.perf_counter() - t0
    else:
        spec_ds, ds, dataset_s = DatasetSpec(source=f"<in-memory {dataset.name}>"), dataset, 0.0
    if config is None or isinstance(config, Mapping | tuple):
        config = {**COMPARISON_DEFAULTS.get(method, {}), **dict(config or {})}
    if isinstance(config, Mapping | tuple):
        cfg_items = dict(config)
    elif dataclasses.is_dataclass(config) and not isinstance(config, type):
        cfg_items = dataclasses.asdict(config)  # recorded so that run ids tell configs apart
    else:
        cfg_items = {}
    spec = RunSpec(method=method, dataset=spec_ds, seed=seed,
                   config=cfg_items, label=label, record_every=record_every,
                   error_threshold=error_threshold, p_threshold=p_threshold)
    cls = resolve_method(method)
    cfg = build_config(cls, config)
    T = ds.n_steps
    every = record_every or max(1, math.ceil(T / DEFAULT_CHECKPOINTS))
    truth = ds.has_ground_truth
    known_anchor = ds.anchor_positions is not None
    map_mask = ~np.isin(ds.landmark_ids, ds.anchor_ids)
    if ds.true_landmarks is not None:
        map_mask &= np.isfinite(ds.true_landmarks).all(1)
    map_ids = ds.landmark_ids[map_mask]
    cell = ds.domain.cell_size
    thr = float(error_threshold) if error_threshold is not None else 0.5 * min(cell)
    tracker = None
    if ds.true_landmarks is not None:
        tracker = _Tracker(map_ids, ds.true_landmarks[map_mask], thr, p_threshold,
                           keep_curves=len(map_ids) <= CURVE_CAP)

    import gc

    gc.collect()
    reset = _reset_peak_rss()
    baseline_mb = (_status_kb("VmRSS") or 0) / 1024.0 if reset else _ru_maxrss_mb()

    with warnings.catch_warnings(record=True) as caught:  # diagnostics go to the result
        mapper, construct_s, finish_s, poses, covs, step_ns, final = _drive(
            cls, cfg, ds, seed, tracker, every, spec.display if progress else None)
    seen_w: dict[str, None] = {}
    for w in caught:
        seen_w.setdefault(f"{w.category.__name__}: {w.message}", None)
    diagnostics = list(seen_w)[:20]
    if reset:
        peak_mb = (_status_kb("VmHWM") or 0) / 1024.0
        mem_method = "VmHWM since reset via /proc/self/clear_refs (Linux), worker process"
    else:
        peak_mb = _ru_maxrss_mb()
        mem_method = "resource.getrusage ru_maxrss (lifetime peak of the worker process)"

    smoothed = mapper.trajectory()
    traj = poses if smoothed is None else np.asarray(smoothed, dtype=float)
    stats = {str(k): (float(v) if isinstance(v, int | float | np.number) else v)
             for k, v in (mapper.stats() or {}).items()}

    metrics: dict[str, Any] = {}
    metrics.update(M.time_summary(step_ns))
    metrics.update(construct_s=construct_s, finish_s=finish_s, dataset_s=dataset_s,
                   peak_rss_mb=peak_mb, baseline_rss_mb=baseline_mb,
                   mapper_rss_mb=max(peak_mb - baseline_mb, 0.0) if reset else float("nan"),
                   n_landmarks=int(len(ds.landmark_ids)), n_mapped_truth=int(len(map_ids)),
                   n_estimated=int(len(final)), n_measurements=ds.n_measurements,
                   has_truth=bool(truth), error_threshold=thr, p_threshold=p_threshold,
                   smoothed=smoothed is not None)
    arrays: dict[str, Any] = {"step_ns": step_ns, "trajectory": traj, "online_poses": poses}
    if covs is not None:  # growth of the position uncertainty (observability diagnostic)
        arrays["pose_std_xy"] = np.sqrt(np.maximum(covs[:, 0, 0] + covs[:, 1, 1], 0.0))
    if ds.times is not None:
        arrays["times"] = np.asarray(ds.times, dtype=float)
    _final_arrays(arrays, final, len(final) <= CURVE_CAP)

    if ds.true_landmarks is not None:
        acc = M.landmark_accuracy(final, ds.landmark_ids, ds.true_landmarks,
                                  exclude_ids=ds.anchor_ids)
        per = acc.pop("per_landmark")
        metrics.update(acc)
        if len(per["ids"]) <= CURVE_CAP:
            arrays["final_error"] = per["error"]
            arrays["final_error_ids"] = per["ids"]
            if "nees" in per:
                arrays["final_nees"] = per["nees"]
            if "p_true_cell" in per:
                arrays["final_p_true_cell"] = per["p_true_cell"]
        anchors_est = ~known_anchor and len(ds.anchor_ids) > 0
        if anchors_est:
            i, j = M.match_ids(final.ids, ds.anchor_ids)
            a_xy = ds.true_landmark(ds.anchor_ids[j]) if len(j) else np.zeros((0, 2))
            metrics["anchor_rmse"] = M.summarize_errors(
                M.landmark_errors(final.mean[i], a_xy)).rmse
    if tracker is not None:
        conv = tracker.convergence()
        seen = np.isin(map_ids, final.ids)
        _conv_metrics(metrics, "conv", conv[seen])
        arrays["checkpoints"] = np.asarray(tracker.steps, dtype=np.int64)
        arrays["ckpt_lm_rmse"] = np.asarray(tracker.rmse)
        arrays["ckpt_coverage"] = np.asarray(tracker.coverage)
        if tracker.discrete:
            _conv_metrics(metrics, "conv_p", tracker.convergence(p=True)[seen])
            arrays["ckpt_p_true_mean"] = np.asarray(tracker.p_mean)
        if tracker.keep:
            arrays["curve_ids"] = map_ids
            arrays["ckpt_lm_error"] = (np.stack(tracker.curves) if tracker.curves
                                       else np.zeros((0, len(map_ids))))
            if tracker.discrete:
                arrays["ckpt_p_true"] = np.stack(tracker.p_curves)
                arrays["conv_p_step"] = tracker.convergence(p=True)
            arrays["conv_step"] = conv
    arrays["anchor_ids"] = np.asarray(ds.anchor_ids, dtype=np.int64)
    if len(ds.landmark_ids) <= CURVE_CAP and ds.true_landmarks is not None:
        arrays["truth_ids"] = np.asarray(ds.landmark_ids, dtype=np.int64)
        arrays["truth_xy"] = np.asarray(ds.true_landmarks, dtype=float)
    if ds.true_poses is not None:
        tp = ds.true_poses
        arrays["true_poses"] = np.asarray(tp, dtype=float)
        for name, est in (("", traj), ("online_", poses)):
            te = M.trajectory_error(est, tp, align="none")
            metrics[f"{name}ate_rmse"] = te["ate_rmse"]
            metrics[f"{name}heading_rmse"] = te["heading_rmse"]
        metrics["ate_max"] = M.trajectory_error(traj, tp)["ate_max"]
        metrics["ate_rmse_se2"] = M.trajectory_error(traj, tp, align="se2")["ate_rmse"]
        pos_err, head_err = M.pose_errors(poses, tp)
        arrays["pose_error"] = pos_err
        arrays["heading_error"] = head_err
        if covs is not None:
            e = poses - tp
            e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
            pn = M.nees(e, covs)
            arrays["pose_nees"] = pn
            metrics["pose_nees_mean"] = float(np.nanmean(pn)) if np.isfinite(pn).any() \
                else float("nan")
    info = {"dataset": ds.name, "dataset_label": spec_ds.label(), "n_steps": T,
            "sensor": ds.sensor.value, "memory_method": mem_method, "host": platform.node(),
            "pid": os.getpid(), "record_every": every, "diagnostics": diagnostics,
            "grid": ds.domain.as_array().tolist(),
            "map_grid": None if mapper.map_grid is None else mapper.map_grid.as_array().tolist()}
    metrics["wall_s"] = time.perf_counter() - t_wall
    return RunResult(spec=spec, status=STATUS_OK, metrics=metrics, stats=stats,
                     arrays=arrays, info=info)


def _final_arrays(arrays: dict, final, keep_cells: bool) -> None:
    arrays["lm_ids"] = np.asarray(final.ids, dtype=np.int64)
    arrays["lm_mean"] = np.asarray(final.mean, dtype=float)
    if final.cov is not None:
        arrays["lm_cov"] = np.asarray(final.cov, dtype=float)
    if final.argmax is not None:
        arrays["lm_argmax"] = np.asarray(final.argmax, dtype=float)
    if final.cells is not None and keep_cells:
        arrays["cells_offsets"] = np.asarray(final.cells.offsets, dtype=np.int64)
        arrays["cells_cells"] = np.asarray(final.cells.cells, dtype=np.int64)
        arrays["cells_probs"] = np.asarray(final.cells.probs, dtype=float)
        arrays["cells_grid"] = final.cells.grid.as_array()


def _conv_metrics(metrics: dict, prefix: str, conv: NDArray[np.int64]) -> None:
    done = conv[conv >= 0]
    metrics[f"{prefix}_frac"] = float(len(done) / len(conv)) if len(conv) else float("nan")
    metrics[f"{prefix}_step_median"] = float(np.median(done)) if len(done) else float("nan")
    metrics[f"{prefix}_step_max"] = float(done.max()) if len(done) else float("nan")


def execute(spec: RunSpec | Mapping[str, Any]) -> dict[str, Any]:
    """Run a spec and return its result as a JSON-able dict; never raises.

    This is the worker entry point (it runs in a fresh process). A failure is
    returned as ``status="failed"`` with the error, its traceback and, for
    project errors, the step.
    """
    if not isinstance(spec, RunSpec):
        spec = RunSpec.from_dict(spec)
    try:
        res = run_method(spec.method, spec.dataset, seed=spec.seed, config=dict(spec.config),
                         record_every=spec.record_every, label=spec.label,
                         error_threshold=spec.error_threshold, p_threshold=spec.p_threshold)
        res.spec = spec
        return res.to_dict()
    except BaseException as exc:  # noqa: BLE001 - a failed run is a result, not a crash
        if isinstance(exc, KeyboardInterrupt):
            raise
        err = RunResult(spec=spec, status=STATUS_FAILED, error=f"{type(exc).__name__}: {exc}",
                        traceback=traceback.format_exc(),
                        info={"host": platform.node(), "pid": os.getpid(),
                              "failed_step": getattr(exc, "splam_step",
                                                     getattr(exc, "step", None))})
        return err.to_dict()


def execute_subprocess(spec: RunSpec | Mapping[str, Any]) -> dict[str, Any]:
    """Run a spec in a fresh Python subprocess (used on Dask workers).

    Dask workers are long-lived (and may run tasks in threads), so each run gets
    its own interpreter for clean timings and memory. ``sys.path`` is passed on
    through ``PYTHONPATH``.
    """
    d = spec.to_dict() if isinstance(spec, RunSpec) else dict(spec)
    with tempfile.TemporaryDirectory(prefix="splam-run-") as tmp:
        spec_path, out_path = Path(tmp) / "spec.json", Path(tmp) / "result.json"
        spec_path.write_text(json.dumps(d))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        proc = subprocess.run([sys.executable, "-m", "compare.harness", str(spec_path),
                               str(out_path)], env=env, capture_output=True, text=True,
                              check=False)
        if proc.returncode == 0 and out_path.exists():
            return json.loads(out_path.read_text())
        return RunResult(spec=RunSpec.from_dict(d), status=STATUS_FAILED,
                         error=f"worker process died with exit code {proc.returncode}",
                         traceback=proc.stderr[-4000:],
                         info={"host": platform.node()}).to_dict()


# ============================================================================ sweeps
def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_result(out_dir: Path, result: RunResult | Mapping[str, Any]) -> Path:
    """Write one run's JSON atomically to ``<out_dir>/runs/<run_id>.json``."""
    d = result.to_dict() if isinstance(result, RunResult) else dict(result)
    path = Path(out_dir) / "runs" / f"{d['run_id']}.json"
    _atomic_write(path, json.dumps(d, allow_nan=False))
    return path


def load_results(out_dir: str | Path) -> dict[str, RunResult]:
    """Every readable run JSON under ``<out_dir>/runs``, by run id (unreadable ones skipped)."""
    out: dict[str, RunResult] = {}
    for p in sorted((Path(out_dir) / "runs").glob("*.json")):
        try:
            d = json.loads(p.read_text())
            out[d["run_id"]] = RunResult.from_dict(d)
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def _chain_key(spec: RunSpec) -> tuple | None:
    """Runs of one method on one scaling family (all sizes and seeds) share a chain."""
    if spec.dataset.size is None:
        return None
    ds = spec.dataset.to_dict()
    ds["params"] = {k: v for k, v in ds["params"].items() if k != "size"}
    ds.pop("seed")
    d = spec.to_dict()
    d.pop("seed")
    d["dataset"] = ds
    return (spec.display, _short_hash(d))


def project_time(sizes: Sequence[float], times: Sequence[float], size: float, *,
                 prior_slope: float = 2.0) -> tuple[float, float]:
    """Projected run time at ``size`` from measured ``(sizes, times)`` of smaller sizes.

    Parameters
    ----------
    sizes, times : sequence of float
        Measured sizes and run times (s); several seeds per size are reduced to
        their median.
    size : float
        Size to project to.
    prior_slope : float
        Growth exponent assumed when only one size has been measured.

    Returns
    -------
    projected : float
        ``t_last * (size / s_last) ** slope`` (s); NaN without measurements.
    slope : float
        The log-log slope over the last two measured sizes (never below 0), or
        ``prior_slope``.
    """
    s = np.asarray(sizes, dtype=float)
    t = np.asarray(times, dtype=float)
    ok = np.isfinite(s) & np.isfinite(t) & (s > 0) & (t > 0)
    s, t = s[ok], t[ok]
    if len(s) == 0:
        return float("nan"), float("nan")
    us = np.unique(s)
    med = np.array([np.median(t[s == u]) for u in us])
    if len(us) >= 2:
        slope = max(0.0, float(np.log(med[-1] / med[-2]) / np.log(us[-1] / us[-2])))
    else:
        slope = float(prior_slope)
    return float(med[-1] * (size / us[-1]) ** slope), slope


class _LocalBackend:
    """A spawn-context process pool with a fresh process per task."""

    def __init__(self, jobs: int) -> None:
        self.capacity = jobs
        self.pool = self._make(jobs)
        self._owner: dict[Any, Any] = {}

    @staticmethod
    def _make(n: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),
                                   max_tasks_per_child=1)

    def submit(self, spec: RunSpec):
        try:
            fut = self.pool.submit(execute, spec.to_dict())
        except RuntimeError:  # BrokenProcessPool (a RuntimeError) or shut down: renew
            self.pool = self._make(self.capacity)
            fut = self.pool.submit(execute, spec.to_dict())
        self._owner[fut] = self.pool
        return fut

    def isolate(self, spec: RunSpec):
        """Run alone in a pool of its own (after a worker death broke the shared pool)."""
        pool = self._make(1)
        fut = pool.submit(execute, spec.to_dict())
        self._owner[fut] = pool
        return fut

    def wait(self, futures):
        from concurrent.futures import FIRST_COMPLETED, wait

        return wait(futures, return_when=FIRST_COMPLETED)[0]

    def outcome(self, fut) -> tuple[dict | None, BaseException | None]:
        pool = self._owner.pop(fut, None)
        try:
            return fut.result(), None
        except BaseException as exc:  # noqa: BLE001
            if self.is_broken(exc) and pool is self.pool:
                self.pool = self._make(self.capacity)  # the shared pool is unusable now
            if pool is not None and pool is not self.pool:
                pool.shutdown(wait=True)
            return None, exc

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        from concurrent.futures.process import BrokenProcessPool

        return isinstance(exc, BrokenProcessPool)

    def close(self) -> None:
        # wait=True: with max_tasks_per_child, shutdown(wait=False) races the pool's manager
        # thread (CPython 3.11 raises in _adjust_process_count and can hang at exit)
        self.pool.shutdown(wait=True, cancel_futures=True)


class _InlineBackend:
    """Runs in this process (``jobs=0``): for debugging; memory figures are not isolated."""

    capacity = 1

    def submit(self, spec: RunSpec):
        from concurrent.futures import Future

        fut: Future = Future()
        fut.set_result(execute(spec))
        return fut

    isolate = submit

    def wait(self, futures):
        return set(futures)

    @staticmethod
    def outcome(fut) -> tuple[dict | None, BaseException | None]:
        return fut.result(), None

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        return False

    def close(self) -> None:
        pass


class _DaskBackend:
    """A Dask distributed cluster; each run in a subprocess of a worker."""

    def __init__(self, address: str) -> None:
        from distributed import Client

        self.client = Client(address, set_as_default=False)
        n = sum(w.get("nthreads", 1) for w in
                self.client.scheduler_info().get("workers", {}).values())
        self.capacity = max(1, n)

    def submit(self, spec: RunSpec):
        return self.client.submit(execute_subprocess, spec.to_dict(), pure=False,
                                  key=f"splam-{spec.run_id}-{time.time_ns()}")

    isolate = submit

    def wait(self, futures):
        while True:  # poll: distributed.wait would need this client to be the default one
            done = {f for f in futures if f.done()}
            if done:
                return done
            time.sleep(0.05)

    @staticmethod
    def outcome(fut) -> tuple[dict | None, BaseException | None]:
        try:
            return fut.result(), None
        except BaseException as exc:  # noqa: BLE001
            return None, exc

    @staticmethod
    def is_broken(exc: BaseException) -> bool:
        return False

    def close(self) -> None:
        self.client.close()


def run_sweep(specs: Sequence[RunSpec], out_dir: str | Path, *, jobs: int = 1,
              scheduler: str | None = None, resume: bool = False, retry_failed: bool = False,
              quiet: bool = False, budget: float | None = None, prior_slope: float = 2.0,
              sweep_config: Mapping[str, Any] | None = None,
              on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Execute runs in worker processes, writing each result as it finishes.

    Parameters
    ----------
    specs : sequence of RunSpec
        Unique runs (duplicated run ids are an error).
    out_dir : path
        Results folder: ``runs/<run_id>.json`` plus ``runs.csv`` and
        ``results.json`` (rewritten after every run).
    jobs : int
        Local worker processes (``0``: run in this process, for debugging).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://HOST:PORT``); overrides ``jobs``.
    resume : bool
        Skip runs already recorded in ``runs/`` (``ok`` or ``failed``; runs skipped by
        the budget are decided again).
    retry_failed : bool
        With ``resume``, run the recorded failures again.
    quiet : bool
        No progress bar.
    budget : float, optional
        Seconds per run: scaling runs projected to exceed it are skipped.
    prior_slope : float
        Growth exponent assumed for the projection after a single size.
    sweep_config : dict, optional
        Recorded in ``results.json``.
    on_result : callable, optional
        Called with each finished (or skipped) result.

    Returns
    -------
    list of RunResult
        In the order of ``specs``.
    """
    from compare import report

    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"duplicate runs in the sweep: {dup[:3]}")
    done: dict[str, RunResult] = {}
    if resume:
        keep = (STATUS_OK,) if retry_failed else (STATUS_OK, STATUS_FAILED)
        for rid, res in load_results(out).items():
            if rid in ids and res.status in keep:
                done[rid] = res
    cfg = dict(sweep_config or {})
    cfg.update(jobs=jobs, scheduler=scheduler, budget=budget, prior_slope=prior_slope,
               resume=resume, retry_failed=retry_failed)

    from tqdm.auto import tqdm

    bar = tqdm(total=len(specs), initial=len(done), desc="runs", unit="run", disable=quiet)

    def finish(res: RunResult) -> None:
        done[res.run_id] = res
        write_result(out, res)
        report.write_aggregates(out, [done[i] for i in ids if i in done], cfg)
        bar.update(1)
        bar.set_postfix_str(f"{res.spec.display} {res.status}", refresh=False)
        if on_result is not None:
            on_result(res)

    pending = [s for s in specs if s.run_id not in done]
    chains: dict[tuple, list[RunSpec]] = {}
    for s in specs:
        k = _chain_key(s)
        if k is not None:
            chains.setdefault(k, []).append(s)

    def ready(s: RunSpec) -> bool:
        k = _chain_key(s)
        if k is None or budget is None:
            return True
        return all(o.run_id in done for o in chains[k] if o.dataset.size < s.dataset.size)

    def skip_reason(s: RunSpec) -> str | None:
        k = _chain_key(s)
        if k is None or budget is None:
            return None
        smaller = [done[o.run_id] for o in chains[k] if o.dataset.size < s.dataset.size]
        if any(r.status == STATUS_SKIPPED for r in smaller):
            return "skipped: a smaller size of this method was already over the budget"
        ok = [r for r in smaller if r.status == STATUS_OK]
        if not ok:
            return None
        proj, slope = project_time([r.spec.dataset.size for r in ok],
                                   [r.metrics.get("wall_s", np.nan) for r in ok],
                                   s.dataset.size, prior_slope=prior_slope)
        if np.isfinite(proj) and proj > budget:
            return (f"skipped: projected run time {proj:.3g} s (log-log slope {slope:.2f} from "
                    f"smaller sizes) exceeds the budget of {budget:g} s")
        return None

    if scheduler:
        backend: Any = _DaskBackend(scheduler)
    elif jobs <= 0:
        backend = _InlineBackend()
    else:
        backend = _LocalBackend(jobs)
    running: dict[Any, tuple[RunSpec, bool]] = {}
    try:
        while pending or running:
            # launch what is ready, up to the backend's capacity (nothing queued beyond it, so
            # a worker death affects at most the runs in flight)
            for s in list(pending):
                if len(running) >= backend.capacity:
                    break
                if not ready(s):
                    continue
                pending.remove(s)
                reason = skip_reason(s)
                if reason is not None:
                    finish(RunResult(spec=s, status=STATUS_SKIPPED, reason=reason))
                    continue
                running[backend.submit(s)] = (s, False)
            if not running:
                if any(ready(s) for s in pending):
                    continue  # skipped runs made room; launch the next ones
                if pending:
                    raise RuntimeError("sweep scheduling stalled")  # chains are size-ordered
                break
            for fut in backend.wait(list(running)):
                s, isolated = running.pop(fut)
                d, exc = backend.outcome(fut)
                if exc is not None and backend.is_broken(exc) and not isolated:
                    running[backend.isolate(s)] = (s, True)  # retry alone to find the culprit
                    continue
                if exc is not None:
                    msg = (f"worker process died ({type(exc).__name__}: {exc})"
                           if backend.is_broken(exc) else f"{type(exc).__name__}: {exc}")
                    res = RunResult(spec=s, status=STATUS_FAILED, error=msg,
                                    traceback="".join(traceback.format_exception(exc)))
                else:
                    res = RunResult.from_dict(d)
                finish(res)
    finally:
        bar.close()
        backend.close()
    results = [done[i] for i in ids]
    report.write_aggregates(out, results, cfg)
    return results


def scaling_specs(methods: Sequence[str], family: str, sizes: Sequence[int],
                  seeds: Sequence[int], *, steps: int | None = None,
                  overrides: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Run specs of a scaling sweep: every method x size x seed (same data per size and seed)."""
    out = []
    for size in sorted(int(s) for s in sizes):
        for seed in seeds:
            p = dict(overrides or {})
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("scaling", seed=seed, family=family, size=size, **p)
            out.extend(RunSpec(method=m, dataset=ds, seed=seed) for m in methods)
    return out


def environment() -> dict[str, Any]:
    """Versions (python, numpy, scipy, gtsam, matplotlib) and machine of this process."""
    from importlib import metadata

    vers = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "gtsam", "matplotlib", "dask", "distributed", "tqdm"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    return {"versions": vers, "machine": {"platform": platform.platform(),
                                          "processor": platform.processor() or platform.machine(),
                                          "cpu_count": os.cpu_count(), "node": platform.node()}}


def _main(argv: Sequence[str]) -> int:
    """``python -m compare.harness SPEC.json RESULT.json``: run one spec (subprocess worker)."""
    if len(argv) != 2:
        print("usage: python -m compare.harness SPEC.json RESULT.json", file=sys.stderr)
        return 2
    spec = json.loads(Path(argv[0]).read_text())
    _atomic_write(Path(argv[1]), json.dumps(execute(spec), allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
