"""Per-step cost ratios measured in one process, lockstep.

``python -m compare.cli.lockstep --family coverage --size 1000 --param anchors_known=false
--methods hybrid_online ekf_slam isam2`` builds one dataset and gives each of its steps to
every method in turn (the same process, the same cache and load conditions for all),
timing each method's ``step`` plus its pose query on the calling thread's CPU clock
(``time.thread_time_ns``; numpy's BLAS is single-threaded here, see
:data:`compare.run.runner.WORKER_THREADS`) beside the wall clock. It prints the median over
the map-full window (:func:`compare.core.evaluate.full_map_window`) and every method's ratio
to the first one, with the load average and the thread settings: the measurement behind a
claim such as "5x faster per step than iSAM2". Ratios measured this way survive a loaded
machine far better than times taken in separate runs. As in the harness, the input checks
are not timed: the dataset ran them on every step when it was built (``checked=True``).

Accuracy is not computed here (the harness does that); use ``splam scale`` for it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy loads its BLAS

import numpy as np  # noqa: E402

from compare.cli.options import _params, method_configs  # noqa: E402
from compare.core.evaluate import full_map_window  # noqa: E402
from compare.core.methods import COMPARISON_DEFAULTS, build_config, resolve_method  # noqa: E402
from compare.core.specs import DatasetSpec  # noqa: E402
from compare.data.scenarios import build_dataset  # noqa: E402
from compare.data.simulate import SCALING_FAMILIES, map_growth  # noqa: E402

__all__ = ["lockstep", "main"]


def lockstep(dataset: Any, methods: Sequence[str],
             configs: dict[str, dict[str, Any]] | None = None, *,
             steps: int | None = None) -> dict[str, dict[str, float]]:
    """Run ``methods`` on ``dataset`` lockstep and time each step.

    Parameters
    ----------
    dataset : hybrid.data.Dataset
    methods : sequence of str
        Registry names (:mod:`compare.core.methods`); comparison defaults apply
        (:data:`compare.core.methods.COMPARISON_DEFAULTS`), then ``configs``.
    configs : dict, optional
        ``{method: nested config overrides}``.
    steps : int, optional
        Only the first ``steps`` steps.

    Returns
    -------
    dict
        Per method: ``cpu_median_full_us`` / ``wall_median_full_us`` (step + pose query,
        map-full window), ``cpu_median_us`` / ``wall_median_us`` (every step),
        ``full_from`` (first step of the window), ``steps``.
    """
    configs = configs or {}
    mappers = []
    for name in methods:
        cls = resolve_method(name)
        cfg = build_config(cls, {**COMPARISON_DEFAULTS.get(name, {}), **configs.get(name, {})})
        m = cls(dataset.info, cfg, rng=np.random.default_rng(0))
        m.warm_up()
        mappers.append(m)
    all_steps = list(dataset.steps())[:steps]
    n = len(all_steps)
    cpu = np.zeros((len(methods), n), dtype=np.int64)
    wall = np.zeros((len(methods), n), dtype=np.int64)
    for t, st in enumerate(all_steps):
        for i, m in enumerate(mappers):
            c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
            m.step(st, checked=True)  # the dataset checked every step (as the harness)
            m.pose()
            cpu[i, t] = time.thread_time_ns() - c0
            wall[i, t] = time.perf_counter_ns() - w0
    n_in_map, _ = map_growth(dataset)
    start = full_map_window(np.asarray(n_in_map[:n]), n)
    out = {}
    for i, name in enumerate(methods):
        out[name] = {"cpu_median_full_us": float(np.median(cpu[i, start:])) / 1e3,
                     "wall_median_full_us": float(np.median(wall[i, start:])) / 1e3,
                     "cpu_median_us": float(np.median(cpu[i])) / 1e3,
                     "wall_median_us": float(np.median(wall[i])) / 1e3,
                     "full_from": float(start), "steps": float(n)}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: see the module docstring."""
    p = argparse.ArgumentParser(prog="python -m compare.cli.lockstep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--family", required=True, choices=SCALING_FAMILIES)
    p.add_argument("--size", type=int, required=True)
    p.add_argument("--methods", nargs="+", required=True)
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--method-config", action="append", default=[], metavar="METHOD:KEY=VALUE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None)
    a = p.parse_args(argv)
    import warnings
    warnings.simplefilter("ignore")  # the methods' diagnostics belong to the harness's reports
    params = _params(a, "scaling", reserved={"family": "--family", "size": "--size"},
                     fixed={"family": a.family, "size": a.size})
    spec = DatasetSpec.make("scaling", seed=a.seed, family=a.family, size=a.size, **params)
    ds = build_dataset(spec.source, spec.seed, spec.param_dict, spec.steps)
    mc = method_configs(a.method_config, a.methods)
    load0 = os.getloadavg()[0]
    res = lockstep(ds, a.methods, mc, steps=a.steps)
    load1 = os.getloadavg()[0]
    first = a.methods[0]
    print(f"{ds.name}: {ds.n_steps if a.steps is None else a.steps} steps, map-full window "
          f"from step {int(res[first]['full_from']) + 1}; load average {load0:.2f} -> "
          f"{load1:.2f} on {os.cpu_count()} CPUs; threads "
          + ", ".join(f"{v}={os.environ.get(v)}" for v in ("OMP_NUM_THREADS",
                                                             "OPENBLAS_NUM_THREADS")))
    print(f"{'method':<22} {'CPU median (us)':>16} {'wall median (us)':>17} "
          f"{'CPU / ' + first:>20}")
    for name, r in res.items():
        ratio = r["cpu_median_full_us"] / res[first]["cpu_median_full_us"]
        print(f"{name:<22} {r['cpu_median_full_us']:>16.1f} {r['wall_median_full_us']:>17.1f} "
              f"{ratio:>20.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
