"""``splam separation``: the separation principle, Monte Carlo over planning policies.

Argument parsing only: the runs are :func:`compare.experiments.separation.separation_specs`, run and
reported through :func:`compare.cli.harness.run_planned` (exit status, ``--out`` /
``--resume`` / ``--force`` rules, Ctrl-C, Dask), with the experiment's own section
(:func:`compare.experiments.separation.separation_section`) at the top of ``report.md``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from compare.cli.options import (
    EXIT_EPILOG,
    Experiment,
    experiment_config,
    non_negative_int,
    run_options,
    seeds_int,
    steps_int,
)
from compare.core.methods import resolve_method
from compare.data.configs import parse_assignments
from compare.data.policies import POLICIES
from compare.data.scenarios import coerce_dataset_params
from compare.experiments.separation import (
    DEFAULT_POLICIES,
    DEFAULT_STEPS,
    FACTORY,
    MIN_SIGHTINGS,
    P_CONVERGED,
    separation_section,
    separation_specs,
)

__all__ = ["register", "cmd_separation", "IDENTITY"]

#: arguments that define the runs (``--resume`` refuses when one differs)
IDENTITY = ("policies", "seeds", "seed_base", "steps", "method", "param")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``separation`` to the ``splam`` parser."""
    p = subparsers.add_parser(
        "separation", epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="separation principle: the mapper's convergence under each planning policy",
        description="Closed-loop Monte Carlo: under each policy (the paper's circle, random "
                    "waypoints, lawnmower coverage, information-driven) the control is "
                    "chosen at every step from the mapper's estimates so far, never from "
                    "the truth; the recorded data are replayed through the same mapper in "
                    "the harness. The report gives the fraction of components converged "
                    f"(P(true cell) > {P_CONVERGED:g} to the end) and the mean P(true cell) "
                    "against time and against the number of sightings, and whether every "
                    f"policy converged (>= 0.9 of the components sighted {MIN_SIGHTINGS}+ "
                    "times).")
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES),
                   choices=tuple(POLICIES), metavar="POLICY",
                   help=f"{' | '.join(POLICIES)} (default: all)")
    p.add_argument("--seeds", type=seeds_int, default=20,
                   help="Monte Carlo runs per policy (default 20)")
    p.add_argument("--seed-base", type=non_negative_int, default=0,
                   help="first seed (default 0)")
    p.add_argument("--steps", type=steps_int, default=DEFAULT_STEPS,
                   help=f"steps per run (default {DEFAULT_STEPS})")
    p.add_argument("--method", default="hybrid",
                   help="the online mapper in the loop (default hybrid)")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="world parameter of compare.run.closedloop.closed_loop_dataset (side, "
                        "n_landmarks, n_anchors, max_range, speed, ...), parsed by its type")
    run_options(p, jobs=2, command="separation", clock=False)  # no per-step tables
    p.set_defaults(func=cmd_separation, _parser=p)


def cmd_separation(args: argparse.Namespace) -> Experiment:
    """``splam separation``: validate everything, run the sweep, write the report."""
    method = args.method
    try:
        cls = resolve_method(method)
    except KeyError as exc:
        raise ValueError(f"--method: {exc.args[0] if exc.args else exc}") from None
    except (ImportError, AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"--method: cannot use {method!r}: {type(exc).__name__}: "
                         f"{exc}") from None
    if not getattr(cls, "online", True):
        raise ValueError(f"--method {method}: an offline smoother has no estimates before "
                         f"finish(), so no policy can plan from it; choose an online mapper")
    raw = parse_assignments(args.param, "--param")
    params = coerce_dataset_params(FACTORY, raw)
    specs = separation_specs(args.policies, list(range(args.seed_base,
                                                       args.seed_base + args.seeds)),
                             method=method, steps=args.steps, params=params)
    if args.out is None:  # fixed now: the report section writes its figures there
        args.out = Path("results") / f"separation-{time.strftime('%Y%m%d-%H%M%S')}"
    out = Path(args.out)
    config = experiment_config(args, "separation", IDENTITY, param=params)
    figures = not args.no_figures
    return Experiment(
        specs, "separation", config,
        f"splam separation: {', '.join(args.policies)} ({args.seeds} seeds, {args.steps} "
        f"steps, {method})",
        preamble=lambda results: separation_section(out, results, figures=figures),
        figure_kinds=("map",))
