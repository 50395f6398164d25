"""The sweep's machine-readable files: ``runs.csv`` (one row per run) and ``results.json``
(configuration, versions, machine, seeds, every metric of every run), rewritten after
every finished run by :func:`compare.run.sweep.run_sweep`.

Numbers in ``runs.csv`` are written with ``repr`` (shortest round-trip form), so
they equal the JSON values exactly; NaN / non-finite values are empty cells in
the CSV and ``null`` in JSON. The human-readable ``report.md`` is
:func:`compare.report.report.write_report`'s.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from compare.core import evaluate as E
from compare.core.record import CLOCKS, SCHEMA_VERSION, STATUS_TIMEOUT, STATUSES, RunRecord
from compare.data.io import atomic_write_text
from compare.run.machine import environment

__all__ = ["flat_row", "write_aggregates", "load_summary", "report_clock", "LEAD_COLUMNS"]

LEAD_COLUMNS = ["run_id", "method", "dataset", "dataset_key", "family", "size", "seed",
                "status", "partial", "error", "reason"]


def flat_row(res: RunRecord) -> dict[str, Any]:
    """One CSV row: identification columns, every scalar metric, ``stat_*`` counters.

    ``partial`` is true for a timed-out run: every metric of it covers only the steps it
    did (its map and trajectory are those of the moment it stopped)."""
    ds = res.spec.dataset
    row: dict[str, Any] = {
        "run_id": res.run_id, "method": res.spec.display, "dataset": ds.label(),
        "dataset_key": E.dataset_group(res), "family": ds.family, "size": ds.size,
        "seed": res.spec.seed, "status": res.status,
        "partial": res.status == STATUS_TIMEOUT,
        "error": (res.error or "").splitlines()[0] if res.error else None,
        "reason": res.reason,
    }
    for k, v in res.metrics.items():
        if isinstance(v, bool | int | float | np.number | str) or v is None:
            row[k] = v
    for k, v in res.stats.items():
        if isinstance(v, bool | int | float | np.number | str) or v is None:
            row[f"stat_{k}"] = v
    return row


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, float | np.floating):
        return repr(float(v)) if math.isfinite(v) else ""
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def _csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    keys = list(LEAD_COLUMNS)
    rest = sorted({k for r in rows for k in r} - set(keys))
    keys += [k for k in rest if not k.startswith("stat_")] + [k for k in rest
                                                              if k.startswith("stat_")]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow([_csv_value(r.get(k)) for k in keys])
    return buf.getvalue()


def _strict_json(x: Any) -> Any:
    """Plain JSON (non-finite numbers as null) for the human-facing ``results.json``."""
    if isinstance(x, dict):
        return {str(k): _strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_strict_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return _strict_json(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _references_json(refs: Mapping[tuple[str, int], E.Reference]) -> list[dict[str, Any]]:
    return [{"dataset_key": k[0], "dataset_seed": k[1], "usable": v.usable,
             "run_id": v.record.run_id if v.record is not None else None, "reason": v.reason,
             "with_truth": v.with_truth}
            for k, v in sorted(refs.items())]


def _results_json(results: Sequence[RunRecord], config: Mapping[str, Any],
                  refs: Mapping[tuple[str, int], E.Reference]) -> dict[str, Any]:
    clock = report_clock(config)
    return {
        "schema_version": SCHEMA_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "config": dict(config),
        "environment": environment(),
        "seeds": sorted({r.spec.seed for r in results}),
        "dataset_seeds": sorted({r.spec.dataset.seed for r in results}),
        "methods": list(dict.fromkeys(r.spec.display for r in results)),
        "datasets": list(dict.fromkeys(r.spec.dataset.label() for r in results)),
        "counts": {s: sum(r.status == s for r in results) for s in STATUSES},
        "references": _references_json(refs),
        "runs": [{**{k: flat_row(r)[k] for k in LEAD_COLUMNS}, "spec": r.spec.to_dict(),
                  "metrics": r.metrics, "stats": r.stats,
                  "warnings": r.diagnostics.warnings, "traceback": r.traceback}
                 for r in results],
        "summary": E.summary_table(results),
        "clock": clock,
        "load": load_summary(results),
        "scaling": E.scaling_fits(results, clock),
    }


def report_clock(config: Mapping[str, Any] | None) -> str:
    """The clock per-step times are read on: ``config["clock"]``, default ``"cpu"``."""
    clock = str((config or {}).get("clock") or "cpu")
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
    return clock


def load_summary(results: Sequence[RunRecord]) -> dict[str, Any]:
    """The machine's load during the runs: the largest 1-minute load average read at a
    run's start or end, the cores, and the runs during which it exceeded the cores."""
    worst, cores, over = math.nan, 0, []
    for r in results:
        t = r.timings
        if t is None or not t.cpu_count:
            continue
        cores = max(cores, int(t.cpu_count))
        ld = t.max_load
        if math.isfinite(ld):
            worst = ld if not math.isfinite(worst) else max(worst, ld)
            if ld > t.cpu_count:
                over.append(r.spec.display + " / " + r.spec.dataset.label()
                            + f" / seed {r.spec.seed}")
    return {"max_load_1min": worst, "cpu_count": cores, "overloaded_runs": over}


def write_aggregates(out_dir: str | Path, results: Sequence[RunRecord],
                     config: Mapping[str, Any] | None = None, *,
                     reference: RunRecord | None = None
                     ) -> dict[tuple[str, int], E.Reference]:
    """Write ``runs.csv`` and ``results.json`` atomically (reference metrics added first);
    returns the references of the datasets without ground truth (``reference``: one
    given reference for every run, see :func:`compare.core.evaluate.add_reference_metrics`)."""
    out = Path(out_dir)
    refs = E.add_reference_metrics(results, reference)
    atomic_write_text(out / "runs.csv", _csv_text([flat_row(r) for r in results]))
    atomic_write_text(out / "results.json",
                      json.dumps(_strict_json(_results_json(results, config or {}, refs)),
                                 indent=1, allow_nan=False))
    return refs
