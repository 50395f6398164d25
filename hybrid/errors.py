"""Project exceptions.

Every error raised on bad input names *where* it happened: the step and the
landmark for data handed to a mapper, the file and line for data read from
disk (see :mod:`compare.io` and :mod:`compare.datasets`).
"""

from __future__ import annotations


class SplamError(Exception):
    """Base class of every error this project raises on purpose."""


class DataError(SplamError, ValueError):
    """Malformed, non-finite or inconsistent data.

    Parameters
    ----------
    message : str
        What is wrong.
    step : int, optional
        Index of the step (0-based) the bad value belongs to.
    landmark : int, optional
        Landmark id the bad value belongs to.
    """

    def __init__(self, message: str, *, step: int | None = None,
                 landmark: int | None = None) -> None:
        where = []
        if step is not None:
            where.append(f"step {step}")
        if landmark is not None:
            where.append(f"landmark {landmark}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.step = step
        self.landmark = landmark


class FileFormatError(SplamError, ValueError):
    """A file that cannot be read: truncated, corrupt, wrong version or malformed line."""

    def __init__(self, message: str, *, path: str, line: int | None = None) -> None:
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.line = line


class EstimationError(SplamError, RuntimeError):
    """An estimator failed (singular system, optimiser failure) at a known step."""

    def __init__(self, message: str, *, step: int | None = None,
                 key: str | int | None = None) -> None:
        where = []
        if step is not None:
            where.append(f"step {step}")
        if key is not None:
            where.append(f"key {key}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.step = step
        self.key = key
