"""The verdict section at the top of every ``compare`` and ``scale`` report: the numbers
of :mod:`compare.core.verdict` as short tables and plain sentences."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from compare.report.tables import md_table

if TYPE_CHECKING:  # type-only: the verdict objects come in as arguments
    from compare.core.verdict import DatasetVerdict, Ranking, ScalingVerdict

__all__ = ["verdict_lines"]


def _num(v: float, std: float = math.nan, scale: float = 1.0) -> str:
    if not math.isfinite(v):
        return "-"
    s = f"{v * scale:.3g}"
    if math.isfinite(std):
        s += f" ± {std * scale:.2g}"
    return s


def _ratio(v: float) -> str:
    return f"{v:.3g}x" if math.isfinite(v) else "-"


def _dataset_table(dv: DatasetVerdict) -> str:
    rks: list[Ranking] = list(dv.rankings)
    acc = rks[0] if rks else None
    cost = next((rk for rk in rks if rk.unit == "us"), None)
    methods: list[str] = []
    for rk in rks:
        for each in rk.standings:
            if each.method not in methods:
                methods.append(each.method)
    header = ["method"] + [f"{rk.criterion}, map full (ms)" if rk.unit == "us" else
                           f"{rk.criterion} ({rk.unit})" for rk in rks]
    if acc is not None:
        header.append(f"{acc.criterion} / best")
    if cost is not None and dv.hybrid:
        header.append(f"per-step time, map full / {dv.hybrid}")
    body = []
    for m in methods:
        row = [m]
        for rk in rks:
            st = rk.of(m)
            row.append(_num(st.mean, st.std, 1e-3 if rk.unit == "us" else 1.0) if st else "-")
        if acc is not None:
            st = acc.of(m)
            row.append("-" if st is None else _ratio(st.ratio_to_best) + (" *" if st.separated
                                                                          else ""))
        if cost is not None and dv.hybrid:
            st = cost.of(m)
            row.append(_ratio(st.ratio_to_hybrid) if st else "-")
        body.append(row)
    return md_table(header, body)


def verdict_lines(datasets: Sequence[DatasetVerdict], scaling: Sequence[ScalingVerdict]
                  ) -> list[str]:
    """Markdown lines of the verdict section (empty when there is nothing to judge)."""
    if not datasets and not scaling:
        return []
    lines = ["## Verdict", ""]
    for dv in datasets:
        lines += [f"**{dv.dataset}**" + (f" ({dv.n_seeds} seeds)" if dv.n_seeds > 1 else
                                         " (1 seed)"), ""]
        lines += [" ".join(dv.sentences), ""]
        lines.append(_dataset_table(dv))
        if any(s.separated is not None for rk in dv.rankings for s in rk.standings):
            lines += ["Mean ± standard deviation over seeds. `*`: the difference from the best "
                      "exceeds twice its standard error over the seeds.", ""]
    for sv in scaling:
        lines += [f"**Scaling, family `{sv.family}`**", "", " ".join(sv.sentences), ""]
        body = [[f.method, ", ".join(f"{s:,}" for s in f.sizes) or "-",
                 f"{f.slope:.2f}" if math.isfinite(f.slope) else "-",
                 f"[{f.lo:.2f}, {f.hi:.2f}]" if math.isfinite(f.lo) else
                 ("fewer than 3 sizes" if math.isfinite(f.slope) else "-"),
                 f"{f.r2:.3f}" if math.isfinite(f.r2) else "-",
                 f"{sv.budget_stops[f.method]:,}" if f.method in sv.budget_stops else "-"]
                for f in sv.fits]
        lines.append(md_table(["method", "sizes", "slope: time/step (map full) vs M",
                               "95 % interval", "R^2", "stops fitting the budget at M"], body))
    return lines
