"""What every ``splam`` command shares below the sweep: argument types and options, exit
statuses, the run-defining arguments (:data:`IDENTITY`), method and parameter resolution,
the recorded configuration and the results folder's name, and :class:`Experiment`, the
plan an experiment command returns for :func:`compare.cli.harness.run_planned` to run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import shlex
import signal
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from compare.core.methods import available_methods, build_config, resolve_method
from compare.core.record import CLOCKS
from compare.core.specs import RunSpec
from compare.data.configs import coerce_config, parse_assignments, parse_method_configs
from compare.data.scenarios import (
    MAX_SIZE,
    MAX_STEPS,
    check_dataset,
    coerce_dataset_params,
)

__all__ = ["Experiment", "EXIT_OK", "EXIT_RUNS_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED",
           "EXIT_TERMINATED", "EXIT_CODES", "EXIT_EPILOG", "MAX_SEEDS", "IDENTITY", "OUTPUTS",
           "SweepStopped", "SweepAborted", "run_options", "experiment_config", "out_dir",
           "method_configs", "method_budgets", "validate_specs", "distinct", "positive_int",
           "non_negative_int", "steps_int", "seeds_int", "size_int", "positive_float"]


EXIT_OK = 0
EXIT_RUNS_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM

#: exit status -> meaning (shown in ``--help``)
EXIT_CODES = {
    EXIT_OK: "every run succeeded",
    EXIT_RUNS_FAILED: "some runs failed, timed out or were skipped (see the report), or the "
                      "sweep stopped on an error after runs had run (e.g. a full disk): the "
                      "saved runs are named, --resume continues",
    EXIT_USAGE: "usage or validation error (nothing was run)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C): finished runs kept, --resume continues",
    EXIT_TERMINATED: "terminated (SIGTERM): finished runs kept, --resume continues",
}
EXIT_EPILOG = "exit status:\n" + "\n".join(f"  {k:<4} {v}" for k, v in EXIT_CODES.items())

#: status of a successful run (every other status makes the exit status 1)
STATUS_OK = "ok"

#: what a sweep writes into its folder (``--force`` deletes these, and only these)
OUTPUTS = ("runs", ".progress", "figures", "trajectories", "report.md", "results.json",
           "runs.csv")

#: arguments that define a sweep's runs: ``--resume`` refuses when one of them differs
#: (the others, e.g. ``--jobs``, ``--budget``, ``--quiet``, may change between attempts)
IDENTITY = {
    "compare": ("scenario", "anchors", "methods", "method_config", "param", "seeds",
                "seed_base", "steps", "record_every"),
    "scale": ("family", "sizes", "methods", "method_config", "param", "seeds", "seed_base",
              "steps", "dial"),
    "paper": ("anchors", "estimator", "baselines", "seeds", "seed_base", "steps",
              "record_every"),
    "main": ("methods", "quick"),
    "anchors": ("scenario", "counts", "methods", "method_config", "param", "steps",
                "min_sightings", "seed_base"),
}


#: the most seeds (Monte Carlo runs per setting) a sweep command takes
MAX_SEEDS = 10_000


class SweepStopped(Exception):
    """The sweep was interrupted; the message is the one line to print.

    Attributes
    ----------
    status : int
        ``128 + signal number``: 130 (SIGINT, Ctrl-C) or 143 (SIGTERM).
    """

    def __init__(self, message: str, status: int = EXIT_INTERRUPTED) -> None:
        super().__init__(message)
        self.status = int(status)


class SweepAborted(Exception):
    """The sweep stopped on an error after runs had run; the message is the one line to
    print, naming the saved runs and the ``--resume`` command (exit status 1)."""


# ============================================================================ argument types
def _int_type(lo: int, what: str, hi: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    parse.__name__ = what
    return parse


def _float_type(lo: float, strict: bool, what: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or value < lo or (strict and value == lo):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
        return value

    parse.__name__ = what
    return parse


def _address(text: str) -> str:
    if not re.match(r"^[a-z][a-z0-9+]*://\S+$", text):
        raise argparse.ArgumentTypeError(f"expected a scheduler address like "
                                         f"tcp://HOST:8786, got {text!r}")
    return text


positive_int = _int_type(1, "an integer >= 1")
non_negative_int = _int_type(0, "an integer >= 0")
#: ``--steps``: at most :data:`compare.data.scenarios.MAX_STEPS`
steps_int = _int_type(1, f"an integer from 1 to {MAX_STEPS} (the limit of a run's steps, "
                         f"compare.data.scenarios.MAX_STEPS)", MAX_STEPS)
#: ``--sizes``: at most :data:`compare.data.scenarios.MAX_SIZE` landmarks
size_int = _int_type(1, f"an integer from 1 to {MAX_SIZE} (the limit of a scaling size, "
                        f"compare.data.scenarios.MAX_SIZE)", MAX_SIZE)
#: ``--seeds``: at most :data:`MAX_SEEDS`
seeds_int = _int_type(1, f"an integer from 1 to {MAX_SEEDS} (the limit of seeds, "
                         f"compare.cli.options.MAX_SEEDS)", MAX_SEEDS)
positive_float = _float_type(0.0, True, "a finite number > 0")


# ============================================================================ parser
def run_options(p: argparse.ArgumentParser, *, jobs: int, command: str,
                figures: bool = True, clock: bool = True) -> None:
    """Add the options every sweep command shares (``--jobs``, ``--scheduler``, ``--out``,
    ``--resume``, ``--retry-failed``, ``--force``, ``--quiet``, ``--no-figures``, and
    with ``clock`` the reports' ``--clock``)."""
    p.add_argument("--jobs", type=non_negative_int, default=jobs,
                   help=f"local worker processes (default {jobs}; 0 runs in this process)")
    p.add_argument("--scheduler", type=_address, default=None, metavar="ADDR",
                   help="Dask scheduler address tcp://HOST:PORT (runs the sweep there)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"results folder (default results/{command}-<time>); a folder that is "
                        f"not empty needs --resume or --force")
    p.add_argument("--resume", action="store_true",
                   help="continue the sweep recorded in --out: keep its finished runs (ok, "
                        "failed, or timed out under a budget not smaller than now) and run "
                        "the rest; unreadable run files are moved to runs/corrupt/ and run "
                        "again; refused if the arguments that define the runs differ")
    p.add_argument("--retry-failed", action="store_true",
                   help="with --resume, run the recorded failures and timeouts again")
    p.add_argument("--force", action="store_true",
                   help="delete earlier results in --out (runs/, figures/, trajectories/, "
                        "report.md, results.json, runs.csv) and start again")
    p.add_argument("--quiet", action="store_true",
                   help="no progress (a bar on a terminal, else one line per finished run)")
    if clock:
        p.add_argument("--clock", choices=CLOCKS, default="cpu",
                       help="clock of the per-step times in the tables, slopes, ratios and "
                            "figures: the method's CPU time (default; other processes on the "
                            "machine hardly change it) or wall time; both are recorded")
    if figures:
        p.add_argument("--no-figures", action="store_true", help="skip the figures")


def _sweep_options(p: argparse.ArgumentParser, command: str) -> None:
    p.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                   help="registry names (see compare.core.methods) or package.module:Class "
                        "(default: every method whose module imports)")
    p.add_argument("--method-config", action="append", default=None,
                   metavar="METHOD:KEY=VALUE",
                   help="override a config field of METHOD (repeatable); dotted keys reach "
                        "nested settings, e.g. hybrid:estimator.gate=false, "
                        "hybrid:discretisation.map_refine=2; values are parsed by the "
                        "field's type (booleans true/false, JSON for lists)")
    p.add_argument("--seeds", type=seeds_int, default=1,
                   help=f"number of seeds (Monte Carlo runs, default 1, at most {MAX_SEEDS})")
    p.add_argument("--seed-base", type=non_negative_int, default=0,
                   help="first seed (default 0)")
    p.add_argument("--steps", type=steps_int, default=None,
                   help=f"number of steps per run (1 to {MAX_STEPS})")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="dataset parameter (simulator config field or loader option), "
                        "parsed by its type")
    run_options(p, jobs=1, command=command)


def _subparser(subparsers: argparse._SubParsersAction, name: str, **kw: Any
               ) -> argparse.ArgumentParser:
    return subparsers.add_parser(name, epilog=EXIT_EPILOG,
                                 formatter_class=argparse.RawDescriptionHelpFormatter, **kw)


def _resolve(method: str) -> type:
    try:
        return resolve_method(method)
    except KeyError as exc:
        raise ValueError(f"--methods: {exc.args[0] if exc.args else exc}") from None
    except (ImportError, AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"--methods: cannot use {method!r}: {type(exc).__name__}: "
                         f"{exc}") from None


def _methods(names: Sequence[str] | None) -> list[str]:
    methods = list(names) if names else available_methods()
    dup = sorted({m for m in methods if methods.count(m) > 1})
    if dup:
        raise ValueError(f"--methods: {', '.join(dup)} given more than once")
    for m in methods:
        _resolve(m)
    return methods


def distinct(values: Sequence[Any] | None, option: str) -> None:
    """Refuse a value given twice to a list option (``--sizes 100 100``), naming it.

    Raises
    ------
    ValueError
        ``"--sizes: 100 given more than once"``.
    """
    seen: list[Any] = []
    repeated: list[Any] = []
    for v in values or ():
        if v in seen and v not in repeated:
            repeated.append(v)
        seen.append(v)
    if repeated:
        shown = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in repeated)
        raise ValueError(f"{option}: {shown} given more than once (each value is one set of "
                         f"runs)")


def method_configs(items: Iterable[str] | None, methods: Sequence[str]
                   ) -> dict[str, dict[str, Any]]:
    """Parse and check ``--method-config`` items against the methods of the sweep.

    Returns
    -------
    dict
        ``{method: nested typed overrides}`` (see :func:`compare.data.configs.coerce_config`).

    Raises
    ------
    ValueError
        A malformed item, a method that is not in ``methods``, an unknown key (listing
        the method's valid dotted keys), a value of the wrong type, or a config the
        method's dataclass rejects.
    """
    out: dict[str, dict[str, Any]] = {}
    for method, raw in parse_method_configs(items).items():
        if method not in methods:
            raise ValueError(f"--method-config names method {method!r}, which is not among "
                             f"the methods of this sweep ({', '.join(methods)})")
        cls = _resolve(method)
        cfg = coerce_config(cls, raw, owner=f"--method-config {method}")
        _build(cls, method, cfg)
        out[method] = cfg
    return out


def _build(cls: type, method: str, cfg: Mapping[str, Any]) -> None:
    try:
        build_config(cls, dict(cfg))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"config of method {method!r} {dict(cfg)}: {exc}") from None


def validate_specs(specs: Sequence[RunSpec]) -> None:
    """Check every run of a sweep without running any: methods resolve, configs coerce and
    build, datasets check (:func:`compare.data.scenarios.check_dataset`, no data is built).

    Raises
    ------
    ValueError
        The first problem found, naming the method or dataset.
    """
    classes = {m: _resolve(m) for m in dict.fromkeys(s.method for s in specs)}
    seen: set[str] = set()
    for s in specs:
        key = json.dumps([s.method, s.config], sort_keys=True, default=str)
        if key not in seen:
            seen.add(key)
            cfg = coerce_config(classes[s.method], dict(s.config),
                                owner=f"config of method {s.method!r}")
            _build(classes[s.method], s.method, cfg)
    for d in dict.fromkeys(s.dataset for s in specs):
        check_dataset(d.source, d.param_dict, d.steps)


def method_budgets(items: Iterable[str] | None, methods: Sequence[str]) -> dict[str, float]:
    """Parse ``--method-budget METHOD=SECONDS`` items (methods of the sweep, seconds > 0).

    Raises
    ------
    ValueError
        A malformed item, a method not in the sweep, a repeated method or a bad number.
    """
    out: dict[str, float] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--method-budget expects METHOD=SECONDS, got {item!r}")
        if name not in methods:
            raise ValueError(f"--method-budget {item!r}: {name!r} is not among the methods of "
                             f"the sweep ({', '.join(methods)})")
        if name in out:
            raise ValueError(f"--method-budget: {name!r} given more than once")
        try:
            out[name] = positive_float(value)
        except argparse.ArgumentTypeError as exc:
            raise ValueError(f"--method-budget {item!r}: {exc}") from None
    return out


def _params(args: argparse.Namespace, source: str, *, reserved: Mapping[str, str],
            fixed: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``--param`` items typed by the schema of dataset ``source``; ``reserved`` keys are
    set by other options (an error names the option to use); ``fixed`` are set here (and
    checked with the rest) but not returned."""
    raw = parse_assignments(args.param, "--param")
    for key, option in reserved.items():
        if key in raw:
            raise ValueError(f"--param {key}=... conflicts with {option}; use {option}")
    typed = coerce_dataset_params(source, {**(fixed or {}), **raw})
    return {k: v for k, v in typed.items() if k not in (fixed or {})}


def _seeds(args: argparse.Namespace) -> list[int]:
    return list(range(args.seed_base, args.seed_base + args.seeds))


# ============================================================================ results folder
def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=str))


def _command_line(args: argparse.Namespace, *, out: Path | None = None,
                  resume: bool = False) -> str:
    """The ``splam`` command line of ``args`` (optionally with ``--out`` and ``--resume``)."""
    parser: argparse.ArgumentParser | None = getattr(args, "_parser", None)
    argv = ["splam", args.command]
    for action in (parser._actions if parser is not None else []):
        if not action.option_strings or action.dest in ("help", "out", "resume", "force"):
            continue
        value = getattr(args, action.dest, action.default)
        if value == action.default or value is None:
            continue
        flag = max(action.option_strings, key=len)
        if isinstance(action, argparse._StoreTrueAction):
            argv.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for v in value:
                argv += [flag, str(v)]
        elif isinstance(value, list | tuple):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    if out is not None:
        argv += ["--out", str(out)]
    elif getattr(args, "out", None) is not None:
        argv += ["--out", str(args.out)]
    if resume or getattr(args, "resume", False):
        argv.append("--resume")
    return shlex.join(argv)


def _config(args: argparse.Namespace, command: str, **resolved: Any) -> dict[str, Any]:
    """What ``results.json`` records: the command line, the run-defining ``arguments``
    (:data:`IDENTITY`, with methods, configs and parameters resolved) and the other options."""
    values = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k != "func" and not k.startswith("_")}
    values.update(resolved)
    ident = {"command": command, **{k: values.get(k) for k in IDENTITY[command]}}
    return {**values, "command": _command_line(args), "arguments": _jsonable(ident)}


def out_dir(args: argparse.Namespace, command: str) -> Path:
    """``--out``, or the default ``results/<command>-<time>``."""
    if args.out is not None:
        return Path(args.out)
    return Path("results") / f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"


def experiment_config(args: argparse.Namespace, command: str, identity: Sequence[str],
                      **resolved: Any) -> dict[str, Any]:
    """What ``results.json`` records for an experiment command: ``identity`` names the
    arguments that define its runs (``--resume`` refuses when one of them differs)."""
    IDENTITY.setdefault(command, tuple(identity))
    return _config(args, command, **resolved)




@dataclasses.dataclass
class Experiment:
    """An experiment command's plan: the runs, the recorded configuration and the report's
    title and own sections; :func:`compare.cli.harness.run_planned` validates, runs and
    reports it the way every command does (exit status, ``--out``, ``--resume``, Ctrl-C)."""

    specs: list[RunSpec]
    command: str
    config: dict[str, Any]
    title: str
    budget: float | None = None
    preamble: Callable[[list], Sequence[str]] | None = None
    figure_kinds: Sequence[str] | None = None
