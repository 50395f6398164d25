"""Every config dataclass's declared field rules are enforced, with the class and field named."""

from __future__ import annotations

import dataclasses
import math

import pytest

from baselines.dead_reckoning import DeadReckoningConfig
from baselines.ekf_slam import EKFSLAMConfig
from baselines.fastslam import FastSLAMConfig
from baselines.gtsam_smoothers import BatchConfig, GraphConfig, ISAM2Config
from compare.data.policies import VehicleLimits
from compare.data.simulate import PaperScenarioConfig, ScalingConfig
from compare.experiments.stochastic import OccupancyMapperConfig, OccupancySensor
from hybrid.estimators import EstimatorConfig
from hybrid.frontend import DiscretisationConfig
from hybrid.localization import LocalizationConfig
from hybrid.obsmodel import ObsModelOptions
from hybrid.ranging import RangingConfig
from hybrid.validation import Rule

CONFIGS = [EstimatorConfig, DiscretisationConfig, LocalizationConfig, RangingConfig,
           ObsModelOptions, EKFSLAMConfig, FastSLAMConfig, DeadReckoningConfig, GraphConfig,
           ISAM2Config, BatchConfig, PaperScenarioConfig, ScalingConfig, VehicleLimits,
           OccupancySensor, OccupancyMapperConfig]


def _violations(rule: Rule) -> list[object]:
    """Values just outside ``rule`` (each breaks it and nothing else of the field's rule)."""
    out: list[object] = []
    if rule.one_of is not None:
        out.append("__not_an_option__")
    if rule.boolean:
        out.append(1)
    iv = rule.interval
    if iv is not None:
        out.append(math.nan)
        for end, is_open, step in ((iv.lo, iv.lo_open, -1.0), (iv.hi, iv.hi_open, 1.0)):
            if math.isinf(end):
                continue
            if is_open:
                out.append(int(end) if rule.integer and end == int(end) else end)
            else:
                out.append(end + step)
    if rule.integer:
        lo = iv.lo if iv is not None and math.isfinite(iv.lo) else 0.0
        out.append(math.floor(lo) + 1.5)
    return out


def _ruled_fields(cls: type) -> list[tuple[str, Rule]]:
    return [(f.name, f.metadata["rule"]) for f in dataclasses.fields(cls) if "rule" in f.metadata]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_each_declared_rule_rejects_values_just_outside_it(cls):
    fields = _ruled_fields(cls)
    assert fields, f"{cls.__name__} declares no field rules"
    cls()  # the defaults satisfy every rule and every cross-field check
    n_checked = 0
    for name, rule in fields:
        for bad in _violations(rule):
            assert not rule.holds(bad), (name, bad)
            with pytest.raises(ValueError, match=rf"^{cls.__name__}\.{name} must be "):
                cls(**{name: bad})
            n_checked += 1
    assert n_checked >= len(fields)


def test_power_schedule_rules_apply_only_to_the_power_schedule():
    # harmonic steps ignore the power parameters, as before the declarative rules
    assert EstimatorConfig(step_alpha=0.5, step_c=-1.0).step_size == "harmonic"
    for kw, msg in [({"step_alpha": 0.5}, r"step_alpha must be in \(0\.5, 1\], got 0\.5"),
                    ({"step_c": 0.0}, r"step_c must be in \(0, inf\), got 0\.0"),
                    ({"step_n0": -1.0}, r"step_n0 must be in \[0, inf\), got -1\.0"),
                    ({"step_n0": math.inf}, r"step_n0 must be in \[0, inf\)")]:
        with pytest.raises(ValueError, match=r"^EstimatorConfig\." + msg):
            EstimatorConfig(step_size="power", **kw)
    with pytest.raises(ValueError, match="first step size"):
        EstimatorConfig(step_size="power", step_c=2.0, step_n0=0.0)


def test_cross_field_checks_stay_after_the_field_rules():
    with pytest.raises(ValueError, match=r"^RangingConfig\.max_ranges must be >= min_ranges"):
        RangingConfig(min_ranges=5, max_ranges=4)
    with pytest.raises(ValueError, match="map_cell or map_refine"):
        DiscretisationConfig(map_cell=1.0, map_refine=2)
    with pytest.raises(ValueError, match=r"^DiscretisationConfig\.map_cell must be"):
        DiscretisationConfig(map_cell="big")
    with pytest.raises(ValueError, match="p_far <= p_near"):
        OccupancySensor(p_near=0.7, p_far=0.8)
    with pytest.raises(ValueError, match=r"heading_gain \* dt"):
        VehicleLimits(heading_gain=3.0)
    assert DiscretisationConfig(map_cell="auto").map_cell == "auto"
