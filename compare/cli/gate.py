"""``splam gate``: convergence dynamics with and without the reliable-sensor gate.

Argument parsing only; the runs, the analysis and the report section are in
:mod:`compare.experiments.gate`, the sweep rules (exit status, ``--out``, ``--resume``, Dask,
Ctrl-C) in :func:`compare.cli.harness.run_planned`.
"""

from __future__ import annotations

import argparse
import math

from compare.cli.options import (
    EXIT_EPILOG,
    Experiment,
    experiment_config,
    non_negative_int,
    out_dir,  # the default-folder rule of every command
    positive_int,
    run_options,
    seeds_int,
    steps_int,
)
from compare.experiments import gate as G

__all__ = ["register", "cmd_gate", "IDENTITY", "RUN_SECONDS"]

#: arguments that define the runs (``--resume`` refuses when one of them differs)
IDENTITY = ("variants", "anchors", "estimators", "eps", "no_gate_off", "full_grid", "seeds",
            "seed_base", "steps", "record_every")
#: wall time of one default run (400 steps, checkpoints every 5) on one core, seconds:
#: measured 4-11 s (503 steps) with two sweep workers on a 2-core machine shared with
#: other work (load 4), so about 3 s on a free core; the basis of ``--help``'s estimate
RUN_SECONDS = 3.0


def _eps(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a gate margin in [0, 0.5), got "
                                         f"{text!r}") from None
    if not (math.isfinite(v) and 0.0 <= v < 0.5):
        raise argparse.ArgumentTypeError(f"expected a gate margin in [0, 0.5), got {text}")
    return v


def _default_runs() -> int:
    return len(G.gate_specs(range(G.DEFAULT_SEEDS)))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``gate`` to the ``splam`` parser."""
    n = _default_runs()
    minutes = n * RUN_SECONDS / 2 / 60
    p = subparsers.add_parser(
        "gate", epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="convergence with and without the reliable-sensor gate (Monte Carlo, Figs. 1-2)",
        description="Monte Carlo over seeds of the hybrid mapper on the paper scenario and "
                    "its slow variant (twice the sensor noise: range sd "
                    f"{G.SLOW_VARIANT['sigma_range']:g} m, bearing sd "
                    f"{math.degrees(G.SLOW_VARIANT['sigma_bearing']):g} deg), for each K, "
                    "estimator (E1, E2 = corrected eq. 13, E2_printed = eq. 13 as printed) "
                    "and gate setting (off, on at each --eps). The report gives per setting "
                    "the distribution of convergence steps (P(true cell) above 0.5 and "
                    "0.9), the final P(true cell) and the fraction of updates rejected, "
                    "states whether 'converges without the gate, but slower' holds, and "
                    "draws Figs. 1(b)-(c)/2(b)-(c) with bands over seeds. The default grid "
                    f"is {n} runs of {G.DEFAULT_STEPS} steps (E1 at every gate setting, E2 "
                    f"without the gate and at the smallest eps, E2_printed at the smallest "
                    f"eps; --full-grid: every estimator at every setting): about "
                    f"{minutes:.0f} minutes with --jobs 2 on 2 free cores (about "
                    f"{RUN_SECONDS:g} s per run), twice that on a machine busy with other "
                    f"work.")
    p.add_argument("--variants", nargs="+", choices=tuple(G.VARIANTS),
                   default=list(G.VARIANTS), metavar="VARIANT",
                   help=f"{' | '.join(G.VARIANTS)} (default: both)")
    p.add_argument("--anchors", type=positive_int, nargs="+", default=list(G.DEFAULT_ANCHORS),
                   metavar="K", help="numbers of anchors, 1 (the paper) or 3 (default 1 3)")
    p.add_argument("--estimators", nargs="+", default=list(G.GATE_ESTIMATORS),
                   metavar="EST", help=f"hybrid estimators (default "
                                       f"{' '.join(G.GATE_ESTIMATORS)}; E2_lsq also exists)")
    p.add_argument("--eps", type=_eps, nargs="+", default=list(G.DEFAULT_EPS), metavar="EPS",
                   help="gate margins in [0, 0.5): one gated setting per value, accepting "
                        "A[j,j] > 0.5 + eps (default "
                        f"{' '.join(f'{e:g}' for e in G.DEFAULT_EPS)})")
    p.add_argument("--no-gate-off", action="store_true",
                   help="skip the runs without the gate (then no verdict)")
    p.add_argument("--full-grid", action="store_true",
                   help="every estimator at every gate setting (default: E1 at every "
                        "setting, E2 off and at the smallest eps, E2_printed at the smallest "
                        "eps)")
    p.add_argument("--seeds", type=seeds_int, default=G.DEFAULT_SEEDS,
                   help=f"Monte Carlo runs per setting (default {G.DEFAULT_SEEDS})")
    p.add_argument("--seed-base", type=non_negative_int, default=0,
                   help="first seed (default 0)")
    p.add_argument("--steps", type=steps_int, default=G.DEFAULT_STEPS,
                   help=f"steps per run (default {G.DEFAULT_STEPS}, 1.6 laps; the scenario's "
                        f"4 laps are 1006)")
    p.add_argument("--record-every", type=positive_int, default=G.DEFAULT_RECORD_EVERY,
                   help=f"checkpoint interval in steps: the resolution of the convergence "
                        f"steps (default {G.DEFAULT_RECORD_EVERY})")
    run_options(p, jobs=2, command="gate", clock=False)  # no per-step tables
    p.set_defaults(func=cmd_gate, _parser=p)


def cmd_gate(args: argparse.Namespace) -> Experiment:
    """``splam gate``: validate, run the sweep, write the report with the gate section."""
    for k in args.anchors:
        if k not in (1, 3):
            raise ValueError(f"--anchors: the paper scenario has 1 or 3 anchors, got {k}")
    if args.out is None:  # fixed here: the report section writes its figures into it
        args.out = out_dir(args, "gate")
    out = args.out
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    specs = G.gate_specs(seeds, variants=args.variants, anchors=args.anchors,
                         estimators=args.estimators, eps=args.eps,
                         gate_off=not args.no_gate_off, full_grid=args.full_grid,
                         steps=args.steps,
                         record_every=args.record_every)
    config = experiment_config(args, "gate", IDENTITY,
                               variant_params={v: G.VARIANTS[v] for v in args.variants})
    figures = not args.no_figures
    return Experiment(
        specs, "gate", config, "splam gate: convergence with and without the gate",
        preamble=lambda results: G.gate_section(out, results,
                                                figures=figures),
        figure_kinds=("step_times",))
