"""The ``splam`` command line: argument parsing only; the work is in library functions."""

from __future__ import annotations

import argparse
import sys

from compare import cli_data, cli_harness

#: modules that contribute sub-commands through ``register(subparsers)``
COMMAND_MODULES = [cli_data, cli_harness]


def build_parser() -> argparse.ArgumentParser:
    """The full ``splam`` parser with every registered sub-command."""
    parser = argparse.ArgumentParser(
        prog="splam",
        description="Hybrid Bayesian/frequentist SPLAM testbed: simulate data, inspect datasets, "
                    "run head-to-head comparisons and scaling sweeps.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``splam`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError, KeyError) as exc:  # project errors derive from ValueError
        print(f"splam {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
