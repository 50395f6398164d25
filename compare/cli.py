"""The ``splam`` command line: argument parsing only; the work is in library functions."""

from __future__ import annotations

import argparse
import sys

from compare import cli_data, cli_gate, cli_harness, cli_separation, cli_stochastic
from compare.cli_harness import (
    EXIT_EPILOG,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_RUNS_FAILED,
    EXIT_USAGE,
    SweepStopped,
)

__all__ = ["build_parser", "main", "EXIT_OK", "EXIT_RUNS_FAILED", "EXIT_USAGE",
           "EXIT_INTERRUPTED"]

#: modules that contribute sub-commands through ``register(subparsers)``
COMMAND_MODULES = [cli_data, cli_harness, cli_separation, cli_gate, cli_stochastic]


def build_parser() -> argparse.ArgumentParser:
    """The full ``splam`` parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="splam",
        description="Hybrid Bayesian/frequentist SPLAM testbed: simulate data, inspect datasets, "
                    "run head-to-head comparisons and scaling sweeps.",
        epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``splam`` console script; returns the exit status.

    0: every run succeeded; 1: some runs failed, timed out or were skipped; 2: usage
    or validation error (argparse's own errors exit with 2 too); 130: interrupted.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("splam: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    try:
        return int(args.func(args) or 0)
    except SweepStopped as exc:
        print(f"splam {args.command}: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(f"splam {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ValueError, OSError, KeyError) as exc:  # project errors derive from ValueError
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"splam {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
