"""The machine a process runs on: library versions, thread settings, platform and cores.

Recorded in ``results.json`` and at the head of ``report.md``.
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from typing import Any


def environment() -> dict[str, Any]:
    """Versions (python, numpy, scipy, gtsam, matplotlib) and machine of this process."""
    vers: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "gtsam", "matplotlib", "dask", "distributed", "tqdm"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    threads = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS") if os.environ.get(k)}
    return {"versions": vers, "threads": threads,
            "machine": {"platform": platform.platform(),
                        "processor": platform.processor() or platform.machine(),
                        "cpu_count": os.cpu_count(), "node": platform.node()}}
