"""``python -m compare.cli.lockstep``: per-step CPU times of several methods in one process."""

from __future__ import annotations

import numpy as np
import pytest

from compare.cli.lockstep import lockstep, main
from compare.core.specs import DatasetSpec
from compare.data.scenarios import build_dataset


def test_lockstep_times_every_method_on_the_same_steps():
    spec = DatasetSpec.make("scaling", seed=0, family="coverage", size=30,
                            anchors_known=False)
    ds = build_dataset(spec.source, spec.seed, spec.param_dict, spec.steps)
    res = lockstep(ds, ["dead_reckoning", "ekf_slam"], steps=40)
    assert set(res) == {"dead_reckoning", "ekf_slam"}
    for r in res.values():
        assert r["steps"] == 40 and 0 <= r["full_from"] < 40
        assert r["cpu_median_us"] > 0 and r["wall_median_us"] > 0
        assert np.isfinite(r["cpu_median_full_us"])


def test_lockstep_command_prints_ratios_load_and_threads(capsys):
    assert main(["--family", "coverage", "--size", "30", "--steps", "20", "--param",
                 "anchors_known=false", "--methods", "dead_reckoning", "ekf_slam",
                 "--method-config", "ekf_slam:symmetrize_every=10"]) == 0
    out = capsys.readouterr().out
    assert "load average" in out and "OMP_NUM_THREADS=1" in out
    assert "CPU / dead_reckoning" in out and "ekf_slam" in out


def test_lockstep_command_rejects_an_unknown_config_key():
    with pytest.raises(ValueError, match="nope"):
        main(["--family", "coverage", "--size", "30", "--steps", "5", "--methods",
              "ekf_slam", "--method-config", "ekf_slam:nope=1"])
