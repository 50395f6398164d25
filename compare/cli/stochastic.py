"""``splam stochastic``: a stationary random environment, Monte Carlo over seeds.

Argument parsing only: the runs are :func:`compare.experiments.stochastic.stochastic_specs`, run and
reported through :func:`compare.cli.harness.run_planned` (exit status, ``--out`` /
``--resume`` / ``--force`` rules, Ctrl-C, Dask), with the experiment's own section
(:func:`compare.experiments.stochastic.stochastic_section`) at the top of ``report.md``.
"""

from __future__ import annotations

import argparse
from typing import Any

from compare.cli.options import (
    EXIT_EPILOG,
    Experiment,
    experiment_config,
    non_negative_int,
    out_dir,  # the default-folder rule of every command
    run_options,
    seeds_int,
    steps_int,
)
from compare.data.configs import coerce_config, parse_assignments, split_method_config
from compare.data.scenarios import coerce_dataset_params
from compare.experiments import stochastic as S

__all__ = ["register", "cmd_stochastic", "method_configs", "IDENTITY", "RUN_SECONDS"]

#: arguments that define the runs (``--resume`` refuses when one of them differs)
IDENTITY = ("methods", "seeds", "seed_base", "steps", "param", "method_config")
#: wall time of one default run (1500 steps) on one free core, seconds; the basis of
#: ``--help``'s estimate (the anchor EKF's iterated update is most of it). Measured: the
#: default 40 runs took 9 min with --jobs 2 on 2 cores shared with other work (load 9,
#: 15-20 ms per step), and 5-7 ms per step in one process at load 6
RUN_SECONDS = 10.0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``stochastic`` to the ``splam`` parser."""
    n = len(S.METHODS) * S.DEFAULT_SEEDS
    minutes = n * RUN_SECONDS * S.DEFAULT_STEPS / 1500 / 2 / 60
    p = subparsers.add_parser(
        "stochastic", epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="stationary random environment: E1/E2 recover p*, static-world grids saturate",
        description="Monte Carlo over seeds: a 20 m x 20 m grid of 1 m cells (M = 400), each "
                    "occupied independently at every step with its own fixed probability p* "
                    "(uniform in [0, 1]); a noisy occupancy sensor (radius 3 m, P(correct) "
                    "falling from 0.95 to 0.65 with range) on a robot driving a lawnmower "
                    "path, localised by the hybrid's anchor EKF (9 known anchors), whose pose "
                    "belief blurs the observation model (eq. 8). Methods: E1 and E2 (the "
                    "hybrid's component estimator), the static-world log-odds occupancy grid "
                    "and the Bayes posterior over a discretised p*. The report gives the mean "
                    "absolute error of the p* map against time, the maps side by side, a "
                    "table, and how many mid-range cells the static-world grid pins to 0 or "
                    f"1. Default: {n} runs ({len(S.METHODS)} methods x {S.DEFAULT_SEEDS} "
                    f"seeds) of {S.DEFAULT_STEPS} steps, about {minutes:.0f} minutes with "
                    f"--jobs 2 on 2 free cores (about {RUN_SECONDS:g} s per run), longer on "
                    f"a machine busy with other work.")
    p.add_argument("--methods", nargs="+", default=list(S.METHODS), choices=S.METHODS,
                   metavar="METHOD", help=f"{' | '.join(S.METHODS)} (default: all)")
    p.add_argument("--seeds", type=seeds_int, default=S.DEFAULT_SEEDS,
                   help=f"Monte Carlo runs per method (default {S.DEFAULT_SEEDS})")
    p.add_argument("--seed-base", type=non_negative_int, default=0,
                   help="first seed (default 0)")
    p.add_argument("--steps", type=steps_int, default=S.DEFAULT_STEPS,
                   help=f"steps per run (default {S.DEFAULT_STEPS})")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="world parameter of compare.experiments.stochastic.stochastic_dataset "
                        "(side, cell_size, trajectory, sense_radius, p_near, p_far, sigma_range, "
                        "p_star, ...), parsed by its type")
    p.add_argument("--method-config", action="append", default=None,
                   metavar="METHOD:KEY=VALUE",
                   help="field of compare.experiments.stochastic.OccupancyMapperConfig (gate, "
                        "gate_epsilon, n_bins, l_max, pose_cell, history_every) for METHOD "
                        f"({', '.join(S.METHODS)}), as in the other commands, e.g. "
                        "E2:gate=false (repeatable); a bare KEY=VALUE sets it for every "
                        "method")
    run_options(p, jobs=2, command="stochastic", clock=False)  # no per-step tables
    p.set_defaults(func=cmd_stochastic, _parser=p)


def cmd_stochastic(args: argparse.Namespace) -> Experiment:
    """``splam stochastic``: validate, run the sweep, write the report."""
    params = coerce_dataset_params(S.FACTORY, parse_assignments(args.param, "--param"))
    mc = method_configs(args.method_config, args.methods)
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    S.stochastic_specs(seeds, methods=args.methods, steps=args.steps)  # checks the methods
    specs = [spec for m in args.methods
             for spec in S.stochastic_specs(seeds, methods=[m], steps=args.steps, params=params,
                                            method_config=mc.get(m, {}))]
    if args.out is None:  # fixed now: the report section writes its figures there
        args.out = out_dir(args, "stochastic")
    out = args.out
    config = experiment_config(args, "stochastic", IDENTITY, param=params, method_config=mc)
    figures = not args.no_figures
    return Experiment(
        specs, "stochastic", config,
        f"splam stochastic: p* of a stationary random environment ({args.seeds} seeds, "
        f"{args.steps} steps)",
        preamble=lambda results: S.stochastic_section(out, results, figures=figures),
        figure_kinds=("step_times",))


def method_configs(items: list[str] | None, methods: list[str]) -> dict[str, dict[str, Any]]:
    """``--method-config`` items -> ``{method: typed OccupancyMapperConfig overrides}``.

    ``METHOD:KEY=VALUE`` (as every command takes it) sets a field for METHOD, a bare
    ``KEY=VALUE`` (no ``:`` before the ``=``) for every method of ``methods``; a method's
    own item wins over a bare one.

    Raises
    ------
    ValueError
        A malformed item, a METHOD that is not among ``methods`` or a bad key or value.
    """
    shared: dict[str, str] = {}
    own: dict[str, dict[str, str]] = {}
    for item in items or ():
        head = str(item).partition("=")[0]
        if "=" in str(item) and ":" not in head:
            shared.update(parse_assignments([item], "--method-config"))
            continue
        method, key, value = split_method_config(item)
        if method not in methods:
            raise ValueError(f"--method-config {item!r}: method {method!r} is not among the "
                             f"methods of this experiment ({', '.join(methods)}); the form is "
                             f"METHOD:KEY=VALUE, e.g. E2:gate=false")
        own.setdefault(method, {})[key] = value
    out: dict[str, dict[str, Any]] = {}
    for m in methods:
        raw = {**shared, **own.get(m, {})}
        if raw:
            out[m] = coerce_config(S.OccupancyMapperConfig, raw, owner=f"--method-config {m}")
    return out
