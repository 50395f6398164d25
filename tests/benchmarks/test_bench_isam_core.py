"""Per-step cost of the hybrid's Bayesian part as K, the jointly estimated anchors, grows.

Run the timing pass with
``pytest tests/benchmarks/test_bench_isam_core.py --benchmark-enable -m benchmark``
(CI runs ``-m "benchmark and not slow"``: only K = 50; drop ``not slow`` for K = 200 and
800). ``python -m tests.benchmarks.test_bench_isam_core [K ...]`` prints wall and CPU
time per step (``time.process_time``) beside the load average, for the iSAM2 core and,
with ``--ekf``, the dense :class:`~hybrid.localization.AnchorEKF`.

Each benchmark builds a member of the ``coverage`` family with anchors estimated jointly
(``anchors_known=False``), large enough that K anchors get placed, feeds the core the
anchor measurements of the steps until K anchors are placed (untimed), and then times one
step per round: ``predict``, ``update`` with the step's anchor measurements, the pose
marginal, ``relative_pose_cov(2 R)`` and ``anchor_positions()`` (what the front end asks
for per step). An EKF step at K anchors is O(K^2); an iSAM2 step should stay near constant
while exploring.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np
import pytest

from compare.data.simulate import scaling_family, scaling_scenario
from hybrid.data import Dataset
from hybrid.isam_core import ISAM2Core
from hybrid.localization import AnchorEKF, LocalizationConfig

pytestmark = pytest.mark.benchmark(group="isam-core-joint-anchors")

SEED = 0
#: Rounds (steps) timed per benchmark.
ROUNDS = 60
#: Anchors per mapped landmark of the coverage family (measured: K = 55, 180, 510 at
#: M = 300, 1,000, 3,000), with a margin so that K anchors are placed before the end.
_K_PER_M = 0.165


def dataset_for(K: int) -> Dataset:
    """A coverage-family run (joint anchors) with at least ``K + ROUNDS`` anchors."""
    M = int(math.ceil((K + ROUNDS) / _K_PER_M / 100.0) * 100)
    return scaling_scenario(scaling_family("coverage", M, anchors_known=False),
                            rng=np.random.default_rng(SEED))


class Runner:
    """Feeds a core the anchor measurements of a dataset, one step per call."""

    def __init__(self, ds: Dataset, core: str = "isam2", **kwargs: object) -> None:
        self.ds = ds
        cfg = LocalizationConfig(joint_anchors=True)
        self.core: ISAM2Core | AnchorEKF = (ISAM2Core(ds.info, cfg, **kwargs)  # type: ignore[arg-type]
                                            if core == "isam2" else AnchorEKF(ds.info, cfg))
        self.cpu = {"predict": 0.0, "update": 0.0, "pose_cov": 0.0, "relative": 0.0,
                    "positions": 0.0}
        self.anchors = np.asarray(ds.info.anchor_ids)
        self.radius = 2.0 * float(ds.info.max_range)
        self.steps = ds.steps()
        self.t = 0

    def n_placed(self) -> int:
        c = self.core
        return len(c._index) if isinstance(c, ISAM2Core) else len(c.slot)

    def step(self) -> None:
        s = next(self.steps)
        c = self.core
        clock, cpu = time.process_time, self.cpu
        t0 = clock()
        c.predict(np.asarray(s.odometry, float), np.asarray(s.odometry_cov, float))
        t1 = clock()
        a = np.isin(s.landmark_ids, self.anchors)
        if a.any():
            c.update(s.index, s.landmark_ids[a], s.z[a], s.z_cov[a])
        t2 = clock()
        _ = c.pose_cov
        t3 = clock()
        cpu["predict"] += t1 - t0
        cpu["update"] += t2 - t1
        cpu["pose_cov"] += t3 - t2
        if isinstance(c, ISAM2Core):
            c.relative_pose_cov(self.radius)
            t4 = clock()
            c.anchor_positions()
            cpu["relative"] += t4 - t3
            cpu["positions"] += clock() - t4
        self.t += 1

    def run_to(self, K: int) -> None:
        while self.n_placed() < K:
            self.step()


def _bench(benchmark, K: int) -> None:
    r = Runner(dataset_for(K))
    r.run_to(K)
    benchmark.pedantic(r.step, rounds=ROUNDS, iterations=1)
    benchmark.extra_info.update(K=K, placed_after=r.n_placed(), from_step=r.t - ROUNDS,
                                n_steps=r.ds.n_steps)
    assert np.all(np.isfinite(r.core.pose_cov))


def test_bench_isam_core_step_k50(benchmark):
    _bench(benchmark, 50)


@pytest.mark.slow
@pytest.mark.parametrize("K", [200, 800])
def test_bench_isam_core_step(benchmark, K):
    _bench(benchmark, K)


def measure(K: int, core: str = "isam2", rounds: int = 200,
            **kwargs: object) -> dict[str, float]:
    """Wall and CPU time per step (mean and median over ``rounds`` steps) at K anchors,
    and the CPU time per step of each call (ms)."""
    r = Runner(dataset_for(K), core, **kwargs)
    w0 = time.perf_counter()
    r.run_to(K)
    warm = time.perf_counter() - w0
    r.cpu = dict.fromkeys(r.cpu, 0.0)
    wall, cpu = [], []
    for _ in range(rounds):
        a, b = time.perf_counter(), time.process_time()
        r.step()
        wall.append(time.perf_counter() - a)
        cpu.append(time.process_time() - b)
    return {"K": K, "placed": r.n_placed(), "from_step": r.t - rounds,
            "wall_mean_ms": 1e3 * float(np.mean(wall)), "wall_median_ms": 1e3 * float(
                np.median(wall)), "cpu_mean_ms": 1e3 * float(np.mean(cpu)),
            "warmup_s": warm, "load1": os.getloadavg()[0],
            **{f"cpu_{k}_ms": 1e3 * v / rounds for k, v in r.cpu.items()}}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    cores = ["ekf"] if "--ekf" in sys.argv else ["isam2"]
    extra = {"consistency_check": False} if "--no-consistency" in sys.argv else {}
    for k in [int(a) for a in args] or [50, 200, 800]:
        for c in cores:
            print(c, extra, {k: round(v, 3) if isinstance(v, float) else v
                             for k, v in measure(k, c, **extra).items()}, flush=True)
