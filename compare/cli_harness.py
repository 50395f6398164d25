"""``splam compare``, ``splam scale`` and ``splam main``: argument parsing only.

The work is done by :func:`compare.harness.run_sweep` and
:func:`compare.report.write_report`; these functions turn arguments into run
specs, call them and print where the results are.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from compare.harness import DatasetSpec, RunSpec, run_sweep, scaling_specs

__all__ = ["register", "compare_specs", "paper_specs", "cmd_compare", "cmd_scale",
           "cmd_paper", "cmd_main", "parse_assignments", "print_summary"]

REAL = ("victoria", "plaza1", "plaza2")


def _value(text: str) -> Any:
    """A JSON literal (number, true/false/null, list) when it parses, else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_assignments(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    """``["a=1", "b=true"]`` -> ``{"a": 1, "b": True}`` (values as JSON literals)."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{what} expects KEY=VALUE, got {item!r}")
        out[key.strip()] = _value(val.strip())
    return out


def _method_configs(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """``["hybrid:gate=false", ...]`` -> ``{"hybrid": {"gate": False}}``."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        meth, sep, rest = item.rpartition(":")
        if not sep or not meth:
            raise ValueError(f"--method-config expects METHOD:KEY=VALUE, got {item!r}")
        out.setdefault(meth, {}).update(parse_assignments([rest], "--method-config"))
    return out


def _default_methods() -> list[str]:
    from compare.methods import available_methods

    return available_methods()


def _out_dir(args: argparse.Namespace, command: str) -> Path:
    if args.out is not None:
        return Path(args.out)
    return Path("results") / f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"


def _seeds(args: argparse.Namespace) -> list[int]:
    if args.seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {args.seeds}")
    return list(range(args.seed_base, args.seed_base + args.seeds))


def compare_specs(scenario: str, methods: Sequence[str], seeds: Sequence[int], *,
                  steps: int | None = None, anchors: Sequence[int] | None = None,
                  params: dict[str, Any] | None = None,
                  method_config: dict[str, dict[str, Any]] | None = None,
                  record_every: int | None = None) -> list[RunSpec]:
    """Run specs of a head-to-head comparison: every method x dataset x seed.

    Parameters
    ----------
    scenario : str
        ``paper``, ``victoria``, ``plaza1``, ``plaza2``, a saved ``.npz`` file or
        ``package.module:function`` (a dataset factory).
    anchors : sequence of int, optional
        Paper scenario: one dataset per number of anchors K.
    steps : int, optional
        Number of steps (the paper generator makes that many; other data are cut).
    """
    params = dict(params or {})
    method_config = method_config or {}
    datasets: list[DatasetSpec] = []
    for seed in seeds:
        if scenario == "paper":
            for k in (anchors or [None]):
                p = dict(params)
                if k is not None:
                    p["n_anchors"] = int(k)
                if steps is not None:
                    p["n_steps"] = int(steps)
                datasets.append(DatasetSpec.make("paper", seed=seed, **p))
        else:
            if anchors:
                raise ValueError("--anchors only applies to --scenario paper")
            datasets.append(DatasetSpec.make(scenario, seed=seed, steps=steps, **params))
    return [RunSpec(method=m, dataset=d, seed=d.seed, config=method_config.get(m, {}),
                    record_every=record_every)
            for d in datasets for m in methods]


def paper_specs(seeds: Sequence[int], *, anchors: Sequence[int] = (1, 3),
                steps: int | None = None, estimator: str = "E1",
                baselines: Sequence[str] = (), record_every: int | None = None
                ) -> list[RunSpec]:
    """Run specs of ``splam paper``: the hybrid mapper without and with the reliable-sensor
    gate (the paper's Figs. 1 and 2) on the paper scenario for each K, plus optional
    baselines on the same data."""
    from compare.report import PAPER_LABELS

    out = []
    for seed in seeds:
        for k in anchors:
            p: dict[str, Any] = {"n_anchors": int(k)}
            if steps is not None:
                p["n_steps"] = int(steps)
            ds = DatasetSpec.make("paper", seed=seed, **p)
            for gate in (False, True):
                out.append(RunSpec("hybrid", ds, seed=seed, label=PAPER_LABELS[gate],
                                   config={"estimator": {"gate": gate, "estimator": estimator}},
                                   record_every=record_every))
            out.extend(RunSpec(m, ds, seed=seed, record_every=record_every)
                       for m in baselines)
    return out


def print_summary(results, out: Path, *, stream=None) -> None:
    """A compact table of the results on stdout, and where the report is."""
    stream = stream or sys.stdout
    head = f"{'method':<22} {'dataset':<34} {'seed':>4} {'status':<7} {'lm RMSE':>9} " \
           f"{'ATE':>9} {'step med us':>11}"
    print(head, file=stream)
    for r in results:
        m = r.metrics

        def f(k, m=m):
            v = m.get(k)
            return f"{v:9.4g}" if isinstance(v, int | float) and v == v else f"{'-':>9}"

        lm = f("lm_rmse") if m.get("has_truth", True) else f("ref_lm_rmse")
        print(f"{r.spec.display[:22]:<22} {r.spec.dataset.label()[:34]:<34} {r.spec.seed:>4} "
              f"{r.status:<7} {lm} {f('ate_rmse')} {f('step_median_us'):>11}", file=stream)
    n_bad = sum(r.status != "ok" for r in results)
    if n_bad:
        print(f"{n_bad} run(s) failed or were skipped: see the report", file=stream)
    print(f"report: {out / 'report.md'}", file=stream)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                   help="registry names (see compare.methods) or package.module:Class "
                        "(default: every method whose module imports)")
    p.add_argument("--method-config", action="append", default=None, metavar="M:KEY=VALUE",
                   help="override a config field of method M (repeatable), e.g. "
                        "hybrid:gate=false")
    p.add_argument("--seeds", type=int, default=1, help="number of seeds (Monte Carlo runs)")
    p.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--steps", type=int, default=None, help="number of steps per run")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="dataset parameter (simulator config field or loader option)")
    p.add_argument("--jobs", type=int, default=1,
                   help="local worker processes (default 1; 0 runs in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address tcp://HOST:PORT (runs the sweep there)")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default results/<command>-<time>)")
    p.add_argument("--resume", action="store_true",
                   help="keep runs already recorded in --out (ok or failed) and run the rest")
    p.add_argument("--retry-failed", action="store_true",
                   help="with --resume, run the recorded failures again")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``compare``, ``scale`` and ``main`` to the ``splam`` parser."""
    c = subparsers.add_parser(
        "compare", help="run methods head to head on identical data and write a report",
        description="Every chosen method on the same data (one dataset per seed); writes "
                    "report.md, results.json, runs.csv, figures and TUM trajectories.")
    c.add_argument("--scenario", default="paper",
                   help="paper | victoria | plaza1 | plaza2 | FILE.npz | package.module:function"
                        " (default paper)")
    c.add_argument("--anchors", type=int, nargs="+", default=None, metavar="K",
                   help="paper scenario: number(s) of anchors, 1 (the paper) and/or 3")
    c.add_argument("--record-every", type=int, default=None,
                   help="checkpoint interval for landmark estimates (default: ~100 "
                        "checkpoints)")
    _common(c)
    c.set_defaults(func=cmd_compare)

    s = subparsers.add_parser(
        "scale", help="scaling sweep: per-step time and accuracy against map size",
        description="Every method x size x seed on a scaling family; log-log plots with "
                    "fitted slopes. A method whose projected run time at a size exceeds "
                    "--budget is recorded as skipped there (and at larger sizes).")
    s.add_argument("--family", required=True, choices=("density", "domain"),
                   help="density: fixed domain, growing density; domain: constant density "
                        "in a growing domain")
    s.add_argument("--sizes", type=int, nargs="+", required=True, metavar="M",
                   help="numbers of landmarks")
    s.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                   help="per-run time budget (projected from smaller sizes)")
    s.add_argument("--prior-slope", type=float, default=2.0,
                   help="growth exponent assumed after a single measured size (default 2)")
    _common(s)
    s.set_defaults(func=cmd_scale)

    pp = subparsers.add_parser(
        "paper", help="the paper's section 3: Figs. 1 (no gate) and 2 (gate), K = 1 and 3",
        description="The hybrid mapper on the paper's scenario without and with the "
                    "reliable-sensor gate, for K = 1 (the paper) and K = 3 anchors: map, "
                    "convergence of each landmark, which converged and when, and the "
                    "observability diagnostic.")
    pp.add_argument("--anchors", type=int, nargs="+", default=[1, 3], metavar="K",
                    help="numbers of anchors (default 1 3)")
    pp.add_argument("--estimator", default="E1", choices=("E1", "E2", "E2_printed", "E2_lsq"),
                    help="the hybrid's estimator (default E1, as in the paper's section 3)")
    pp.add_argument("--baselines", nargs="*", default=[], metavar="METHOD",
                    help="also run these methods on the same data (e.g. discrete_bayes)")
    pp.add_argument("--seeds", type=int, default=1, help="number of seeds")
    pp.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    pp.add_argument("--steps", type=int, default=None,
                    help="number of steps (default: the scenario's 4 laps)")
    pp.add_argument("--record-every", type=int, default=None,
                    help="checkpoint interval (default: ~100 checkpoints)")
    pp.add_argument("--jobs", type=int, default=2, help="local worker processes (default 2)")
    pp.add_argument("--scheduler", default=None, metavar="ADDR", help="Dask scheduler")
    pp.add_argument("--out", type=Path, default=None,
                    help="results folder (default results/paper-<time>)")
    pp.add_argument("--resume", action="store_true", help="keep runs already in --out")
    pp.add_argument("--quiet", action="store_true", help="no progress bars")
    pp.set_defaults(func=cmd_paper)

    m = subparsers.add_parser(
        "main", help="the README main job: compare on the paper scenario + a small scaling "
                     "sweep",
        description="splam compare on the paper scenario (K = 1 and K = 3, 2 seeds, every "
                    "available method) and a small density scaling sweep in a 30 m square "
                    "(M = 100, 300, 1000; 200 steps; 2 seeds; budget 120 s per run); prints "
                    "where the reports are.")
    m.add_argument("--out", type=Path, default=None,
                   help="results folder (default results/main-<time>)")
    m.add_argument("--jobs", type=int, default=2, help="local worker processes (default 2)")
    m.add_argument("--methods", nargs="+", default=None, metavar="METHOD")
    m.add_argument("--quick", action="store_true",
                   help="a much smaller configuration (smoke test)")
    m.add_argument("--quiet", action="store_true", help="no progress bars")
    m.set_defaults(func=cmd_main)


def _sweep_and_report(specs, out: Path, args, config: dict, title: str,
                      paper: bool = False) -> int:
    from compare.report import FIGURE_KINDS, paper_sections, write_report

    results = run_sweep(specs, out, jobs=args.jobs, scheduler=getattr(args, "scheduler", None),
                        resume=getattr(args, "resume", False),
                        retry_failed=getattr(args, "retry_failed", False), quiet=args.quiet,
                        budget=getattr(args, "budget", None),
                        prior_slope=getattr(args, "prior_slope", 2.0), sweep_config=config)
    write_report(out, results, config, title=title,
                 figures=not getattr(args, "no_figures", False),
                 preamble=paper_sections(out, results) if paper else None,
                 # the paper's figures already show the map and the convergence curves
                 figure_kinds=("error_vs_time", "step_times") if paper else FIGURE_KINDS)
    print_summary(results, out)
    return 0


def _config(args: argparse.Namespace, command: str) -> dict[str, Any]:
    d = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
         if k != "func"}
    d["command"] = "splam " + " ".join(sys.argv[1:]) if sys.argv[1:2] == [command] \
        else f"splam {command}"
    return d


def cmd_compare(args: argparse.Namespace) -> int:
    """``splam compare``."""
    methods = args.methods or _default_methods()
    specs = compare_specs(args.scenario, methods, _seeds(args), steps=args.steps,
                          anchors=args.anchors, params=parse_assignments(args.param, "--param"),
                          method_config=_method_configs(args.method_config),
                          record_every=args.record_every)
    out = _out_dir(args, "compare")
    return _sweep_and_report(specs, out, args, _config(args, "compare"),
                             title=f"splam compare: {args.scenario}")


def cmd_scale(args: argparse.Namespace) -> int:
    """``splam scale``."""
    methods = args.methods or _default_methods()
    specs = scaling_specs(methods, args.family, args.sizes, _seeds(args), steps=args.steps,
                          overrides=parse_assignments(args.param, "--param"))
    mc = _method_configs(args.method_config)
    if mc:
        specs = [dataclasses.replace(s, config=mc.get(s.method, {})) for s in specs]
    out = _out_dir(args, "scale")
    return _sweep_and_report(specs, out, args, _config(args, "scale"),
                             title=f"splam scale: family {args.family}")


def cmd_paper(args: argparse.Namespace) -> int:
    """``splam paper``."""
    specs = paper_specs(_seeds(args), anchors=args.anchors, steps=args.steps,
                        estimator=args.estimator, baselines=args.baselines,
                        record_every=args.record_every)
    out = _out_dir(args, "paper")
    return _sweep_and_report(specs, out, args, _config(args, "paper"),
                             title="splam paper: the paper's section 3", paper=True)


#: The main job's settings (a few minutes on 2 cores with every method).
MAIN_COMPARE = {"anchors": [1, 3], "seeds": 2}
MAIN_SCALE = {"family": "density", "sizes": [100, 300, 1000], "seeds": 2, "steps": 200,
              "budget": 120.0, "prior_slope": 1.0, "side": 30.0}
MAIN_QUICK = {"compare_steps": 150, "anchors": [3], "seeds": 1, "sizes": [50, 100],
              "scale_steps": 60, "budget": 20.0}


def cmd_main(args: argparse.Namespace) -> int:
    """``splam main``: the paper-scenario comparison and a small scaling sweep."""
    base = Path(args.out) if args.out is not None else \
        Path("results") / f"main-{time.strftime('%Y%m%d-%H%M%S')}"
    methods = args.methods or _default_methods()
    q = MAIN_QUICK if args.quick else None
    ns = argparse.Namespace(jobs=args.jobs, scheduler=None, resume=False, quiet=args.quiet,
                            budget=None, prior_slope=2.0, no_figures=False)
    specs = compare_specs("paper", methods,
                          list(range(q["seeds"] if q else MAIN_COMPARE["seeds"])),
                          steps=q["compare_steps"] if q else None,
                          anchors=q["anchors"] if q else MAIN_COMPARE["anchors"])
    cfg = {"command": "splam main" + (" --quick" if q else ""), "part": "compare",
           "methods": methods, **(q or MAIN_COMPARE)}
    _sweep_and_report(specs, base / "compare", ns, cfg, title="splam main: paper scenario")
    sc = dict(MAIN_SCALE)
    if q:
        sc.update(sizes=q["sizes"], seeds=q["seeds"], steps=q["scale_steps"], budget=q["budget"])
    ns.budget = sc["budget"]
    # density family: the landmarks seen per step grow linearly with M, so a method whose
    # per-step cost is linear in them grows with slope 1 (measured slopes replace it after
    # the second size)
    ns.prior_slope = sc["prior_slope"]
    # a 30 m square that 200 lawnmower steps cover: every landmark enters the map, so the
    # full-Bayesian methods' cost shows its growth with M
    specs = scaling_specs(methods, sc["family"], sc["sizes"], list(range(sc["seeds"])),
                          steps=sc["steps"], overrides={"side": sc["side"]})
    cfg = {"command": cfg["command"], "part": "scale", "methods": methods, **sc}
    _sweep_and_report(specs, base / "scale", ns, cfg,
                      title=f"splam main: scaling family {sc['family']}")
    print(f"main job done: {base / 'compare' / 'report.md'} and {base / 'scale' / 'report.md'}")
    return 0
