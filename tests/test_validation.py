"""Declarative config validation (hybrid.validation)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hybrid.validation import Interval, check_fields, param


@dataclass(frozen=True)
class _Cfg:
    estimator: str = param("E1", one_of=("E1", "E2"))
    eps: float = param(0.0, interval="[0, 0.5)")
    max_iter: int = param(10, integer=True, interval="[1, inf)")
    gate: bool = param(True, boolean=True)
    cell: float | None = param(None, interval="(0, inf)", optional=True)

    def __post_init__(self) -> None:
        check_fields(self)


def test_defaults_pass_and_each_rule_names_class_field_and_value():
    _Cfg()
    cases = [({"estimator": "E3"}, r"_Cfg\.estimator must be one of \('E1', 'E2'\), got 'E3'"),
             ({"eps": 0.5}, r"_Cfg\.eps must be in \[0, 0\.5\), got 0\.5"),
             ({"eps": -1e-12}, r"_Cfg\.eps must be in \[0, 0\.5\)"),
             ({"eps": math.nan}, r"_Cfg\.eps .* got nan"),
             ({"max_iter": 0}, r"_Cfg\.max_iter must be an integer in \[1, inf\), got 0"),
             ({"max_iter": 2.5}, r"_Cfg\.max_iter must be an integer"),
             ({"max_iter": math.inf}, r"_Cfg\.max_iter must be an integer"),
             ({"max_iter": True}, r"_Cfg\.max_iter"),
             ({"max_iter": "3"}, r"_Cfg\.max_iter"),
             ({"gate": 1}, r"_Cfg\.gate must be a bool, got 1"),
             ({"cell": 0.0}, r"_Cfg\.cell must be in \(0, inf\) or None, got 0\.0")]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            _Cfg(**kw)
    assert _Cfg(max_iter=3.0, gate=np.bool_(False), cell=2.0, eps=0.25).max_iter == 3.0


def test_bad_rules_are_refused_at_declaration():
    for text in ("0, 1", "[1, 0]", "[a, 1]", "[nan, 1]", "[0 1]"):
        with pytest.raises(ValueError, match="interval"):
            Interval.parse(text)
    with pytest.raises(ValueError, match="violates its own rule"):
        param(0.7, interval="[0, 0.5)")


@given(lo=st.floats(-10, 10), width=st.floats(0, 10), v=st.floats(allow_nan=True),
       lo_open=st.booleans(), hi_open=st.booleans())
def test_interval_membership_matches_its_definition(lo, width, v, lo_open, hi_open):
    hi = lo + width
    iv = Interval.parse(f"{'(' if lo_open else '['}{lo!r}, {hi!r}{')' if hi_open else ']'}")
    expect = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    assert (v in iv) == expect
    assert Interval.parse(str(iv)).lo_open == iv.lo_open
