"""The ``splam`` command line (``splam = compare.cli.main:main``; also
``python -m compare.cli.main``): the parser of every sub-command and the dispatch.

Argument parsing only; the work is in library functions. A sub-command's function returns
an exit status, or an :class:`compare.cli.options.Experiment` plan that is run here by
:func:`compare.cli.harness.run_planned` (so that the experiment commands need not import
the sweep's session rules).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import subprocess
import sys
from pathlib import Path

from compare.cli import data as cli_data
from compare.cli import gate as cli_gate
from compare.cli import harness as cli_harness
from compare.cli import separation as cli_separation
from compare.cli import stochastic as cli_stochastic
from compare.cli.harness import run_planned
from compare.cli.options import (
    EXIT_EPILOG,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_RUNS_FAILED,
    EXIT_TERMINATED,
    EXIT_USAGE,
    Experiment,
    SweepAborted,
    SweepStopped,
)
from compare.run.interrupts import catch_signals, exit_status_of

__all__ = ["build_parser", "main", "version_string", "EXIT_OK", "EXIT_RUNS_FAILED", "EXIT_USAGE",
           "EXIT_INTERRUPTED", "EXIT_TERMINATED"]

#: modules that contribute sub-commands through ``register(subparsers)``
COMMAND_MODULES = [cli_data, cli_harness, cli_separation, cli_gate, cli_stochastic]


def version_string() -> str:
    """``splam --version``: the installed package's version and, when the code runs from a
    git checkout, its short commit (``+dirty`` with uncommitted changes)."""
    try:
        version = importlib.metadata.version("hybrid-splam")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown (not installed)"
    root = Path(__file__).resolve().parents[2]
    commit = ""
    if (root / ".git").exists():  # a directory in a clone, a file in a worktree
        head: subprocess.CompletedProcess[str] | None
        dirty: subprocess.CompletedProcess[str] | None
        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                  capture_output=True, text=True, timeout=10)
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                    "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            head = dirty = None
        if head is not None and head.returncode == 0 and head.stdout.strip():
            commit = f" (commit {head.stdout.strip()}" + \
                ("+dirty" if dirty is not None and dirty.stdout.strip() else "") + ")"
    return f"splam {version}{commit}"


class _VersionAction(argparse.Action):
    """``--version``: print :func:`version_string` and exit 0 (computed only when asked)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        print(version_string())
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    """The full ``splam`` parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="splam",
        description="Hybrid Bayesian/frequentist SPLAM testbed: simulate data, inspect datasets, "
                    "run head-to-head comparisons and scaling sweeps.",
        epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_VersionAction, nargs=0,
                        help="print the package version (and the git commit of a checkout)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``splam`` console script; returns the exit status.

    0: every run succeeded; 1: some runs failed, timed out or were skipped, or an error
    stopped the sweep after runs had run (the saved runs and the ``--resume`` command are
    printed); 2: usage or validation error, nothing was run (argparse's own errors exit
    with 2 too); 130: interrupted (SIGINT), 143: terminated (SIGTERM), the finished runs
    kept. SIGTERM is handled as Ctrl-C is (:func:`compare.run.interrupts.catch_signals`).
    """
    parser = build_parser()
    with catch_signals():
        try:
            args = parser.parse_args(argv)
        except KeyboardInterrupt as exc:
            print("splam: interrupted", file=sys.stderr)
            return exit_status_of(exc)
        return _dispatch(args)


def _dispatch(args: argparse.Namespace) -> int:
    name = f"splam {args.command}"
    try:
        outcome = args.func(args)
        if isinstance(outcome, Experiment):
            outcome = run_planned(outcome, args)
        return int(outcome or 0)
    except SweepStopped as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return exc.status
    except SweepAborted as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_RUNS_FAILED
    except KeyboardInterrupt as exc:
        print(f"{name}: interrupted", file=sys.stderr)
        return exit_status_of(exc)
    except (ValueError, OSError, KeyError) as exc:  # project errors derive from ValueError
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        if getattr(args, "_runs_ran", False):  # e.g. the second part of a job, after the first
            resume = getattr(args, "_resume_cmd", None)
            print(f"{name}: error: {msg}; the runs finished so far are kept"
                  + (f"; continue with: {resume}" if resume else ""), file=sys.stderr)
            return EXIT_RUNS_FAILED
        print(f"{name}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
