"""The machine a process runs on: library versions, thread settings, platform and cores.

Recorded in ``results.json`` and at the head of ``report.md``.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

#: The distribution this code is installed as.
PACKAGE = "hybrid-splam"


def package_version() -> str | None:
    """The installed version of :data:`PACKAGE`, None when it is not installed."""
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def git_commit(where: str | None = None) -> str | None:
    """``git rev-parse --short HEAD`` in the package's directory (``where``: another one),
    None when that is not a git checkout, git is missing or does not answer."""
    path = Path(where) if where else Path(__file__).resolve().parent.parent
    try:
        res = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=path,
                             capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    commit = res.stdout.strip()
    return commit if res.returncode == 0 and commit else None


def environment() -> dict[str, Any]:
    """Versions (python, numpy, scipy, gtsam, numba, matplotlib ...), the package's version
    and git commit (``package``) and the machine of this process."""
    vers: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "gtsam", "numba", "matplotlib", "dask", "distributed",
                "tqdm"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vers[pkg] = None
    threads = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS") if os.environ.get(k)}
    return {"versions": vers, "package": {"name": PACKAGE, "version": package_version(),
                                          "commit": git_commit()},
            "threads": threads,
            "machine": {"platform": platform.platform(),
                        "processor": platform.processor() or platform.machine(),
                        "cpu_count": os.cpu_count(), "node": platform.node()}}
