"""Per-test hypothesis example counts that follow the loaded profile (tests/conftest.py)."""

from __future__ import annotations

from hypothesis import settings

__all__ = ["examples"]


def examples(n: int) -> int:
    """``n`` examples under the ``ci`` / ``dev`` profiles (100 by default), scaled by the
    profile's ``max_examples / 100`` otherwise (``explore``: ten times ``n``)."""
    return max(1, round(n * settings().max_examples / 100))
