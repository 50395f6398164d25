"""``splam simulate`` and ``splam dataset info``: argument parsing only.

The work is done by :mod:`compare.data.simulate`, :mod:`compare.data.io` and
:mod:`compare.data.datasets`; these functions turn parsed arguments into calls and print the result.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from compare.data import simulate as sim
from compare.data.datasets import DATASET_NAMES, describe, load_named
from compare.data.io import save_dataset
from compare.data.scenarios import scenario_names
from compare.data.simulate import SCALING_FAMILIES, TRAJECTORIES
from hybrid.data import Dataset

__all__ = ["register", "simulate_from_args", "cmd_simulate", "cmd_dataset_info",
           "format_info", "summary_line"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` and ``dataset`` sub-commands to the ``splam`` parser."""
    sim = subparsers.add_parser(
        "simulate", help="generate a simulated dataset and save it as .npz",
        description="Generate the paper's section 3 scenario or a scalable scenario and save "
                    "it (compare.data.io.save_dataset). The same seed gives the same file. "
                    "--scenario scaling without --family is one plain ScalingConfig (the "
                    "reference 100 m square, K = 9 anchors on a 3 x 3 lattice whatever "
                    "--size is, M = --size landmarks); with --family the family's rule sets "
                    "the domain and the anchors (coverage, the family of splam scale and "
                    "splam main: a square growing with M and anchors at constant density, "
                    "e.g. K = 180 at M = 1000).")
    sim.add_argument("--scenario", required=True, choices=scenario_names(simulated=True),
                     help="paper: the paper's section 3 circle; scaling: the scalable generator "
                          "(without --family: no family, 100 m square, K = 9; give "
                          "--family coverage for the datasets of splam scale)")
    sim.add_argument("--seed", type=int, default=0,
                     help="random seed, an integer >= 0 (default 0)")
    sim.add_argument("--steps", type=int, default=None,
                     help="number of steps (paper default: 4 laps = 1006; scaling default: "
                          "one pass of the trajectory)")
    sim.add_argument("--anchors", type=int, default=None,
                     help="number of localization anchors K (paper: 1 or 3, default 1; "
                          "scaling default 9)")
    sim.add_argument("--anchors-unknown", action="store_true",
                     help="do not hand the anchor positions to the methods (estimate them)")
    sim.add_argument("--family", choices=SCALING_FAMILIES, default=None,
                     help="scaling family of compare.data.simulate.scaling_family (default: "
                          "none, a plain ScalingConfig with K = 9 anchors)")
    sim.add_argument("--size", type=int, default=None,
                     help="number of landmarks M of the scaling scenario (default 1000)")
    sim.add_argument("--trajectory", choices=TRAJECTORIES, default=None,
                     help="trajectory of the scaling scenario (default lawnmower)")
    sim.add_argument("-o", "--output", required=True, type=Path,
                     help="output file; its name must end in .npz")
    sim.set_defaults(func=cmd_simulate)

    ds = subparsers.add_parser("dataset", help="inspect datasets",
                               description="Inspect real or saved datasets.")
    dsub = ds.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    info = dsub.add_parser(
        "info", help="print poses, steps, landmarks, sightings per step, duration, ground truth",
        description="Print summary numbers of a dataset, one per line.")
    info.add_argument("name", metavar="NAME|FILE",
                      help=f"one of {', '.join(DATASET_NAMES)}, the scenario paper (its "
                           f"default configuration, seed 0) or a saved .npz file")
    info.set_defaults(func=cmd_dataset_info)


def simulate_from_args(args: argparse.Namespace) -> Dataset:
    """Build the dataset that ``splam simulate`` would write.

    Raises
    ------
    ValueError
        Options that do not fit the scenario, or invalid values (from the configs).
    """
    if args.seed < 0:
        raise ValueError(f"--seed must be an integer >= 0, got {args.seed}")
    rng = np.random.default_rng(args.seed)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be a positive integer, got {args.steps}")
    if args.scenario == "paper":
        for opt, val in (("--family", args.family), ("--size", args.size),
                         ("--trajectory", args.trajectory)):
            if val is not None:
                raise ValueError(f"{opt} only applies to --scenario scaling")
        kw: dict[str, Any] = {"anchors_known": not args.anchors_unknown}
        if args.anchors is not None:
            kw["n_anchors"] = args.anchors
        if args.steps is not None:
            kw["n_steps"] = args.steps
        return sim.paper_scenario(sim.PaperScenarioConfig(**kw), rng=rng)
    over: dict[str, Any] = {"anchors_known": not args.anchors_unknown}
    if args.steps is not None:
        over["n_steps"] = args.steps
    if args.anchors is not None:
        over["n_anchors"] = args.anchors
    if args.trajectory is not None:
        over["trajectory"] = args.trajectory
    if args.family is not None:
        if args.size is None:
            raise ValueError("--family needs --size (the number of landmarks)")
        cfg = sim.scaling_family(args.family, args.size, **over)
    else:
        if args.size is not None:
            over["n_landmarks"] = args.size
        cfg = sim.ScalingConfig(**over)
    return sim.scaling_scenario(cfg, rng=rng)


def summary_line(ds: Dataset, path: Path | None = None) -> str:
    """One line: name, poses, steps, landmarks, sightings, anchors (and where it went)."""
    d = describe(ds)
    where = f"wrote {path}: " if path is not None else ""
    return (f"{where}{d['name']}: {d['poses']} poses, {d['steps']} steps, {d['landmarks']} "
            f"landmarks, {d['sightings']} sightings, {d['anchors']} anchors "
            f"({'known' if d['anchors_known'] else 'estimated'}), sensor {d['sensor']}")


def cmd_simulate(args: argparse.Namespace) -> int:
    """``splam simulate``: generate, save, print a summary line."""
    if Path(args.output).suffix != ".npz":
        raise ValueError(f"-o/--output must name a .npz file (the dataset is saved as a NumPy "
                         f".npz archive), got {str(args.output)!r}")
    ds = simulate_from_args(args)
    path = save_dataset(ds, args.output)
    print(summary_line(ds, path))
    return 0


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    if isinstance(value, list):
        return ", ".join(str(v) for v in value) if value else "-"
    return str(value)


def format_info(info: dict[str, Any]) -> str:
    """``key: value`` lines of :func:`compare.data.datasets.describe`'s dict."""
    return "\n".join(f"{k}: {_fmt(v)}" for k, v in info.items())


def cmd_dataset_info(args: argparse.Namespace) -> int:
    """``splam dataset info NAME|FILE``; a simulated scenario name (not a file of that
    name) is the dataset ``splam simulate --scenario NAME --seed 0`` would write."""
    name = str(args.name)
    if name.lower() in scenario_names(simulated=True) and not Path(name).is_file():
        print(format_info(describe(_scenario_dataset(name.lower()))))
        return 0
    print(format_info(describe(load_named(name))))
    return 0


def _scenario_dataset(name: str) -> Dataset:
    if name == "paper":
        print("splam dataset: scenario paper with its default configuration and seed 0 (what "
              "splam simulate --scenario paper writes)", file=sys.stderr)
        return sim.paper_scenario(sim.PaperScenarioConfig(), rng=np.random.default_rng(0))
    raise ValueError(f"scenario {name!r} has no default dataset (it needs a family and a "
                     f"size): write one with splam simulate --scenario {name} --family "
                     f"coverage --size 1000 -o {name}.npz, then run splam dataset info "
                     f"{name}.npz")
