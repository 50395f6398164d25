"""``splam compare``, ``splam scale``, ``splam paper`` and ``splam main``: argument parsing,
validation and the results folder; the work is done elsewhere.

The runs are defined by :mod:`compare.experiments`, executed by
:func:`compare.harness.run_sweep` and reported by :func:`compare.report.write_report`.
Every argument and every run spec is validated (methods resolve, configs coerce,
datasets check) before the first run starts, so a typo costs a second, not a sweep.

Exit status (:data:`EXIT_CODES`): 0 every run succeeded; 1 some runs failed,
timed out or were skipped, or the sweep stopped on an error after runs had run (a
full disk, a report that could not be written); 2 usage or validation error (nothing
ran); 130 interrupted (Ctrl-C) and 143 terminated (SIGTERM): the finished runs are
kept and ``--resume`` continues.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from compare import harness
from compare.configs import coerce_config, parse_assignments, parse_method_configs
from compare.evaluate import time_key
from compare.experiments import (  # noqa: F401 - re-exported for old imports
    ANCHOR_COUNTS,
    ANCHOR_METHODS,
    MAIN_COMPARE,
    MAIN_QUICK,
    MAIN_SCALE,
    PAPER_ESTIMATORS,
    anchor_sets,
    anchor_sweep_specs,
    compare_specs,
    dial_specs,
    main_parts,
    paper_specs,
    reference_spec,
)
from compare.harness import RunSpec, check_scheduler, run_sweep, scaling_specs
from compare.interrupts import Interrupt, last_signal, signal_count, signal_name
from compare.record import CLOCKS
from compare.scenarios import (
    MAX_SIZE,
    MAX_STEPS,
    SCENARIOS,
    check_dataset,
    coerce_dataset_params,
    resolve_source,
)

__all__ = ["register", "compare_specs", "paper_specs", "cmd_compare", "cmd_scale",
           "method_budgets",
           "cmd_paper", "cmd_main", "cmd_anchors", "parse_assignments", "print_summary",
           "exit_status",
           "validate_specs", "method_configs", "prepare_out", "SweepStopped", "SweepAborted",
           "EXIT_OK", "run_options", "experiment_config", "run_experiment", "out_dir",
           "EXIT_RUNS_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "EXIT_TERMINATED",
           "EXIT_CODES", "EXIT_EPILOG", "MAX_SEEDS", "steps_int", "seeds_int", "size_int"]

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
#: ``--steps``: at most :data:`compare.scenarios.MAX_STEPS`
steps_int = _int_type(1, f"an integer from 1 to {MAX_STEPS} (the limit of a run's steps, "
                         f"compare.scenarios.MAX_STEPS)", MAX_STEPS)
#: ``--sizes``: at most :data:`compare.scenarios.MAX_SIZE` landmarks
size_int = _int_type(1, f"an integer from 1 to {MAX_SIZE} (the limit of a scaling size, "
                        f"compare.scenarios.MAX_SIZE)", MAX_SIZE)
#: ``--seeds``: at most :data:`MAX_SEEDS`
seeds_int = _int_type(1, f"an integer from 1 to {MAX_SEEDS} (the limit of seeds, "
                         f"compare.cli_harness.MAX_SEEDS)", MAX_SEEDS)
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
                   help="registry names (see compare.methods) or package.module:Class "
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


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``compare``, ``scale``, ``paper`` and ``main`` to the ``splam`` parser."""
    from compare.simulate import SCALING_FAMILIES

    c = _subparser(
        subparsers, "compare",
        help="run methods head to head on identical data and write a report",
        description="Every chosen method on the same data (one dataset per seed); writes "
                    "report.md, results.json, runs.csv, figures and TUM trajectories.")
    c.add_argument("--scenario", default="paper",
                   help=f"{' | '.join(SCENARIOS)} | FILE.npz | package.module:function "
                        f"(default paper)")
    c.add_argument("--anchors", type=positive_int, nargs="+", default=None, metavar="K",
                   help="one dataset per number of anchors K (paper: 1 = the paper, 3)")
    c.add_argument("--record-every", type=positive_int, default=None,
                   help="checkpoint interval for landmark estimates (default: ~100 "
                        "checkpoints)")
    _sweep_options(c, "compare")
    c.set_defaults(func=cmd_compare, _parser=c)

    s = _subparser(
        subparsers, "scale", help="scaling sweep: per-step time and accuracy against map size",
        description="Every method x size x seed on a scaling family; log-log plots with "
                    "fitted slopes. A method whose projected method time at a size exceeds "
                    "--budget is recorded as skipped there (and at larger sizes).")
    s.add_argument("--family", required=True, choices=tuple(SCALING_FAMILIES),
                   help="scaling family of compare.simulate.scaling_family")
    s.add_argument("--sizes", type=size_int, nargs="+", required=True, metavar="M",
                   help=f"numbers of landmarks (1 to {MAX_SIZE})")
    s.add_argument("--budget", type=positive_float, default=None, metavar="SECONDS",
                   help="per-run budget of the method's CPU time (construction and steps; "
                        "> 0; projected from smaller sizes)")
    s.add_argument("--method-budget", action="append", default=None,
                   metavar="METHOD=SECONDS",
                   help="per-run CPU-time budget of one method in place of --budget "
                        "(repeatable), e.g. hybrid=1800")
    s.add_argument("--dial", type=positive_float, nargs="+", default=None, metavar="S",
                   help="also run hybrid_online with online anchors S sensor ranges apart "
                        "(labelled 'hybrid_online SR'; needs hybrid_online among --methods): "
                        "the dial between Bayesian and frequentist mapping, e.g. 0.5 2 4")
    _sweep_options(s, "scale")
    s.set_defaults(func=cmd_scale, _parser=s)

    pp = _subparser(
        subparsers, "paper",
        help="the paper's section 3: Figs. 1 (no gate) and 2 (gate), K = 1 and 3",
        description="The hybrid mapper on the paper's scenario without and with the "
                    "reliable-sensor gate, for K = 1 (the paper) and K = 3 anchors: map, "
                    "convergence of each landmark, which converged and when, and the "
                    "observability diagnostic.")
    pp.add_argument("--anchors", type=positive_int, nargs="+", default=[1, 3], metavar="K",
                    help="numbers of anchors (default 1 3)")
    pp.add_argument("--estimator", default="E1", choices=PAPER_ESTIMATORS,
                    help="the hybrid's estimator (default E1, as in the paper's section 3)")
    pp.add_argument("--baselines", nargs="*", default=[], metavar="METHOD",
                    help="also run these methods on the same data (e.g. discrete_bayes)")
    pp.add_argument("--seeds", type=seeds_int, default=1,
                    help=f"number of seeds (at most {MAX_SEEDS})")
    pp.add_argument("--seed-base", type=non_negative_int, default=0,
                    help="first seed (default 0)")
    pp.add_argument("--steps", type=steps_int, default=None,
                    help=f"number of steps (1 to {MAX_STEPS}; default: the scenario's 4 laps)")
    pp.add_argument("--record-every", type=positive_int, default=None,
                    help="checkpoint interval (default: ~100 checkpoints)")
    run_options(pp, jobs=2, command="paper", figures=False)
    pp.set_defaults(func=cmd_paper, _parser=pp)

    a = _subparser(
        subparsers, "anchors",
        help="accuracy against the number of a-priori anchors (real data without ground truth)",
        description="Computes the converged reference (batch LM from iSAM2) of the data, "
                    "picks K anchors from its map by farthest-point sampling among "
                    "well-sighted trees, and runs every method with those anchors known a "
                    "priori, for each K; the report tabulates landmark and pose error against "
                    "the reference and step time against K (<out>/reference, <out>/sweep).")
    a.add_argument("--scenario", default="victoria",
                   help="a dataset whose loader takes anchor_ids and anchor_positions "
                        "(default victoria)")
    a.add_argument("--counts", type=positive_int, nargs="+", default=list(ANCHOR_COUNTS),
                   metavar="K", help=f"numbers of anchors (default "
                                     f"{' '.join(map(str, ANCHOR_COUNTS))})")
    a.add_argument("--min-sightings", type=positive_int, default=5,
                   help="anchors are chosen among trees sighted at least this often (default 5)")
    a.add_argument("--methods", nargs="+", default=list(ANCHOR_METHODS), metavar="METHOD",
                   help=f"default {' '.join(ANCHOR_METHODS)}")
    a.add_argument("--method-config", action="append", default=None,
                   metavar="METHOD:KEY=VALUE", help="as for compare")
    a.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="dataset parameter (loader option)")
    a.add_argument("--steps", type=steps_int, default=None,
                   help=f"use only the first steps of the data (1 to {MAX_STEPS})")
    a.add_argument("--seed-base", type=non_negative_int, default=0,
                   help="seed of the data and the mappers (default 0)")
    a.add_argument("--budget", type=positive_float, default=None, metavar="SECONDS",
                   help="per-run budget of the method's CPU time (construction and steps; "
                        "> 0)")
    run_options(a, jobs=1, command="anchors")
    a.set_defaults(func=cmd_anchors, _parser=a)

    m = _subparser(
        subparsers, "main",
        help="the README main job: compare on the paper scenario + a small scaling sweep",
        description="splam compare on the paper scenario (K = 1 and K = 3, 2 seeds, every "
                    f"available method) and a scaling sweep on the {MAIN_SCALE['family']} "
                    f"family (M = {', '.join(map(str, MAIN_SCALE['sizes']))}; whole runs; "
                    f"{MAIN_SCALE['seeds']} seed(s); {', '.join(MAIN_SCALE['methods'])}, or "
                    f"the --methods given; budget {MAIN_SCALE['budget']:g} s per run, "
                    + ", ".join(f"{b:g} s for {m}"
                                for m, b in MAIN_SCALE["method_budgets"].items())
                    + "; a method stopped by its budget is skipped at larger sizes); prints "
                      "where the reports are (<out>/compare and <out>/scale). The scaling "
                      "part's budget stops are planned: only failed runs make the exit "
                      "status 1 there.")
    m.add_argument("--methods", nargs="+", default=None, metavar="METHOD")
    m.add_argument("--quick", action="store_true",
                   help="a much smaller configuration (smoke test)")
    run_options(m, jobs=2, command="main")
    m.set_defaults(func=cmd_main, _parser=m)


# ============================================================================ validation
def _resolve(method: str) -> type:
    try:
        return harness.resolve_method(method)
    except KeyError as exc:
        raise ValueError(f"--methods: {exc.args[0] if exc.args else exc}") from None
    except (ImportError, AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"--methods: cannot use {method!r}: {type(exc).__name__}: "
                         f"{exc}") from None


def _methods(names: Sequence[str] | None) -> list[str]:
    from compare.methods import available_methods

    methods = list(names) if names else available_methods()
    dup = sorted({m for m in methods if methods.count(m) > 1})
    if dup:
        raise ValueError(f"--methods: {', '.join(dup)} given more than once")
    for m in methods:
        _resolve(m)
    return methods


def method_configs(items: Iterable[str] | None, methods: Sequence[str]
                   ) -> dict[str, dict[str, Any]]:
    """Parse and check ``--method-config`` items against the methods of the sweep.

    Returns
    -------
    dict
        ``{method: nested typed overrides}`` (see :func:`compare.configs.coerce_config`).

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
        harness.build_config(cls, dict(cfg))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"config of method {method!r} {dict(cfg)}: {exc}") from None


def validate_specs(specs: Sequence[RunSpec]) -> None:
    """Check every run of a sweep without running any: methods resolve, configs coerce and
    build, datasets check (:func:`compare.scenarios.check_dataset`, no data is built).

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


def _flag(key: str) -> str:
    return "--" + key.replace("_", "-")


def _differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    out = []
    for k in dict.fromkeys([*new, *old]):
        a, b = old.get(k), new.get(k)
        if a != b:
            out.append(f"{_flag(k)}: {json.dumps(a)} in the folder, {json.dumps(b)} now")
    return out


def _schema_version() -> int:
    from compare.report import SCHEMA_VERSION

    return int(SCHEMA_VERSION)


def _clear(out: Path) -> None:
    for name in OUTPUTS:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _check_resume(out: Path, config: Mapping[str, Any]) -> None:
    rj = out / "results.json"
    if not rj.is_file():
        if (out / "runs").is_dir() and any((out / "runs").iterdir()):
            raise ValueError(f"--resume: {out} has runs but no results.json, so the arguments "
                             f"that made them are unknown; use another --out, or --force to "
                             f"start again")
        return
    try:
        data = json.loads(rj.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--resume: cannot read {rj}: {exc}") from None
    current = _schema_version()
    found = data.get("schema_version") if isinstance(data, dict) else None
    if found != current:
        what = "no schema version" if found is None else f"schema version {found}"
        raise ValueError(f"--resume: {rj} has {what}, this splam writes schema version "
                         f"{current}: results of another splam version cannot be resumed; use "
                         f"another --out, or --force to delete them and start again")
    stored = (data.get("config") or {}).get("arguments")
    if not isinstance(stored, dict):
        raise ValueError(f"--resume: {rj} records no sweep arguments; use another --out, or "
                         f"--force to start again")
    if stored.get("command") != config["arguments"].get("command"):
        raise ValueError(f"--resume: {out} holds a 'splam {stored.get('command')}' sweep, not "
                         f"'splam {config['arguments'].get('command')}'")
    diff = _differences(stored, _jsonable(config["arguments"]))
    if diff:
        raise ValueError(f"--resume: the arguments differ from the sweep in {out}: "
                         f"{'; '.join(diff)}. Resume with the same arguments, or use another "
                         f"--out (or --force to start again)")


def prepare_out(out: Path, args: argparse.Namespace, config: Mapping[str, Any]) -> None:
    """Apply the ``--out`` reuse rules (before the first run).

    An absent or empty folder is used as is. A folder that is not empty needs
    ``--resume`` (its ``results.json`` must have the current schema version and the
    same run-defining arguments, :data:`IDENTITY`) or ``--force`` (which deletes the
    earlier outputs, :data:`OUTPUTS`, and nothing else).

    Raises
    ------
    ValueError
        The folder is a file, is not empty without ``--resume``/``--force``, or holds a
        sweep that ``--resume`` cannot continue (saying what differs).
    """
    if getattr(args, "resume", False) and getattr(args, "force", False):
        raise ValueError("--resume and --force exclude each other (continue the sweep in "
                         "--out, or delete it and start again)")
    if getattr(args, "retry_failed", False) and not getattr(args, "resume", False):
        raise ValueError("--retry-failed needs --resume")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if getattr(args, "force", False):
        _clear(out)
        return
    if not getattr(args, "resume", False):
        n = len(list((out / "runs").glob("*.npz"))) if (out / "runs").is_dir() else 0
        what = f"it holds {n} run(s) of an earlier sweep" if n else "it is not empty"
        raise ValueError(f"--out {out}: {what}; pass --resume to continue that sweep, --force "
                         f"to delete its results and start again, or choose another folder")
    _check_resume(out, config)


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


# ============================================================================ running
#: statuses of runs the time budget stopped: a planned outcome where a sweep sets budgets on
#: purpose (the main job's scaling part), a shortfall elsewhere
BUDGET_STATUSES = ("timeout", "skipped")


def _accepted(budget_stops_ok: bool) -> tuple[str, ...]:
    return (STATUS_OK, *BUDGET_STATUSES) if budget_stops_ok else (STATUS_OK,)


def exit_status(results: Iterable[Any], *, budget_stops_ok: bool = False) -> int:
    """0 when every run's status is ``"ok"``, else 1 (failed, timeout, skipped).

    ``budget_stops_ok``: runs stopped by the time budget (``timeout``, ``skipped``) count as
    ok; only failed runs give 1.
    """
    ok = _accepted(budget_stops_ok)
    return EXIT_OK if all(r.status in ok for r in results) else EXIT_RUNS_FAILED


def print_summary(results, out: Path, *, stream=None, budget_stops_ok: bool = False,
                  clock: str = "cpu") -> None:
    """A compact table of the results on stdout (labels never cut), and where the report is.

    Landmark RMSE and ATE are against the ground truth, or against the converged reference
    on data without it (marked ``(ref)``; ``-`` when there is no reference).
    """
    stream = stream or sys.stdout

    def f(m, k):
        v = m.get(k)
        return f"{v:.4g}" if isinstance(v, int | float) and v == v else "-"

    rows = []
    for r in results:
        m = r.metrics
        truth = bool(m.get("has_truth", 1.0))
        lm = f(m, "lm_rmse") if truth else f(m, "ref_lm_rmse") + " (ref)"
        ate = f(m, "ate_rmse") if truth else f(m, "ref_ate_rmse_se2") + " (ref)"
        rows.append([r.spec.display, r.spec.dataset.label(), str(r.spec.seed), r.status, lm,
                     ate, f(m, time_key("step_median_us", clock))])
    head = ["method", "dataset", "seed", "status", "lm RMSE (m)", "ATE (m)",
            f"step median, {'CPU' if clock == 'cpu' else 'wall'} (us)"]
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h)
              for i, h in enumerate(head)]
    right = {2, 4, 5, 6}

    def line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    print(line(head), file=stream)
    for row in rows:
        print(line(row), file=stream)
    n_stop = sum(r.status in BUDGET_STATUSES for r in results) if budget_stops_ok else 0
    if n_stop:
        print(f"{n_stop} run(s) stopped by the time budget, as this sweep plans (they "
              f"leave the exit status as it is): see the report", file=stream)
    n_bad = sum(r.status not in _accepted(budget_stops_ok) for r in results)
    if n_bad:
        what = "failed" if budget_stops_ok else "failed, timed out or were skipped"
        print(f"{n_bad} run(s) {what} (exit status {EXIT_RUNS_FAILED}): see the report",
              file=stream)
    print(f"report: {out / 'report.md'}", file=stream)


def _finished(exc: BaseException | None, specs: Sequence[RunSpec], out: Path) -> list:
    """The runs of ``specs`` that finished: those the sweep collected before it stopped and
    those saved under ``<out>/runs`` (a worker saves its run before the parent collects it:
    under load a signal can fall in between, and a saved run is kept all the same)."""
    results = list(getattr(exc, "results", None) or [])
    try:  # what the workers wrote (a plain KeyboardInterrupt: all there is)
        recorded = harness.load_results(out, on_corrupt=lambda path, err: None)
    except Exception:  # noqa: BLE001 - nothing readable: only what was collected
        recorded = {}
    have = {r.spec.run_id for r in results}
    return results + [recorded[s.run_id] for s in specs
                      if s.run_id in recorded and s.run_id not in have]


def _partial_report(out: Path, done: Sequence[Any], config: Mapping[str, Any],
                    title: str) -> str:
    """Write the report of the runs ``done`` (tables only: quick, and the resumed sweep draws
    the figures); says where it is, or why it is not there."""
    from compare.report import write_report

    if not done:
        return "no report"
    try:
        write_report(out, done, config, title=title, figures=False)
    except KeyboardInterrupt:
        return "report not written"
    except Exception as exc:  # noqa: BLE001 - the disk that stopped the sweep, say
        return f"report not written ({type(exc).__name__}: {exc})"
    return f"report of those: {out / 'report.md'}"


def _stopped(exc: BaseException | None, specs: Sequence[RunSpec], out: Path,
             config: Mapping[str, Any], title: str, resume_cmd: str, *,
             done: Sequence[Any] | None = None) -> SweepStopped:
    signum = int(getattr(exc, "signum", signal.SIGINT))
    what = "interrupted" if signum == signal.SIGINT else f"terminated ({signal_name(signum)})"
    done = _finished(exc, specs, out) if done is None else list(done)
    where = _partial_report(out, done, config, f"{title} ({what})")
    return SweepStopped(f"{what}: {len(done)} of {len(specs)} run(s) finished and kept in "
                        f"{out}; {where}; continue with: {resume_cmd}", 128 + signum)


def _aborted(exc: BaseException, specs: Sequence[RunSpec], out: Path,
             config: Mapping[str, Any], title: str, resume_cmd: str) -> SweepAborted:
    """The one line for an error after runs had run: what failed, what is kept, how to go
    on (the sweep's own errors already name the saved runs)."""
    done = _finished(exc, specs, out)
    if isinstance(exc, harness.SweepWriteError | harness.SweepFailed):
        error = str(exc.strerror or exc) if isinstance(exc, OSError) else str(exc)
    else:
        error = (f"{type(exc).__name__}: {exc}; {len(done)} of {len(specs)} run(s) of this "
                 f"sweep saved in {out / 'runs'}")
    where = _partial_report(out, done, config, f"{title} (stopped by an error)")
    return SweepAborted(f"{error}; {where}; after fixing the cause, continue with: "
                        f"{resume_cmd}")


def _check_scheduler(args: argparse.Namespace) -> None:
    """A ``--scheduler`` that cannot be reached is an error before anything is written."""
    if getattr(args, "scheduler", None):
        check_scheduler(args.scheduler)


def _sweep(specs: Sequence[RunSpec], out: Path, args: argparse.Namespace,
           config: Mapping[str, Any], title: str, resume_cmd: str, *, paper: bool = False,
           budget: float | None = None, method_budgets: Mapping[str, float] | None = None,
           preamble: Callable[[list], Sequence[str]] | None = None,
           figure_kinds: Sequence[str] | None = None, reference: Any = None,
           budget_stops_ok: bool = False) -> list:
    """Run one sweep and write its report; every way it can stop becomes one line to print.

    Raises
    ------
    SweepStopped
        SIGINT or SIGTERM (while runs ran or while the report was written): the finished
        runs are kept, a report of them is written, the ``--resume`` command is named.
    SweepAborted
        An error once runs had run (in this sweep or an earlier one of the command): a
        result or the report could not be written, and so on.
    """
    from compare.report import FIGURE_KINDS, paper_sections, write_report

    args._resume_cmd = resume_cmd
    try:
        results = run_sweep(specs, out, jobs=args.jobs, scheduler=args.scheduler,
                            resume=args.resume, retry_failed=getattr(args, "retry_failed", False),
                            quiet=args.quiet, budget=budget, method_budgets=method_budgets,
                            sweep_config=config)
    except KeyboardInterrupt as exc:  # SweepInterrupted, or one before the sweep began
        raise _stopped(exc, specs, out, config, title, resume_cmd) from None
    except Exception as exc:
        if getattr(exc, "started", False) or getattr(args, "_runs_ran", False):
            args._runs_ran = True
            raise _aborted(exc, specs, out, config, title, resume_cmd) from exc
        raise  # nothing ran: a usage-level error (exit status 2)
    args._runs_ran = True
    if paper:
        preamble = lambda rs: paper_sections(out, rs)  # noqa: E731
        # the paper's figures already show the map and the convergence curves
        figure_kinds = ("error_vs_time", "step_times")
    signals = signal_count()
    try:
        write_report(out, results, config, title=title,
                     figures=not getattr(args, "no_figures", False),
                     preamble=None if preamble is None else (lambda: preamble(results)),
                     figure_kinds=FIGURE_KINDS if figure_kinds is None else figure_kinds,
                     reference=reference)
    except KeyboardInterrupt as exc:
        raise _stopped(exc, specs, out, config, title, resume_cmd, done=results) from None
    except Exception as exc:
        if signal_count() != signals:  # a library turned the interrupt into its own error
            raise _stopped(Interrupt(last_signal() or signal.SIGINT), specs, out, config,
                           title, resume_cmd, done=results) from None
        raise SweepAborted(f"all {len(results)} run(s) finished and are saved in "
                           f"{out / 'runs'}, but the report could not be written "
                           f"({type(exc).__name__}: {exc}; no partial file is left); write it "
                           f"with: {resume_cmd}") from exc
    print_summary(results, out, budget_stops_ok=budget_stops_ok,
                  clock=getattr(args, "clock", "cpu"))
    return results


def _run(specs: list[RunSpec], args: argparse.Namespace, command: str, config: dict,
         title: str, **kw: Any) -> int:
    if not specs:
        raise ValueError("the arguments define no runs")
    validate_specs(specs)
    _check_scheduler(args)
    out = out_dir(args, command)
    prepare_out(out, args, config)
    results = _sweep(specs, out, args, config, title, _command_line(args, out=out, resume=True),
                     **kw)
    return exit_status(results)


def experiment_config(args: argparse.Namespace, command: str, identity: Sequence[str],
                      **resolved: Any) -> dict[str, Any]:
    """What ``results.json`` records for an experiment command: ``identity`` names the
    arguments that define its runs (``--resume`` refuses when one of them differs)."""
    IDENTITY.setdefault(command, tuple(identity))
    return _config(args, command, **resolved)


def run_experiment(specs: list[RunSpec], args: argparse.Namespace, command: str,
                   config: dict, title: str, *, budget: float | None = None,
                   preamble: Callable[[list], Sequence[str]] | None = None,
                   figure_kinds: Sequence[str] | None = None) -> int:
    """Validate, run and report an experiment's sweep the way every command does (exit
    status, ``--out`` rules, ``--resume``, Ctrl-C); ``preamble(results)`` gives the
    experiment's own report sections (Markdown lines, figures written by it)."""
    return _run(specs, args, command, config, title, budget=budget, preamble=preamble,
                figure_kinds=figure_kinds)


def cmd_compare(args: argparse.Namespace) -> int:
    """``splam compare``: validate everything, run the sweep, write the report."""
    sc = resolve_source(args.scenario)
    methods = _methods(args.methods)
    mc = method_configs(args.method_config, methods)
    reserved = {}
    if args.steps is not None and sc.steps_param:
        reserved[sc.steps_param] = "--steps"
    if args.anchors and sc.anchors_param:
        reserved[sc.anchors_param] = "--anchors"
    params = _params(args, args.scenario, reserved=reserved)
    specs = compare_specs(args.scenario, methods, _seeds(args), steps=args.steps,
                          anchors=args.anchors, params=params, method_config=mc,
                          record_every=args.record_every)
    config = _config(args, "compare", methods=methods, method_config=mc, param=params)
    return _run(specs, args, "compare", config, f"splam compare: {args.scenario}")


def cmd_scale(args: argparse.Namespace) -> int:
    """``splam scale``: validate everything, run the sweep, write the report."""
    methods = _methods(args.methods)
    mc = method_configs(args.method_config, methods)
    reserved = {"family": "--family", "size": "--sizes", "n_landmarks": "--sizes"}
    if args.steps is not None:
        reserved["n_steps"] = "--steps"
    overrides = _params(args, "scaling", reserved=reserved,
                        fixed={"family": args.family, "size": min(args.sizes)})
    specs = scaling_specs(methods, args.family, args.sizes, _seeds(args), steps=args.steps,
                          overrides=overrides)
    specs = [dataclasses.replace(s, config=mc.get(s.method, {})) for s in specs]
    if args.dial:
        if "hybrid_online" not in methods:
            raise ValueError("--dial varies hybrid_online's online-anchor spacing: add "
                             "hybrid_online to --methods")
        specs += dial_specs(specs, args.dial)
    budgets = method_budgets(args.method_budget, methods)
    config = _config(args, "scale", methods=methods, method_config=mc, param=overrides,
                     method_budget=budgets or None)
    return _run(specs, args, "scale", config, f"splam scale: family {args.family}",
                budget=args.budget, method_budgets=budgets)


def cmd_paper(args: argparse.Namespace) -> int:
    """``splam paper``: validate everything, run the sweep, write the report."""
    baselines = _methods(args.baselines) if args.baselines else []
    specs = paper_specs(_seeds(args), anchors=args.anchors, steps=args.steps,
                        estimator=args.estimator, baselines=baselines,
                        record_every=args.record_every)
    config = _config(args, "paper", baselines=baselines)
    return _run(specs, args, "paper", config, "splam paper: the paper's section 3", paper=True)


def cmd_main(args: argparse.Namespace) -> int:
    """``splam main``: the paper-scenario comparison and a small scaling sweep
    (``<out>/compare`` and ``<out>/scale``)."""
    base = out_dir(args, "main")
    methods = _methods(args.methods)
    # without --methods the scaling part runs the methods of MAIN_SCALE that are available
    scale_methods = None if args.methods else [m for m in MAIN_SCALE["methods"]
                                               if m in methods]
    parts = main_parts(methods, quick=args.quick, scale_methods=scale_methods)
    config = _config(args, "main", methods=methods)
    for part in parts:
        validate_specs(part.specs)
    if base.exists() and not base.is_dir():
        raise ValueError(f"--out {base} exists and is not a folder")
    if base.is_dir() and not args.resume and not args.force and any(base.iterdir()):
        raise ValueError(f"--out {base} is not empty; pass --resume to continue the main job "
                         f"recorded there, --force to delete its results and start again, or "
                         f"choose another folder")
    _check_scheduler(args)
    cfgs = {p.name: {**config, **p.settings} for p in parts}
    for part in parts:
        prepare_out(base / part.name, args, cfgs[part.name])
    resume_cmd = _command_line(args, out=base, resume=True)
    status = EXIT_OK
    for part in parts:
        # a part given budgets on purpose (the scaling part) plans for the runs they stop
        planned = part.budget is not None or bool(part.method_budgets)
        results = _sweep(part.specs, base / part.name, args, cfgs[part.name], part.title,
                         resume_cmd, budget=part.budget,
                         method_budgets=part.method_budgets, budget_stops_ok=planned)
        status = max(status, exit_status(results, budget_stops_ok=planned))
    print("main job done: " + ", ".join(str(base / p.name / "report.md") for p in parts))
    return status


def cmd_anchors(args: argparse.Namespace) -> int:
    """``splam anchors``: the reference, then every method for each number of anchors."""
    from compare.evaluate import choose_references
    from compare.report import anchor_sweep_section

    sc = resolve_source(args.scenario)
    if "anchor_ids" not in (sc.parameters() or {}):
        raise ValueError(f"dataset {args.scenario!r} takes no anchor_ids: splam anchors needs "
                         f"a loader with anchor_ids and anchor_positions (victoria)")
    methods = _methods(args.methods)
    mc = method_configs(args.method_config, methods)
    params = _params(args, args.scenario, reserved={"anchor_ids": "--counts",
                                                    "anchor_positions": "--counts",
                                                    "n_anchors": "--counts"})
    base = harness.DatasetSpec.make(args.scenario, seed=args.seed_base, steps=args.steps,
                                    **params)
    ref_specs = [reference_spec(base)]
    validate_specs(ref_specs + [RunSpec(m, base, config=mc.get(m, {})) for m in methods])
    _check_scheduler(args)
    out = out_dir(args, "anchors")
    config = _config(args, "anchors", methods=methods, method_config=mc, param=params)
    for part in ("reference", "sweep"):
        prepare_out(out / part, args, config)
    resume_cmd = _command_line(args, out=out, resume=True)
    title = f"splam anchors: {args.scenario}"
    ref = _sweep(ref_specs, out / "reference", args, config, f"{title} (reference)",
                 resume_cmd, budget=args.budget)[0]
    chosen = choose_references([ref])
    usable = next(iter(chosen.values()), None)
    if usable is None or usable.record is None:
        why = usable.reason if usable is not None else f"the reference run {ref.status}"
        print(f"splam anchors: {why}; no anchor sweep without a converged reference",
              file=sys.stderr)
        return EXIT_RUNS_FAILED
    sets = anchor_sets(base, ref, args.counts, min_sightings=args.min_sightings)
    specs = anchor_sweep_specs(sets, methods, method_config=mc)
    validate_specs(specs)
    results = _sweep(specs, out / "sweep", args, config, title, resume_cmd,
                     budget=args.budget, reference=ref, figure_kinds=("step_times",),
                     preamble=lambda rs: anchor_sweep_section(out / "sweep", rs, sets, ref,
                                                              figures=not args.no_figures))
    return exit_status([ref, *results])
