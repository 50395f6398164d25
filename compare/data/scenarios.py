"""Registry of datasets by name, as :mod:`compare.core.methods` registers methods.

A *scenario* is a named recipe that builds a :class:`hybrid.data.Dataset` from a
random generator and keyword parameters, together with the schema of those
parameters (their names and type hints), so that a sweep's datasets can be
checked (:func:`check_dataset`) before its first run starts, without building
any data. Adding a dataset means adding one :class:`Scenario` to
:data:`SCENARIOS` (or calling :func:`register_scenario`).

Besides the registered names, a dataset source may be

* a path to a saved ``.npz`` dataset (:func:`compare.data.io.load_dataset`; no parameters);
* ``"package.module:function"``, called as ``function(rng=..., **params)`` and
  required to return a :class:`~hybrid.data.Dataset` (its keyword parameters
  and their annotations are the schema).
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compare.data.configs import coerce_value, field_hints, unknown_key_error
from compare.data.datasets import plaza, victoria_park
from compare.data.io import load_dataset
from compare.data.simulate import (
    SCALING_FAMILIES,
    PaperScenarioConfig,
    ScalingConfig,
    paper_scenario,
    scaling_family,
    scaling_scenario,
)
from hybrid.data import Dataset

__all__ = ["Scenario", "SCENARIOS", "register_scenario", "scenario_names", "resolve_source",
           "coerce_dataset_params", "check_dataset", "build_dataset", "check_steps",
           "check_file", "MAX_STEPS", "MAX_SIZE"]

Builder = Callable[[np.random.Generator, dict[str, Any]], Dataset]

#: The most steps a run may have: ten times the longest run of the README's sweeps (the
#: coverage family at M = 100,000, 211,000 steps), about 1 GB of data. More is refused
#: before anything runs, not found out by allocating it.
MAX_STEPS = 2_000_000
#: The most landmarks a scaling dataset may have (``size``): five times the README's
#: largest; a coverage run at this size is about 1.05 million steps.
MAX_SIZE = 500_000


@dataclass(frozen=True)
class Scenario:
    """A named dataset recipe.

    Attributes
    ----------
    name : str
        The name used on the command line and in :class:`compare.core.specs.DatasetSpec`.
    summary : str
        One line for ``--help``.
    builder : callable
        ``builder(rng, params) -> Dataset``; deterministic in ``rng``.
    parameters : callable
        ``parameters() -> {name: type hint}``, the accepted parameters (called lazily so
        that listing scenarios imports nothing heavy); None: any keyword is accepted.
    check : callable, optional
        ``check(params)``: cheap semantic checks of typed parameters (e.g. building
        the config dataclass, which runs its own validation); raises ValueError.
    required : tuple of str
        Parameters that must be given.
    steps_param : str or None
        The generator parameter that sets the number of steps (``n_steps``); None:
        ``steps`` truncates the built dataset.
    anchors_param : str or None
        The parameter that sets the number of anchors (for ``--anchors K``).
    simulated : bool
        Whether the scenario is a simulator (``splam simulate`` offers those).
    path : str or None
        The file of a saved dataset (:func:`check_dataset` loads it once to check it).
    ground_truth : bool
        Whether its datasets carry ground truth; comparisons on those without it add a
        reference run (:func:`compare.experiments.comparison.compare_specs`).
    """

    name: str
    summary: str
    builder: Builder
    parameters: Callable[[], dict[str, Any] | None]
    check: Callable[[dict[str, Any]], None] | None = None
    required: tuple[str, ...] = ()
    steps_param: str | None = None
    anchors_param: str | None = None
    simulated: bool = False
    ground_truth: bool = True
    path: str | None = None


# ============================================================================ built-ins
def _paper_params() -> dict[str, Any]:
    return field_hints(PaperScenarioConfig)


def _paper_check(p: dict[str, Any]) -> None:
    PaperScenarioConfig(**p)


def _paper_build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
    return paper_scenario(PaperScenarioConfig(**p), rng=rng)


#: ScalingConfig fields a scaling family sets itself (not parameters of the recipe)
_SCALING_SET_BY_FAMILY = ("n_landmarks", "family")


def _scaling_params() -> dict[str, Any]:
    fields = {k: v for k, v in field_hints(ScalingConfig).items()
              if k not in _SCALING_SET_BY_FAMILY}
    return {"family": typing.Literal[tuple(SCALING_FAMILIES)], "size": int, **fields}


def _scaling_check(p: dict[str, Any]) -> None:
    rest = dict(p)
    family, size = rest.pop("family"), rest.pop("size")
    if size < 1:
        raise ValueError(f"size must be a positive integer (the number of landmarks), got "
                         f"{size}")
    if size > MAX_SIZE:
        raise ValueError(f"size must be at most {MAX_SIZE} landmarks (the limit of a scaling "
                         f"dataset, compare.data.scenarios.MAX_SIZE), got {size}")
    scaling_family(family, int(size), **rest)


def _scaling_build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
    family, size = p.pop("family"), int(p.pop("size"))
    return scaling_scenario(scaling_family(family, size, **p), rng=rng)


def _keyword_params(fn: Callable, skip: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """The keyword parameters of ``fn`` with their type hints (None if it takes ``**kw``)."""
    sig = inspect.signature(fn)
    try:
        hints = typing.get_type_hints(fn)
    except Exception:  # noqa: BLE001
        hints = {}
    out: dict[str, Any] = {}
    for name, par in sig.parameters.items():
        if par.kind is inspect.Parameter.VAR_KEYWORD:
            return None
        if name in skip or par.kind in (inspect.Parameter.VAR_POSITIONAL,
                                        inspect.Parameter.POSITIONAL_ONLY):
            continue
        out[name] = hints.get(name, Any)
    return out


def _victoria_params() -> dict[str, Any] | None:
    return _keyword_params(victoria_park)


def _victoria_build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
    return victoria_park(**p)


def _plaza(which: int) -> Scenario:
    def params() -> dict[str, Any] | None:
        return _keyword_params(plaza, skip=("which",))

    def build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
        return plaza(which, **p)

    return Scenario(f"plaza{which}", f"Plaza{which} range-only data (gtsam wheel, "
                                     f"4 beacons, ground truth)", build, params)


#: name -> scenario; the one place a dataset is registered
SCENARIOS: dict[str, Scenario] = {}


def register_scenario(scenario: Scenario, *, replace: bool = False) -> Scenario:
    """Add ``scenario`` to :data:`SCENARIOS` (an existing name needs ``replace=True``)."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", scenario.name):
        raise ValueError(f"scenario names are identifiers, got {scenario.name!r}")
    if scenario.name in SCENARIOS and not replace:
        raise ValueError(f"scenario {scenario.name!r} is already registered")
    SCENARIOS[scenario.name] = scenario
    return scenario


for _s in (
    Scenario("paper", "the paper's section 3 circle (compare.data.simulate.PaperScenarioConfig)",
             _paper_build, _paper_params, _paper_check, steps_param="n_steps",
             anchors_param="n_anchors", simulated=True),
    Scenario("scaling", "the scalable generator: params family and size, ScalingConfig "
                        "fields", _scaling_build, _scaling_params, _scaling_check,
             required=("family", "size"), steps_param="n_steps", anchors_param="n_anchors",
             simulated=True),
    Scenario("victoria", "Victoria Park range-bearing data (gtsam wheel, no ground truth)",
             _victoria_build, _victoria_params, anchors_param="n_anchors", ground_truth=False),
    _plaza(1),
    _plaza(2),
):
    register_scenario(_s)


def scenario_names(*, simulated: bool | None = None) -> list[str]:
    """Registered names (only simulators, or only data files, when ``simulated`` is given)."""
    return [n for n, s in SCENARIOS.items() if simulated is None or s.simulated == simulated]


# ============================================================================ other sources
def _is_factory(source: str) -> bool:
    return (":" in source and not Path(source).exists()
            and not re.match(r"^[A-Za-z]:[\\/]", source))


def _factory(source: str) -> Scenario:
    module, _, name = source.partition(":")
    if not module or not name:
        raise ValueError(f"a dataset factory is 'package.module:function', got {source!r}")
    try:
        obj: Any = importlib.import_module(module)
        for part in name.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"dataset factory {source!r} cannot be imported: "
                         f"{type(exc).__name__}: {exc}") from None
    if not callable(obj):
        raise ValueError(f"dataset factory {source!r} is not callable")
    fn = obj

    def build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
        ds = fn(rng=rng, **p)
        if not isinstance(ds, Dataset):
            raise TypeError(f"dataset factory {source!r} returned {type(ds).__name__}, "
                            f"expected Dataset")
        return ds

    return Scenario(source, f"dataset factory {source}", build,
                    lambda: _keyword_params(fn, skip=("rng",)))


def _file(source: str) -> Scenario:
    def build(rng: np.random.Generator, p: dict[str, Any]) -> Dataset:
        return load_dataset(Path(source))

    return Scenario(source, f"saved dataset {source}", build, dict, path=source)


def _looks_like_path(source: str) -> bool:
    return bool(Path(source).suffix) or os.sep in source or bool(os.altsep and os.altsep
                                                                 in source)


def resolve_source(source: str) -> Scenario:
    """The :class:`Scenario` of a dataset source: a registered name (any letter case), a
    saved ``.npz`` file or ``package.module:function``.

    Raises
    ------
    ValueError
        An unknown name, a missing file, or a factory that does not import.
    """
    if not isinstance(source, str) or not source:
        raise ValueError(f"dataset source must be a non-empty string, got {source!r}")
    if source in SCENARIOS:
        return SCENARIOS[source]
    if source.lower() in SCENARIOS and not SCENARIOS[source.lower()].simulated:
        return SCENARIOS[source.lower()]
    if Path(source).is_file():
        return _file(source)
    if _is_factory(source):
        return _factory(source)
    if _looks_like_path(source):
        raise ValueError(f"dataset file not found: {source}")
    raise ValueError(f"unknown scenario {source!r}; expected one of {', '.join(SCENARIOS)}, a "
                     f"saved .npz file or package.module:function")


# ============================================================================ checks
def check_steps(steps: Any, what: str = "steps") -> None:
    """``steps`` must be None or an integer from 1 to :data:`MAX_STEPS` (a bool is not an
    integer).

    Raises
    ------
    ValueError
        Naming ``what``, the value and the limit.
    """
    if steps is None:
        return
    if isinstance(steps, bool | np.bool_) or not isinstance(steps, int | np.integer) \
            or steps < 1:
        raise ValueError(f"{what} must be a positive integer (at least 1), got {steps!r}")
    if steps > MAX_STEPS:
        raise ValueError(f"{what} must be at most {MAX_STEPS} (the limit of a run's steps, "
                         f"compare.data.scenarios.MAX_STEPS), got {steps}")


#: saved dataset files already checked in this process: (path, mtime, size)
_FILES_CHECKED: set[tuple[str, int, int]] = set()


def check_file(path: str | os.PathLike) -> None:
    """Load a saved dataset once to check it (again only when the file changed).

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    hybrid.errors.FileFormatError
        A ``ValueError`` naming the file and what is wrong (truncated, corrupt, invalid
        contents with the step and landmark): the message of ``splam dataset info``.
    """
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key in _FILES_CHECKED:
        return
    load_dataset(p)
    _FILES_CHECKED.add(key)


def coerce_dataset_params(source: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """Parameters of dataset ``source`` typed by its schema (strings parsed, values checked).

    Parameters
    ----------
    source : str
        See :func:`resolve_source`.
    params : mapping of str to value
        Command-line strings (``--param KEY=VALUE``) or typed values.

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        An unknown parameter (naming the valid ones), a missing required one, or a
        value that does not fit its type.
    """
    sc = resolve_source(source)
    schema = sc.parameters()
    if schema is None:  # takes **kwargs: values as given (strings as JSON literals)
        return {k: coerce_value(Any, v, where=f"dataset {sc.name!r} parameter {k}")
                for k, v in params.items()}
    valid = sorted(schema)
    for k in params:
        if k not in schema:
            if not valid:
                raise ValueError(f"dataset {sc.name!r} takes no parameters, got {sorted(params)}")
            raise unknown_key_error(k, valid, f"dataset {sc.name!r}", what="parameter")
    missing = [k for k in sc.required if k not in params]
    if missing:
        raise ValueError(f"dataset {sc.name!r} needs parameter(s) {', '.join(missing)} "
                         f"(e.g. --param {missing[0]}=...)")
    return {k: coerce_value(schema[k], v, where=f"dataset {sc.name!r} parameter {k}")
            for k, v in params.items()}


def check_dataset(source: str, params: Mapping[str, Any] | None = None,
                  steps: int | None = None) -> None:
    """Check a dataset recipe without building any data.

    Checks that the source is known, that every parameter is one the scenario
    takes and has a value of the right type, that required parameters are there,
    the scenario's own cheap checks (building its config dataclass), and that
    ``steps`` is None or from 1 to :data:`MAX_STEPS`. A saved ``.npz`` file is the data
    itself: it is loaded and validated (once per process, :func:`check_file`). For a
    dataset whose length is the data's (real data, a saved file: no ``steps_param``),
    ``steps`` must not exceed the data's steps; such a dataset is loaded (once per
    process and parameters) to count them. ``package.module:function`` sources are not
    built here.

    Raises
    ------
    ValueError
        Naming the bad key or value and listing the valid ones.
    """
    check_steps(steps)
    typed = coerce_dataset_params(source, dict(params or {}))
    sc = resolve_source(source)
    if sc.steps_param is not None and sc.steps_param in typed:
        check_steps(typed[sc.steps_param], f"dataset {sc.name!r} parameter {sc.steps_param}")
    if sc.check is not None:
        try:
            sc.check(typed)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"dataset {sc.name!r}: {exc}") from None
    if sc.path is not None:
        check_file(sc.path)
    if steps is not None and sc.steps_param is None and not _is_factory(source):
        available = _data_steps(sc, typed)
        if steps > available:
            raise ValueError(f"--steps {steps} is more than the {available} steps of dataset "
                             f"{sc.name!r}: give --steps {available} or fewer (or leave "
                             f"--steps out to use all of them)")


#: steps of the real or saved datasets counted in this process: (name, params) -> steps
_DATA_STEPS: dict[tuple[str, str], int] = {}


def _data_steps(sc: Scenario, typed: Mapping[str, Any]) -> int:
    stamp = os.stat(sc.path).st_mtime_ns if sc.path is not None else 0  # a rewritten file
    key = (f"{sc.name}@{stamp}", repr(sorted(typed.items())))
    if key not in _DATA_STEPS:
        _DATA_STEPS[key] = int(sc.builder(np.random.default_rng(0), dict(typed)).n_steps)
    return _DATA_STEPS[key]


def build_dataset(source: str, seed: int, params: Mapping[str, Any] | None = None,
                  steps: int | None = None) -> Dataset:
    """Build the dataset of a recipe (deterministic in ``seed``).

    Parameters
    ----------
    source : str
        A registered scenario name, a saved ``.npz`` file or ``package.module:function``.
    seed : int
        Seed of the dataset's random generator (``numpy.random.default_rng(seed)``).
    params : mapping, optional
        The scenario's parameters (typed values).
    steps : int, optional
        Keep only the first ``steps`` steps.

    Returns
    -------
    Dataset
    """
    check_steps(steps)
    rng = np.random.default_rng(seed)
    sc = resolve_source(source)
    p = dict(params or {})
    if p and sc.parameters() == {}:  # a saved file
        raise ValueError(f"dataset {source!r} takes no parameters, got {sorted(p)}")
    ds = sc.builder(rng, p)
    if steps is not None and steps < ds.n_steps:
        ds = ds.truncated(steps)
    return ds

