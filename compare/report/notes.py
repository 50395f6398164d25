"""The explanations of :mod:`compare.core.notes` as report lines: the discretisation floor
and reference-by-construction notes of a dataset's section, and the Warnings section every
report has."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # type-only: the note objects come in as arguments
    from compare.core.notes import ByConstruction, CellFloor, RunWarning

__all__ = ["floor_lines", "construction_lines", "warning_lines", "IDENTICAL_DATA_NOTE"]

#: Said where the spread over seeds is stated, when every seed replays the same data.
IDENTICAL_DATA_NOTE = ("Every seed replays the same data: the spread over seeds is only "
                       "the methods' own randomness, not a Monte Carlo spread over data.")


def _m(v: float) -> str:
    return f"{v:.3g} m" if math.isfinite(v) else "-"


_STANDING = {
    "at": " (at the floor: only smaller cells make it smaller).",
    "below": " (below it: the estimates are not all converged onto one cell, or the "
             "landmarks lie nearer their cells' centres than uniformly placed ones would).",
    "above": ".",
    "": ".",
}


def floor_lines(floors: Sequence[CellFloor]) -> list[str]:
    """One paragraph per cell-based method: its cell, the floor it implies, its error."""
    if not floors:
        return []
    lines = []
    for f in floors:
        cell = (f"{f.cell_w:.3g} m" if math.isclose(f.cell_w, f.cell_h, rel_tol=1e-9)
                else f"{f.cell_w:.3g} m x {f.cell_h:.3g} m")
        floor_how = ("c/sqrt(6) = 0.408 c" if math.isclose(f.cell_w, f.cell_h, rel_tol=1e-9)
                     else "sqrt((w^2 + h^2)/12)")
        s = (f"**Discretisation floor, {f.method}.** Its point estimate is a "
             f"probability-weighted mean of cell centres; map cells of side {cell} (from "
             f"{f.source}). A converged estimate sits on its cell's centre, and a landmark "
             f"uniformly placed in the cell is at RMS distance {floor_how} = {_m(f.floor)} "
             f"from it: that is the floor of its {f.criterion}"
             + (f" ({_m(f.truth_floor)} for these landmarks' true positions)"
                if math.isfinite(f.truth_floor) else "")
             + f". Measured: {_m(f.measured)}")
        if math.isfinite(f.ratio):
            s += f", {f.ratio:.3g}x the floor" + _STANDING[f.standing]
        else:
            s += "."
        lines += [s, ""]
    return lines


def construction_lines(notes: Sequence[ByConstruction]) -> list[str]:
    """Why a method's error against the reference is near zero: the reference started from
    its solution."""
    lines = []
    for n in notes:
        vals = [f"landmarks {_m(n.ref_lm_rmse)}" if math.isfinite(n.ref_lm_rmse) else "",
                f"poses {_m(n.ref_ate_rmse)}" if math.isfinite(n.ref_ate_rmse) else ""]
        got = ", ".join(v for v in vals if v)
        lines += [f"**By construction.** The reference `{n.reference}` is the batch "
                  f"optimisation started from {n.method}'s solution, so {n.method}'s error "
                  f"against it" + (f" ({got})" if got else "") + " is small by construction: "
                  f"it measures how far the optimisation moved, not {n.method}'s accuracy"
                  + (" (the simulated truth is the yardstick here)." if n.with_truth else "."),
                  ""]
    return lines


_KIND_HEAD = {
    "method": "Warnings the methods raised during their runs",
    "worse_than_dead_reckoning": "Landmark error worse than dead reckoning's on the same "
                                 "dataset and seed",
    "fewer_estimated": "Maps with fewer estimated landmarks than were in the map",
}


def warning_lines(warnings: Sequence[RunWarning]) -> list[str]:
    """The ``## Warnings`` section (always present; says so when there is none)."""
    lines = ["## Warnings", ""]
    if not warnings:
        return lines + ["None: no method raised a warning, no run's landmark error exceeds "
                        "dead reckoning's, and every map estimated every landmark in it.", ""]
    for kind, head in _KIND_HEAD.items():
        ws = [w for w in warnings if w.kind == kind]
        if not ws:
            continue
        lines += [f"{head}:", ""]
        if kind == "method":
            lines += [f"- {w.method}: {w.text} ({w.runs} run{'s' * (w.runs != 1)})"
                      for w in ws]
        else:
            groups: dict[tuple[str, str], list[RunWarning]] = {}
            for w in ws:
                groups.setdefault((w.method, w.dataset), []).append(w)
            for (m, ds), g in groups.items():
                lines.append(f"- {m} on {ds}: " + "; ".join(
                    f"seed {w.seed}: {w.text}" + (" (partial: the run timed out)"
                                                  if w.partial else "") for w in g))
        lines.append("")
    return lines
