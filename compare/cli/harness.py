"""``splam compare``, ``splam scale``, ``splam paper`` and ``splam main``: argument parsing,
validation and the results folder; the work is done elsewhere.

The runs are defined by :mod:`compare.experiments.comparison`, executed by
:func:`compare.run.sweep.run_sweep` and reported by :func:`compare.report.report.write_report`.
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
import shutil
import signal
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from compare.cli.options import (
    EXIT_OK,
    EXIT_RUNS_FAILED,
    MAX_SEEDS,
    OUTPUTS,
    STATUS_OK,
    Experiment,
    SweepAborted,
    SweepStopped,
    _command_line,
    _config,
    _jsonable,
    _methods,
    _params,
    _seeds,
    _subparser,
    _sweep_options,
    distinct,
    method_budgets,
    method_configs,
    non_negative_int,
    out_dir,
    positive_float,
    positive_int,
    run_options,
    seeds_int,
    size_int,
    steps_int,
    validate_specs,
)
from compare.core.evaluate import choose_references, time_key
from compare.core.record import SCHEMA_VERSION as RECORD_SCHEMA
from compare.core.record import STATUS_TIMEOUT
from compare.core.specs import DatasetSpec, RunSpec
from compare.data.scenarios import (
    MAX_SIZE,
    MAX_STEPS,
    SCENARIOS,
    resolve_source,
)
from compare.data.simulate import SCALING_FAMILIES
from compare.experiments.comparison import (
    ANCHOR_COUNTS,
    ANCHOR_METHODS,
    MAIN_SCALE,
    PAPER_ESTIMATORS,
    anchor_sets,
    anchor_sweep_section,
    anchor_sweep_specs,
    compare_specs,
    dial_specs,
    main_parts,
    paper_sections,
    paper_specs,
    reference_spec,
    scaling_specs,
)
from compare.report.report import FIGURE_KINDS, write_report
from compare.run.interrupts import Interrupt, last_signal, signal_count, signal_name
from compare.run.sweep import SweepFailed, SweepWriteError, check_scheduler, load_results, run_sweep

__all__ = ["register", "cmd_compare", "cmd_scale", "cmd_paper", "cmd_main", "cmd_anchors",
           "print_summary", "exit_status", "prepare_out", "run_experiment", "run_planned"]

def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``compare``, ``scale``, ``paper`` and ``main`` to the ``splam`` parser."""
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
                   help="scaling family of compare.data.simulate.scaling_family")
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
    return int(RECORD_SCHEMA)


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
        step = f(m, time_key("step_median_us", clock))
        if r.status == STATUS_TIMEOUT:  # the steps it did only, as in the report and CSV
            lm, ate, step = (c if c == "-" else c + " (partial)" for c in (lm, ate, step))
        rows.append([r.spec.display, r.spec.dataset.label(), str(r.spec.seed), r.status, lm,
                     ate, step])
    head = ["method", "dataset", "seed", "status", "lm RMSE (m)", "ATE (m)",
            f"step median, whole run, {'CPU' if clock == 'cpu' else 'wall'} (us)"]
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
        recorded = load_results(out, on_corrupt=lambda path, err: None)
    except Exception:  # noqa: BLE001 - nothing readable: only what was collected
        recorded = {}
    have = {r.spec.run_id for r in results}
    return results + [recorded[s.run_id] for s in specs
                      if s.run_id in recorded and s.run_id not in have]


def _partial_report(out: Path, done: Sequence[Any], config: Mapping[str, Any],
                    title: str) -> str:
    """Write the report of the runs ``done`` (tables only: quick, and the resumed sweep draws
    the figures); says where it is, or why it is not there."""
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
    if isinstance(exc, SweepWriteError | SweepFailed):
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


def run_experiment(specs: list[RunSpec], args: argparse.Namespace, command: str,
                   config: dict, title: str, *, budget: float | None = None,
                   preamble: Callable[[list], Sequence[str]] | None = None,
                   figure_kinds: Sequence[str] | None = None) -> int:
    """Validate, run and report an experiment's sweep the way every command does (exit
    status, ``--out`` rules, ``--resume``, Ctrl-C); ``preamble(results)`` gives the
    experiment's own report sections (Markdown lines, figures written by it)."""
    return _run(specs, args, command, config, title, budget=budget, preamble=preamble,
                figure_kinds=figure_kinds)


def run_planned(exp: Experiment, args: argparse.Namespace) -> int:
    """:func:`run_experiment` of the plan an experiment command returned."""
    return run_experiment(exp.specs, args, exp.command, exp.config, exp.title,
                          budget=exp.budget, preamble=exp.preamble,
                          figure_kinds=exp.figure_kinds)


def cmd_compare(args: argparse.Namespace) -> int:
    """``splam compare``: validate everything, run the sweep, write the report."""
    sc = resolve_source(args.scenario)
    distinct(args.anchors, "--anchors")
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
    distinct(args.sizes, "--sizes")
    distinct(args.dial, "--dial")
    methods = _methods(args.methods)
    mc = method_configs(args.method_config, methods)
    reserved = {"family": "--family", "size": "--sizes", "n_landmarks": "--sizes"}
    if args.steps is not None:
        reserved["n_steps"] = "--steps"
    overrides = _params(args, "scaling", reserved=reserved,
                        fixed={"family": args.family, "size": min(args.sizes)})
    specs = scaling_specs(methods, args.family, args.sizes, _seeds(args), steps=args.steps,
                          overrides=overrides)
    specs = [dataclasses.replace(s, config=tuple(mc.get(s.method, {}).items())) for s in specs]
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
    distinct(args.anchors, "--anchors")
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
    sc = resolve_source(args.scenario)
    if "anchor_ids" not in (sc.parameters() or {}):
        raise ValueError(f"dataset {args.scenario!r} takes no anchor_ids: splam anchors needs "
                         f"a loader with anchor_ids and anchor_positions (victoria)")
    distinct(args.counts, "--counts")
    methods = _methods(args.methods)
    mc = method_configs(args.method_config, methods)
    params = _params(args, args.scenario, reserved={"anchor_ids": "--counts",
                                                    "anchor_positions": "--counts",
                                                    "n_anchors": "--counts"})
    base = DatasetSpec.make(args.scenario, seed=args.seed_base, steps=args.steps,
                                    **params)
    ref_specs = [reference_spec(base)]
    validate_specs(ref_specs + [RunSpec(m, base, config=tuple(mc.get(m, {}).items()))
                                for m in methods])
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
