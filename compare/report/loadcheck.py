"""Do two scaling sweeps of the same runs tell the same story? (idle against loaded)

``python -m compare.report.loadcheck results/idle/scale results/loaded/scale`` reads two results
folders of the same scaling sweep (e.g. one run on an idle machine and one beside
``python -m compare.run.burn``), and prints, on the CPU and on the wall clock, every method's
fitted per-step slope against M (map full) in both and their difference, and the ratio of
two methods' per-step times at every size both ran. It exits with 1 when a CPU slope
differs by more than ``--slope-tol`` (default 0.1) or a CPU ratio by more than
``--ratio-tol`` (default 25 %), else 0; 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from compare.core import evaluate as E
from compare.core.record import STATUS_OK, RunRecord
from compare.run.results import load_summary
from compare.run.sweep import load_results

__all__ = ["slopes", "ratios", "main"]


def slopes(records: Sequence[RunRecord], clock: str) -> dict[tuple[str, str], float]:
    """``{(family, method): slope of the map-full per-step time against M}`` on ``clock``."""
    return {(fam, m): float(e["slope_step_median_full_us"])
            for fam, by_m in E.scaling_fits(records, clock).items() for m, e in by_m.items()}


def ratios(records: Sequence[RunRecord], num: str, den: str, clock: str
           ) -> dict[int, float]:
    """``{M: median time per step of num / that of den}`` (map full, medians over seeds)."""
    key = E.time_key("step_median_full_us", clock)
    per: dict[tuple[str, int], list[float]] = {}
    for r in records:
        if r.status == STATUS_OK and r.spec.dataset.size is not None:
            per.setdefault((r.spec.display, int(r.spec.dataset.size)), []).append(
                float(r.metrics.get(key, math.nan)))
    out = {}
    for (m, size), vals in per.items():
        if m == num and (den, size) in per:
            out[size] = float(np.median(vals) / np.median(per[(den, size)]))
    return dict(sorted(out.items()))


def _load(path: Path) -> list[RunRecord]:
    if not (path / "runs").is_dir():
        raise FileNotFoundError(f"{path}: no runs/ folder (not a splam results folder)")
    return list(load_results(path).values())


def _fmt(x: float, f: str = ".3f") -> str:
    return "-" if not math.isfinite(x) else format(x, f)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (module docstring)."""
    p = argparse.ArgumentParser(prog="python -m compare.report.loadcheck", description=__doc__)
    p.add_argument("reference", type=Path, help="results folder, e.g. the idle run's scale/")
    p.add_argument("other", type=Path, help="results folder of the same sweep, e.g. loaded")
    p.add_argument("--ratio", nargs=2, default=("hybrid", "ekf_slam"),
                   metavar=("NUM", "DEN"), help="methods of the ratio (default hybrid ekf_slam)")
    p.add_argument("--slope-tol", type=float, default=0.1)
    p.add_argument("--ratio-tol", type=float, default=0.25)
    args = p.parse_args(argv)
    try:
        a, b = _load(args.reference), _load(args.other)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ok = True
    for clock in ("cpu", "wall"):
        sa, sb = slopes(a, clock), slopes(b, clock)
        print(f"per-step slope against M, map full, {clock} time:")
        for key in sorted(set(sa) & set(sb)):
            d = sb[key] - sa[key]
            bad = clock == "cpu" and not abs(d) <= args.slope_tol
            ok &= not bad
            print(f"  {key[0]:>9} {key[1]:<16} {_fmt(sa[key], '+.3f'):>7} "
                  f"{_fmt(sb[key], '+.3f'):>7}  diff {_fmt(d, '+.3f')}"
                  + ("  <-- beyond +/-" + f"{args.slope_tol:g}" if bad else ""))
        num, den = args.ratio  # nargs=2
        ra, rb = ratios(a, num, den, clock), ratios(b, num, den, clock)
        print(f"{args.ratio[0]} / {args.ratio[1]} per-step time, map full, {clock} time:")
        for size in sorted(set(ra) & set(rb)):
            rel = rb[size] / ra[size] - 1.0
            bad = clock == "cpu" and not abs(rel) <= args.ratio_tol
            ok &= not bad
            print(f"  M = {size:<7} {_fmt(ra[size], '.4g'):>8} {_fmt(rb[size], '.4g'):>8}  "
                  f"change {rel:+.1%}" + (f"  <-- beyond +/-{args.ratio_tol:.0%}" if bad
                                          else ""))
    loads = {name: load_summary(rs)["max_load_1min"] for name, rs in (("reference", a),
                                                                      ("other", b))}
    print(f"largest 1-minute load average: reference {_fmt(loads['reference'], '.2f')}, "
          f"other {_fmt(loads['other'], '.2f')}")
    print("CPU slopes and ratios agree" if ok else "CPU slopes or ratios differ beyond the "
          "tolerances")
    return 0 if ok else 1


def _cli() -> None:  # pragma: no cover - python -m
    sys.exit(main())


if __name__ == "__main__":
    _cli()
