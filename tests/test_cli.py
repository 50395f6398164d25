"""The ``splam`` sweep commands' behaviour: exit status, validation before the first run,
strict ``--method-config``, the dataset registry, ``--out`` reuse, ``--resume`` and Ctrl-C.

Sweeps run in this process (``--jobs 0``) on the tiny test dataset so that each
test takes well under a second or two.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest

from compare.cli import harness as cli_harness
from compare.cli import options as cli_options
from compare.cli.main import main
from compare.core.methods import build_config
from compare.core.record import RunRecord
from compare.core.specs import DatasetSpec
from compare.data import scenarios
from compare.data.configs import (
    coerce_config,
    coerce_value,
    config_keys,
    parse_method_configs,
    split_method_config,
)
from compare.data.scenarios import Scenario, build_dataset, check_dataset
from compare.run.sweep import SweepInterrupted, run_sweep
from hybrid.mapper import HybridConfig, HybridMapper
from hybrid.models import compose
from tests.failing_mapper import FailingMapper

TINY = "tests.harness_fixtures:tiny_dataset"
FAILING = "tests.failing_mapper:FailingMapper"
CONF = "tests.test_cli:ConfMapper"
SPLAM = Path(sys.executable).parent / "splam"


# ----------------------------------------------------------------------------- a configurable
# test mapper: one field of every kind the parser handles
@dataclasses.dataclass(frozen=True)
class Inner:
    depth: int = 1
    on: bool = True


@dataclasses.dataclass(frozen=True)
class ConfConfig:
    label: str = ""
    weights: dict[str, float] = dataclasses.field(default_factory=dict)
    flag: bool = False
    pair: tuple[float, float] = (0.0, 0.0)
    mode: typing.Literal["a", "b"] = "a"
    limit: int | None = None
    kernels: int | str = "auto"
    inner: Inner = Inner()


class ConfMapper(FailingMapper):
    """Dead reckoning with a config of every field kind (never fails)."""

    name = "conf"
    config_class = ConfConfig

    def _update(self, step) -> None:
        self._pose = compose(self._pose, step.odometry)


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _tiny(out: Path, *extra) -> list[str]:
    return ["compare", "--scenario", TINY, "--param", "n_steps=12", "--param", "n_landmarks=4",
            "--jobs", "0", "--quiet", "--no-figures", "--out", str(out), *map(str, extra)]


@pytest.fixture
def no_sweep(monkeypatch):
    """Fail the test if a sweep starts (validation must reject the arguments first)."""
    def boom(*a, **k):
        raise AssertionError("run_sweep was called although the arguments are invalid")

    monkeypatch.setattr(cli_harness, "run_sweep", boom)


@pytest.fixture
def captured(monkeypatch):
    """Record the specs a sweep would run, run nothing, report nothing."""
    seen: list = []

    def fake(specs, out, **kw):
        seen.extend(specs)
        return [RunRecord(spec=s, status="ok") for s in specs]

    monkeypatch.setattr(cli_harness, "run_sweep", fake)
    monkeypatch.setattr("compare.cli.harness.write_report", lambda *a, **k: None)
    monkeypatch.setattr("compare.cli.harness.paper_sections", lambda *a, **k: [])
    return seen


# ============================================================================ configs
@pytest.mark.parametrize("item, expected", [
    ("hybrid:estimator.gate=false", ("hybrid", "estimator.gate", "false")),
    ("pkg.mod:Class:radius=2", ("pkg.mod:Class", "radius", "2")),
    ('hybrid:estimator={"gate": false}', ("hybrid", "estimator", '{"gate": false}')),
    ("m:label=a:b=c", ("m", "label", "a:b=c")),
    ('tests.test_cli:ConfMapper:weights={"x:y": 1}',
     ("tests.test_cli:ConfMapper", "weights", '{"x:y": 1}')),
])
def test_split_method_config(item, expected):
    assert split_method_config(item) == expected


@pytest.mark.parametrize("item", ["hybrid", "hybrid:gate", "gate=false", ":gate=1", "hybrid:=1",
                                  "hybrid:estimator..gate=1"])
def test_split_method_config_rejects_malformed(item):
    with pytest.raises(ValueError, match="METHOD:KEY=VALUE|empty part"):
        split_method_config(item)


def test_dotted_keys_reach_nested_dataclasses():
    raw = parse_method_configs(["hybrid:estimator.gate=false", "hybrid:estimator.estimator=E2",
                                "hybrid:discretisation.map_refine=2",
                                "hybrid:discretisation.localization.joint_anchors=none"])
    cfg = coerce_config(HybridMapper, raw["hybrid"])
    assert cfg == {"estimator": {"gate": False, "estimator": "E2"},
                   "discretisation": {"map_refine": 2, "localization": {"joint_anchors": None}}}
    built = build_config(HybridMapper, cfg)
    assert isinstance(built, HybridConfig)
    assert built.estimator.gate is False and built.estimator.estimator == "E2"
    assert built.discretisation.map_refine == 2
    # a JSON object for a nested group is the same as its dotted keys
    assert coerce_config(HybridMapper, {"estimator": '{"gate": false, "estimator": "E2"}'}) == \
        {"estimator": {"gate": False, "estimator": "E2"}}


@pytest.mark.parametrize("value", ["maybe", "1", "yes", "", "False1", "True", "FALSE", " true",
                                   "false "])
def test_boolean_fields_accept_true_false_only(value):
    with pytest.raises(ValueError) as exc:
        coerce_config(HybridMapper, {"estimator.gate": value}, owner="--method-config hybrid")
    msg = str(exc.value)
    assert "estimator.gate" in msg and "true or false" in msg and repr(value) in msg


@pytest.mark.parametrize("value", ["True", "FALSE", " true"])
def test_boolean_spellings_other_than_true_false_are_refused_on_the_command_line(value,
                                                                                  capsys):
    rc = main(["compare", "--scenario", "paper", "--methods", "hybrid", "--steps", "5",
               "--method-config", f"hybrid:estimator.gate={value}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "estimator.gate expects true or false" in err and repr(value) in err
    rc = main(["compare", "--scenario", "paper", "--methods", "hybrid", "--steps", "5",
               "--param", f"anchors_known={value}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "anchors_known expects true or false" in err and repr(value) in err


def test_unknown_key_lists_the_valid_dotted_keys():
    with pytest.raises(ValueError) as exc:
        coerce_config(HybridMapper, {"gate": "false"}, owner="--method-config hybrid")
    msg = str(exc.value)
    assert "unknown key 'gate'" in msg and "did you mean 'estimator.gate'" in msg
    for key in config_keys(HybridConfig):
        assert key in msg
    assert "discretisation.map_refine" in msg and "estimator.gate" in msg


@pytest.mark.parametrize("key, text, expected", [
    ("label", "a:b", "a:b"),
    ("weights", '{"x:y": 1.5}', {"x:y": 1.5}),
    ("flag", "true", True),
    ("flag", "false", False),
    ("pair", "[1, 2.5]", (1.0, 2.5)),
    ("pair", "1,2.5", (1.0, 2.5)),
    ("mode", "b", "b"),
    ("limit", "none", None),
    ("limit", "7", 7),
    ("kernels", "3", 3),
    ("kernels", "auto", "auto"),
    ("inner.depth", "4", 4),
])
def test_values_parsed_by_field_type(key, text, expected):
    cfg = coerce_config(ConfMapper, {key: text})
    got = cfg
    for part in key.split("."):
        got = got[part]
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize("key, text, match", [
    ("pair", "[1, 2, 3]", "expects a list of 2 items"),
    ("pair", "[1, x]", "not valid JSON"),
    ("mode", "c", "one of 'a', 'b'"),
    ("limit", "1.5", "an integer or none"),
    ("inner.depth", "true", "an integer"),
    ("weights", "[1]", "JSON object"),
    ("inner", "3", "group of settings"),
    ("flag.x", "1", "has no field 'x'"),
])
def test_bad_values_name_the_field_and_what_it_takes(key, text, match):
    with pytest.raises(ValueError, match=match) as exc:
        coerce_config(ConfMapper, {key: text}, owner="--method-config conf")
    assert key.split(".")[0] in str(exc.value)


def test_typed_values_are_checked_not_parsed():
    assert coerce_value(bool, True, where="x") is True
    assert coerce_value(float, 3, where="x") == 3.0
    for hint, bad in ((bool, "maybe"), (bool, 1), (int, True), (int, 2.5), (str, 3)):
        with pytest.raises(ValueError, match="x expects"):
            coerce_value(hint, bad, where="x")


def test_method_without_config_dataclass_takes_no_keys():
    assert coerce_config(FailingMapper, {}) == {}
    with pytest.raises(ValueError, match="declares no config dataclass"):
        coerce_config(FailingMapper, {"x": "1"})


# ============================================================================ scenarios
def test_registry_holds_every_dataset_and_builds_like_the_spec():
    assert {"paper", "scaling", "victoria", "plaza1", "plaza2"} <= set(scenarios.SCENARIOS)
    assert scenarios.scenario_names(simulated=True) == ["paper", "scaling"]
    for src, params in (("paper", {"n_anchors": 3, "n_steps": 15}),
                        ("scaling", {"family": "density", "size": 30, "n_steps": 12}),
                        (TINY, {"n_steps": 9})):
        a = build_dataset(src, 4, params, steps=None)
        b = build_dataset(src, 4, params, steps=None)
        np.testing.assert_array_equal(a.meas_z, b.meas_z)
        spec = DatasetSpec.make(src, seed=4, **params)
        ref = build_dataset(spec.source, spec.seed, spec.param_dict, spec.steps)
        np.testing.assert_array_equal(a.meas_z, ref.meas_z)
        np.testing.assert_array_equal(a.true_poses, ref.true_poses)
    assert build_dataset("paper", 0, {}, steps=7).n_steps == 7


@pytest.mark.parametrize("source, params, steps, match", [
    ("paper", {"n_anchorz": 3}, None, r"unknown parameter 'n_anchorz' \(did you mean "
                                      r"'n_anchors'\?\); valid parameters: .*n_steps"),
    ("paper", {"n_anchors": "x"}, None, "n_anchors expects an integer"),
    ("paper", {"n_anchors": 2}, None, r"PaperScenarioConfig.n_anchors must be one of \(1, 3\)"),
    ("paper", {"anchors_known": "maybe"}, None, "true or false"),
    ("paper", {}, 0, "at least 1"),
    ("paper", {}, -3, "at least 1"),
    ("paper", {"n_steps": 0}, None, "n_steps"),
    ("scaling", {"size": 10}, None, "needs parameter.*family"),
    ("scaling", {"family": "nope", "size": 10}, None, "family expects one of"),
    ("scaling", {"family": "density", "size": 0}, None, "size"),
    ("victoria", {"cell_sise": 2.0}, None, "did you mean 'cell_size'"),
    ("plaza1", {"calibrate_ranges": "maybe"}, None, "calibrate_ranges expects true or false"),
    ("moon", {}, None, "unknown scenario 'moon'.*paper, scaling, victoria"),
    ("missing/file.npz", {}, None, "not found"),
    (TINY, {"n_stepz": 3}, None, "did you mean 'n_steps'"),
    ("tests.harness_fixtures:nope", {}, None, "cannot be imported"),
])
def test_check_dataset_names_the_bad_key(source, params, steps, match):
    with pytest.raises(ValueError, match=match):
        check_dataset(source, params, steps)


def test_check_dataset_builds_no_data(monkeypatch):
    def never(*a, **k):
        raise AssertionError("check_dataset built data")

    # the builders as compare.data.scenarios calls them
    for name in ("paper_scenario", "scaling_scenario", "victoria_park", "plaza"):
        monkeypatch.setattr(scenarios, name, never)
    check_dataset("paper", {"n_anchors": 3}, 10)
    check_dataset("scaling", {"family": "density", "size": 100000, "n_steps": 10})
    check_dataset("victoria", {"n_anchors": 4})
    check_dataset("plaza2", {"calibrate_ranges": True})


def test_check_dataset_refuses_more_steps_than_the_data_has(tmp_path):
    from compare.data.io import save_dataset

    path = save_dataset(build_dataset("paper", 0, {"n_steps": 20}), tmp_path / "p.npz")
    check_dataset(str(path), {}, 20)
    with pytest.raises(ValueError, match=r"--steps 21 is more than the 20 steps of dataset"):
        check_dataset(str(path), {}, 21)
    with pytest.raises(ValueError, match=r"--steps 5000 is more than the 4090 steps of "
                                         r"dataset 'plaza2'"):
        check_dataset("plaza2", {}, 5000)
    check_dataset("plaza2", {}, 4090)


def test_a_registered_scenario_is_usable_by_name(tmp_path, capsys, monkeypatch):
    """Adding a dataset touches one place: the registry entry."""
    from tests.harness_fixtures import tiny_dataset

    sc = Scenario("tiny", "test data", lambda rng, p: tiny_dataset(rng, **p),
                  lambda: {"n_steps": int, "n_landmarks": int}, steps_param="n_steps")
    monkeypatch.setitem(scenarios.SCENARIOS, "tiny", sc)
    rc, out, err = _run(["compare", "--scenario", "tiny", "--steps", 10, "--param",
                         "n_landmarks=3", "--methods", "dead_reckoning", "--jobs", 0, "--quiet",
                         "--no-figures", "--out", tmp_path / "o"], capsys)
    assert rc == 0, err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["runs"][0]["spec"]["dataset"] == {"source": "tiny", "seed": 0, "steps": None,
                                                 "params": {"n_landmarks": 3, "n_steps": 10}}
    rc, _, err = _run(["compare", "--scenario", "tiny", "--param", "n_landmarks=many",
                       "--out", tmp_path / "p"], capsys)
    assert rc == 2 and "n_landmarks expects an integer" in err


# ============================================================================ exit status
@pytest.mark.parametrize("command", [[], ["compare"], ["scale"], ["paper"], ["main"]])
def test_help_documents_the_exit_status(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "exit status:" in text
    for code, words in ((0, "every run succeeded"), (1, "failed, timed out or were skipped"),
                        (2, "usage or validation error"), (130, "interrupted"),
                        (143, "terminated (SIGTERM)")):
        assert any(line.split()[:1] == [str(code)] and words in line
                   for line in text.splitlines()), (code, text)


def test_exit_status_from_run_statuses():
    def rs(*statuses):
        return [RunRecord(spec=None, status=s) for s in statuses]  # type: ignore[arg-type]

    assert cli_harness.exit_status(rs("ok", "ok")) == 0
    assert cli_harness.exit_status([]) == 0
    for bad in ("failed", "skipped", "timeout"):
        assert cli_harness.exit_status(rs("ok", bad)) == 1, bad
    # where a sweep sets budgets on purpose, only a failed run is a failure
    for stopped in ("skipped", "timeout"):
        assert cli_harness.exit_status(rs("ok", stopped), budget_stops_ok=True) == 0, stopped
    assert cli_harness.exit_status(rs("timeout", "failed"), budget_stops_ok=True) == 1


def test_exit_status_1_when_a_run_fails_0_when_all_succeed(tmp_path, capsys):
    rc, out, _ = _run(_tiny(tmp_path / "f", "--methods", "dead_reckoning", FAILING), capsys)
    assert rc == 1
    assert "1 run(s) failed, timed out or were skipped (exit status 1)" in out
    rc, _, _ = _run(_tiny(tmp_path / "ok", "--methods", "dead_reckoning"), capsys)
    assert rc == 0


def test_exit_status_1_when_the_budget_stops_runs(tmp_path, capsys):
    # a budget no run can meet: the runs are stopped (timeout) or skipped, never ok
    rc, _, err = _run(["scale", "--family", "density", "--sizes", 20, 30, 40, "--steps", 5,
                       "--methods", "dead_reckoning", "--budget", "1e-9", "--jobs", 0,
                       "--quiet", "--no-figures", "--out", tmp_path / "s"], capsys)
    res = json.loads((tmp_path / "s" / "results.json").read_text())
    statuses = [r["status"] for r in res["runs"]]
    assert "ok" not in statuses and set(statuses) <= {"skipped", "timeout"}, statuses
    assert rc == 1, err


# ============================================================================ validation
@pytest.mark.parametrize("extra, match", [
    (["--methods", "dead_reckonin"], "unknown method 'dead_reckonin'"),
    (["--methods", "nopkg.nomod:Cls"], "cannot use 'nopkg.nomod:Cls'"),
    (["--methods", "dead_reckoning", "dead_reckoning"], "more than once"),
    (["--methods", "hybrid", "--method-config", "hybrid:gate=false"],
     "unknown key 'gate' .*valid keys: .*estimator.gate"),
    (["--methods", "hybrid", "--method-config", "hybrid:estimator.gate=maybe"],
     "estimator.gate expects true or false, got 'maybe'"),
    (["--methods", "hybrid", "--method-config", "hybrid:estimator.estimator=E9"],
     "estimator must be one of"),
    (["--methods", "hybrid", "--method-config", "hybrid:discretisation.map_refine=0"],
     r"DiscretisationConfig.map_refine must be an integer in \[1, inf\)"),
    (["--methods", "dead_reckoning", "--method-config", "hybrid:estimator.gate=false"],
     "not among the methods"),
    (["--methods", "dead_reckoning", "--method-config", "hybrid"], "METHOD:KEY=VALUE"),
    (["--methods", "dead_reckoning", "--param", "n_stepz=3"], "unknown parameter 'n_stepz'"),
    (["--methods", "dead_reckoning", "--param", "n_landmarks=x"], "n_landmarks expects"),
    (["--methods", "dead_reckoning", "--param", "noequals"], "KEY=VALUE"),
    (["--methods", "dead_reckoning", "--anchors", "2"], "--anchors only applies"),
    (["--methods", "dead_reckoning", "--retry-failed"], "--retry-failed needs --resume"),
    (["--methods", "dead_reckoning", "--resume", "--force"], "exclude each other"),
])
def test_compare_validates_before_the_first_run(tmp_path, capsys, no_sweep, extra, match):
    import re

    out = tmp_path / "never"
    rc, _, err = _run(_tiny(out, *extra), capsys)
    assert rc == 2, err
    assert err.startswith("splam compare: error:") and re.search(match, err), err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("argv, match", [
    (["compare", "--scenario", "moon"], "unknown scenario 'moon'"),
    (["compare", "--scenario", "victoria", "--anchors", "3", "--param", "n_anchors=3"],
     "conflicts with --anchors"),
    (["compare", "--scenario", "paper", "--steps", "5", "--param", "n_steps=5"],
     "conflicts with --steps"),
    (["compare", "--scenario", "paper", "--anchors", "2"],
     r"PaperScenarioConfig.n_anchors must be one of \(1, 3\)"),
    (["compare", "--scenario", "plaza1", "--param", "calibrate_ranges=maybe"],
     "calibrate_ranges expects true or false"),
    (["scale", "--family", "density", "--sizes", "10", "--param", "size=3"],
     "conflicts with --sizes"),
    (["scale", "--family", "density", "--sizes", "10", "--param", "sidee=3"],
     "did you mean 'side'"),
    (["scale", "--family", "density", "--sizes", "10", "--methods", "hybrid",
      "--method-config", "hybrid:estimator.gate=maybe"], "true or false"),
    (["paper", "--anchors", "2"], r"PaperScenarioConfig.n_anchors must be one of \(1, 3\)"),
    (["paper", "--baselines", "nope"], "unknown method 'nope'"),
    (["main", "--methods", "nope"], "unknown method 'nope'"),
    (["scale", "--family", "coverage", "--sizes", "100", "300", "100"],
     "--sizes: 100 given more than once"),
    (["scale", "--family", "coverage", "--sizes", "100", "--methods", "hybrid_online",
      "--dial", "2", "2.0"], "--dial: 2 given more than once"),
    (["compare", "--scenario", "paper", "--anchors", "3", "3"],
     "--anchors: 3 given more than once"),
    (["paper", "--anchors", "1", "1"], "--anchors: 1 given more than once"),
    (["anchors", "--scenario", "victoria", "--counts", "4", "8", "4"],
     "--counts: 4 given more than once"),
    (["compare", "--scenario", "plaza2", "--steps", "100000"],
     "--steps 100000 is more than the 4090 steps of dataset 'plaza2': give --steps 4090"),
    (["anchors", "--scenario", "victoria", "--steps", "7000"],
     "--steps 7000 is more than the 6968 steps of dataset 'victoria'"),
])
def test_every_command_validates_before_the_first_run(tmp_path, capsys, no_sweep, argv, match):
    import re

    out = tmp_path / "never"
    rc, _, err = _run([*argv, "--out", out], capsys)
    assert rc == 2 and re.search(match, err), err
    assert not out.exists()


@pytest.mark.parametrize("argv, option", [
    (["compare", "--steps", "0"], "--steps"),
    (["compare", "--steps", "-5"], "--steps"),
    (["compare", "--steps", "ten"], "--steps"),
    (["compare", "--seeds", "0"], "--seeds"),
    (["compare", "--seed-base", "-1"], "--seed-base"),
    (["compare", "--jobs", "-1"], "--jobs"),
    (["compare", "--record-every", "0"], "--record-every"),
    (["compare", "--anchors", "0"], "--anchors"),
    (["compare", "--scheduler", "HOST:8786"], "--scheduler"),
    (["scale", "--family", "density", "--sizes", "0"], "--sizes"),
    (["scale", "--family", "density", "--sizes", "10", "--budget", "0"], "--budget"),
    (["scale", "--family", "density", "--sizes", "10", "--budget", "-1"], "--budget"),
    (["scale", "--family", "density", "--sizes", "10", "--budget", "nan"], "--budget"),
    (["scale", "--family", "domain", "--sizes", "10"], "--family"),
    (["paper", "--steps", "0"], "--steps"),
    (["paper", "--seeds", "0"], "--seeds"),
    (["main", "--jobs", "-2"], "--jobs"),
])
def test_numeric_arguments_are_range_checked(capsys, no_sweep, argv, option):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "Traceback" not in err


def test_method_config_reaches_the_specs(tmp_path, capsys, captured):
    rc, _, err = _run(_tiny(tmp_path / "o", "--methods", "hybrid", CONF, "dead_reckoning",
                            "--method-config", "hybrid:estimator.gate=false",
                            "--method-config", "hybrid:estimator.estimator=E2",
                            "--method-config", "hybrid:discretisation.map_refine=2",
                            "--method-config", f"{CONF}:label=a:b",
                            "--method-config", f'{CONF}:weights={{"x:y": 1.5}}',
                            "--method-config", f"{CONF}:pair=[1, 2]",
                            "--method-config", f"{CONF}:inner.on=false"), capsys)
    assert rc == 0, err
    by_method = {s.method: dict(s.config) for s in captured}
    assert by_method["hybrid"] == {"estimator": {"gate": False, "estimator": "E2"},
                                   "discretisation": {"map_refine": 2}}
    assert by_method["dead_reckoning"] == {}
    built = build_config(ConfMapper, by_method[CONF])
    assert built == ConfConfig(label="a:b", weights={"x:y": 1.5}, pair=(1.0, 2.0),
                               inner=Inner(on=False))


def test_stochastic_method_config_takes_method_key_value(tmp_path, capsys, captured,
                                                         monkeypatch):
    from compare.experiments import stochastic as S

    monkeypatch.setattr(S, "stochastic_section", lambda *a, **k: [])
    rc, _, err = _run(["stochastic", "--seeds", 1, "--steps", 30, "--jobs", 0, "--quiet",
                       "--no-figures", "--methods", "E1", "E2", "logodds",
                       "--method-config", "E2:gate=false", "--method-config", "n_bins=11",
                       "--method-config", "logodds:l_max=3.5", "--out", tmp_path / "s"],
                      capsys)
    assert rc == 0, err
    by_label = {s.label: dict(s.config) for s in captured}
    assert by_label["E1"]["n_bins"] == 11 and "gate" not in by_label["E1"]
    assert by_label["E2"]["gate"] is False and by_label["E2"]["n_bins"] == 11
    assert by_label["log-odds"]["l_max"] == 3.5 and by_label["log-odds"]["method"] == "logodds"


@pytest.mark.parametrize("item, match", [
    ("bayes:gate=false", r"method 'bayes' is not among the methods of this experiment "
                         r"\(E1, E2\); the form is METHOD:KEY=VALUE"),
    ("E2:gate=True", "gate expects true or false, got 'True'"),
    ("E2:gaet=false", "did you mean 'gate'"),
    ("E2:", "METHOD:KEY=VALUE"),
])
def test_stochastic_method_config_errors(tmp_path, capsys, no_sweep, item, match):
    rc, _, err = _run(["stochastic", "--seeds", 1, "--steps", 30, "--methods", "E1", "E2",
                       "--method-config", item, "--out", tmp_path / "s"], capsys)
    assert rc == 2 and re.search(match, err), err
    assert not (tmp_path / "s").exists()


def test_scale_and_paper_specs(tmp_path, capsys, captured):
    rc, _, err = _run(["scale", "--family", "density", "--sizes", 30, 10, "--steps", 8,
                       "--param", "side=20", "--methods", "dead_reckoning", "--seeds", 2,
                       "--out", tmp_path / "s"], capsys)
    assert rc == 0, err
    assert [(s.dataset.size, s.dataset.seed) for s in captured] == [(10, 0), (10, 1), (30, 0),
                                                                    (30, 1)]
    assert captured[0].dataset.param_dict["side"] == 20.0
    captured.clear()
    rc, _, err = _run(["paper", "--steps", 9, "--anchors", 3, "--out", tmp_path / "p"], capsys)
    assert rc == 0, err
    assert [dict(s.config)["estimator"]["gate"] for s in captured] == [False, True]
    # the definitions live in compare.experiments.comparison; the old import path still works
    from compare.experiments import comparison as experiments
    from compare.experiments.comparison import compare_specs, paper_specs

    assert compare_specs is experiments.compare_specs and paper_specs is experiments.paper_specs


def test_main_job_parts_and_its_results_folder(tmp_path, capsys, captured):
    out = tmp_path / "m"
    rc, printed, err = _run(["main", "--quick", "--methods", "dead_reckoning", "--out", out],
                            capsys)
    assert rc == 0, err
    assert {s.dataset.source for s in captured} == {"paper", "scaling"}
    assert str(out / "compare" / "report.md") in printed
    # a main job folder that is not empty needs --resume or --force as well
    (out / "compare").mkdir(parents=True)
    (out / "compare" / "results.json").write_text("{}")
    rc, _, err = _run(["main", "--quick", "--methods", "dead_reckoning", "--out", out], capsys)
    assert rc == 2 and "--resume" in err and "--force" in err


# ============================================================================ --out and --resume
def test_a_non_empty_out_needs_resume_or_force(tmp_path, capsys):
    out = tmp_path / "o"
    # --resume on a folder that does not exist yet simply starts
    assert _run(_tiny(out, "--methods", "dead_reckoning", "--resume"), capsys)[0] == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    # the same folder again, without --resume: refused, nothing touched
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--steps", 5), capsys)
    assert rc == 2 and "--resume" in err and "--force" in err and "1 run(s)" in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == before
    # a folder with anything in it is refused too
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    rc, _, err = _run(_tiny(other, "--methods", "dead_reckoning"), capsys)
    assert rc == 2 and "not empty" in err
    # --force deletes the earlier results (only those) and starts again
    rc, _, err = _run(_tiny(out, "--methods", FAILING, "--force"), capsys)
    assert rc == 1, err
    runs = list((out / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("FailingMapper")
    res = json.loads((out / "results.json").read_text())
    assert [r["spec"]["method"] for r in res["runs"]] == [FAILING]
    assert _run(_tiny(other, "--methods", "dead_reckoning", "--force"), capsys)[0] == 0
    assert (other / "notes.txt").read_text() == "mine"


def test_resume_runs_only_what_is_missing_and_only_with_the_same_arguments(tmp_path, capsys):
    out = tmp_path / "o"
    argv = _tiny(out, "--methods", "dead_reckoning", CONF, "--seeds", 2)
    assert _run(argv, capsys)[0] == 0
    runs = sorted((out / "runs").iterdir())
    assert len(runs) == 4
    victim = runs[0]
    victim.unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in runs[1:]}
    # options that do not define the runs (--quiet, --no-figures, --jobs ...) may change
    changed = [a for a in argv if a not in ("--quiet", "--no-figures")]
    rc, _, err = _run([*changed, "--no-figures", "--resume"], capsys)
    assert rc == 0, err
    assert victim.is_file()
    assert {p.name: p.stat().st_mtime_ns for p in runs[1:]} == kept
    # ... the ones that do may not
    rc, _, err = _run([*argv, "--seeds", "3", "--resume"], capsys)
    assert rc == 2 and "--seeds: 2 in the folder, 3 now" in err, err
    assert {p.name: p.stat().st_mtime_ns for p in runs[1:]} == kept


@pytest.mark.parametrize("change", [
    {"--steps": ["5"]},
    {"--seeds": ["3"]},
    {"--param": ["n_landmarks=4", "n_steps=13"]},
    {"--methods": ["dead_reckoning"]},
    {"--method-config": [f"{CONF}:flag=true"]},
])
def test_resume_with_different_arguments_says_what_differs(tmp_path, capsys, monkeypatch,
                                                           change):
    out = tmp_path / "o"
    opts = {"--param": ["n_landmarks=4", "n_steps=12"], "--methods": ["dead_reckoning", CONF]}

    def argv(o):
        a = ["compare", "--scenario", TINY, "--jobs", "0", "--quiet", "--no-figures", "--out",
             str(out)]
        for flag, values in o.items():
            if flag in ("--param", "--method-config"):
                for v in values:
                    a += [flag, v]
            else:
                a += [flag, *values]
        return a

    assert _run(argv(opts), capsys)[0] == 0
    monkeypatch.setattr(cli_harness, "run_sweep", lambda *a, **k: pytest.fail("ran"))
    rc, _, err = _run([*argv({**opts, **change}), "--resume"], capsys)
    assert rc == 2 and "the arguments differ" in err, err
    flag = next(iter(change))
    assert f"{flag}:" in err and "in the folder" in err and "now" in err, err


def test_resume_of_another_command_or_an_old_folder_is_refused(tmp_path, capsys, no_sweep):
    from compare.core.record import SCHEMA_VERSION

    # results of an older splam: runs as JSON files and an older (or no) schema version
    for name, meta in (("old", {"schema_version": SCHEMA_VERSION - 1, "config": {}}),
                       ("none", {"config": {"command": "splam compare"}})):
        out = tmp_path / name
        (out / "runs").mkdir(parents=True)
        (out / "runs" / "dead_reckoning__x.json").write_text("{}")
        (out / "results.json").write_text(json.dumps(meta))
        rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--resume"), capsys)
        assert rc == 2 and "schema version" in err and "--force" in err, err
        assert "Traceback" not in err
    # runs but no results.json: the arguments are unknown
    out = tmp_path / "bare"
    (out / "runs").mkdir(parents=True)
    (out / "runs" / "x.npz").write_bytes(b"")
    rc, _, err = _run(_tiny(out, "--methods", "dead_reckoning", "--resume"), capsys)
    assert rc == 2 and "no results.json" in err
    # a compare folder resumed as a scale sweep
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({
        "schema_version": SCHEMA_VERSION, "config": {"arguments": {"command": "compare"}}}))
    rc, _, err = _run(["scale", "--family", "density", "--sizes", "10", "--out", out,
                       "--resume"], capsys)
    assert rc == 2 and "'splam compare' sweep" in err


# ============================================================================ Ctrl-C
@pytest.mark.parametrize("plain", [False, True])
def test_interrupt_keeps_finished_runs_writes_the_report_and_prints_resume(
        tmp_path, capsys, monkeypatch, plain):
    real = run_sweep

    def interrupted(specs, out, **kw):
        done = real(specs[:1], out, **kw)  # the first run finishes, then Ctrl-C
        if plain:
            raise KeyboardInterrupt
        raise SweepInterrupted(done, Path(out))

    monkeypatch.setattr(cli_harness, "run_sweep", interrupted)
    out = tmp_path / "o"
    rc, stdout, err = _run(_tiny(out, "--methods", "dead_reckoning", CONF), capsys)
    assert rc == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "interrupted: 1 of 2 run(s) finished and kept" in lines[0]
    assert str(out / "report.md") in lines[0]
    report = (out / "report.md").read_text()
    assert "interrupted" in report.splitlines()[0]
    first = next((out / "runs").iterdir())
    mtime = first.stat().st_mtime_ns
    # the printed command continues the sweep: only the missing run is executed
    cmd = shlex.split(lines[0].split("continue with: ", 1)[1])
    assert cmd[0] == "splam" and "--resume" in cmd and str(out) in cmd
    monkeypatch.setattr(cli_harness, "run_sweep", real)
    rc, _, err = _run(cmd[1:], capsys)
    assert rc == 0, err
    assert len(list((out / "runs").iterdir())) == 2 and first.stat().st_mtime_ns == mtime


def test_ctrl_c_on_the_console_script(tmp_path):
    """A real SIGINT: one line on stderr, exit status 130, the finished runs kept."""
    out = tmp_path / "o"
    argv = [str(SPLAM), "compare", "--scenario", TINY, "--param", "n_steps=4000", "--param",
            "n_landmarks=30", "--methods", "dead_reckoning", "isam2", "ekf_slam", "--seeds", "3",
            "--jobs", "0", "--quiet", "--no-figures", "--out", str(out)]
    root = Path(__file__).parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=root, env=env, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        runs = out / "runs"
        while proc.poll() is None and not (runs.is_dir() and any(runs.glob("*.npz"))):
            try:
                proc.wait(timeout=0.05)
            except subprocess.TimeoutExpired:
                pass
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        stdout, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert len(err.strip().splitlines()) == 1, err
    assert "interrupted:" in line and "continue with: splam compare" in line and "--resume" in line
    assert any(runs.glob("*.npz"))


def test_reference_run_added_on_data_without_ground_truth():
    """Victoria Park has no ground truth: a comparison without batch gets a reference run
    (batch LM from iSAM2); with batch among the methods nothing is added."""
    from compare.experiments.comparison import REFERENCE_LABEL, compare_specs

    specs = compare_specs("victoria", ["isam2", "hybrid"], [0])
    refs = [s for s in specs if s.method == "batch"]
    assert len(specs) == 3 and len(refs) == 1
    assert refs[0].display == REFERENCE_LABEL and dict(refs[0].config)["init"] == "isam2"
    assert [s.method for s in compare_specs("victoria", ["isam2", "batch"], [0])] == \
        ["isam2", "batch"]
    assert all(s.method != "batch" for s in compare_specs("plaza1", ["isam2"], [0]))


def test_summary_table_never_cuts_labels():
    import io

    from compare.cli.harness import print_summary
    from compare.core.record import RunRecord
    from compare.core.specs import DatasetSpec, RunSpec

    label = "a rather long method label that used to be cut at 22 characters"
    ds = DatasetSpec.make("scaling", family="coverage", size=1000, n_anchors=4,
                          sigma_range=0.3)
    recs = [RunRecord(spec=RunSpec("dead_reckoning", ds, label=label),
                      metrics={"lm_rmse": 0.5, "has_truth": 1.0})]
    buf = io.StringIO()
    print_summary(recs, Path("out"), stream=buf)
    text = buf.getvalue()
    assert label in text and ds.label() in text and "lm RMSE (m)" in text


def test_anchors_needs_a_loader_with_anchor_ids(tmp_path, capsys):
    rc, _, err = _run(["anchors", "--scenario", "plaza1", "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "takes no anchor_ids" in err
    assert not (tmp_path / "o").exists()
    rc, _, err = _run(["anchors", "--methods", "no_such", "--out", tmp_path / "o"], capsys)
    assert rc == 2 and "no_such" in err and not (tmp_path / "o").exists()


def test_anchors_sweep_report(tmp_path, capsys):
    """A short prefix: the reference converges, K = 2 and 3 anchors from its map, one row
    per K and method in the report's anchor table."""
    out = tmp_path / "a"
    rc, printed, err = _run(["anchors", "--counts", "2", "3", "--steps", "250",
                             "--min-sightings", "2", "--methods", "ekf_slam", "isam2",
                             "--jobs", "0", "--quiet", "--no-figures", "--out", out], capsys)
    assert rc == 0, err
    text = (out / "sweep" / "report.md").read_text()
    assert "## Accuracy against the number of a-priori anchors" in text
    rows = [ln for ln in text.splitlines() if re.match(r"\| [23] \| \d+ \|", ln)]
    assert len(rows) == 4 and all("| ok |" in ln for ln in rows)
    assert "Reference: `reference (batch LM from iSAM2)`" in text


# ============================================================================ budgets and main
def test_method_budget_stops_one_method_and_the_report_says_so(tmp_path, capsys):
    # a budget only the hybrid is held to: dead reckoning finishes every size, the hybrid
    # stops after its first step at the smallest size and is skipped at the larger one
    out = tmp_path / "s"
    rc, _, err = _run(["scale", "--family", "density", "--sizes", 20, 30, "--steps", 5,
                       "--methods", "dead_reckoning", "hybrid", "--budget", "1e-9",
                       "--method-budget", "dead_reckoning=1000", "--jobs", 0, "--quiet",
                       "--out", out], capsys)
    assert rc == 1, err
    res = json.loads((out / "results.json").read_text())
    status = {(r["method"], r["dataset"]): r["status"] for r in res["runs"]}
    by = {(m, "30" in d): s for (m, d), s in status.items()}
    assert by == {("dead_reckoning", False): "ok", ("dead_reckoning", True): "ok",
                  ("hybrid", False): "timeout", ("hybrid", True): "skipped"}, status
    assert res["config"]["method_budget"] == {"dead_reckoning": 1000.0}
    report = (out / "report.md").read_text()
    assert "## Stopped by the time budget" in report
    assert "- hybrid on family `density`: stopped by the budget from M = 20 (timed out at " \
           "M = 20; skipped at M = 30)." in report
    assert "| hybrid | scaling(density, 20, n_steps=5) | 0 | timeout | 1/5 |" in report
    assert "## Failed runs" not in report  # the budget stopping a run is not a failure
    # the per-size table names the steps the per-step time is taken over
    assert "map-full window (steps)" in report
    assert re.search(r"\| dead_reckoning \| 20 \| 1/1 \| [^|]+ \| [^|]+ \| \d+-5 of 5 "
                     r"\(\d+%\) \|", report), report
    assert (out / "figures" / "scaling__density.png").is_file()


@pytest.mark.parametrize("item, match", [
    ("hybrid", "expects METHOD=SECONDS"), ("=5", "expects METHOD=SECONDS"),
    ("isam2=5", "'isam2' is not among the methods"), ("hybrid=0", "a finite number > 0"),
    ("hybrid=inf", "a finite number > 0")])
def test_method_budget_validation(item, match):
    with pytest.raises(ValueError, match=match):
        cli_options.method_budgets([item], ["hybrid", "dead_reckoning"])
    with pytest.raises(ValueError, match="more than once"):
        cli_options.method_budgets(["hybrid=1", "hybrid=2"], ["hybrid"])


def test_main_scale_part_spans_100_to_10000_with_the_four_methods(monkeypatch, tmp_path,
                                                                  capsys):
    from compare.experiments.comparison import MAIN_SCALE, MAIN_SCALE_JOINT

    calls: list = []

    def fake(specs, out, **kw):
        calls.append((list(specs), kw))
        return [RunRecord(spec=s, status="ok") for s in specs]

    monkeypatch.setattr(cli_harness, "run_sweep", fake)
    monkeypatch.setattr("compare.cli.harness.write_report", lambda *a, **k: None)
    rc, _, err = _run(["main", "--out", tmp_path / "m", "--quiet"], capsys)
    assert rc == 0, err
    (cmp_specs, _), (scale_specs, kw), (joint_specs, kw_joint) = calls
    # the joint-anchor part: the coverage family with the anchors estimated jointly
    assert {s.method for s in joint_specs} == set(MAIN_SCALE_JOINT["methods"])
    assert {dict(s.dataset.params).get("anchors_known") for s in joint_specs} == {False}
    assert {s.dataset.family for s in joint_specs} == {"coverage"}
    assert kw_joint["budget"] == MAIN_SCALE_JOINT["budget"]
    sizes = sorted({s.dataset.size for s in scale_specs})
    assert sizes[0] == 100 and sizes[-1] >= 10_000
    assert {s.dataset.family for s in scale_specs} == {"coverage"}
    assert {s.method for s in scale_specs} == {"hybrid", "ekf_slam", "isam2", "fastslam"}
    assert {s.method for s in scale_specs} <= {s.method for s in cmp_specs}
    assert kw["budget"] == MAIN_SCALE["budget"]
    assert kw["method_budgets"] == {"hybrid": MAIN_SCALE["method_budgets"]["hybrid"]}
    # every baseline gets the common budget, the hybrid a larger one
    assert kw["method_budgets"]["hybrid"] > kw["budget"]
    # with --methods the scaling part runs exactly those
    calls.clear()
    rc, _, err = _run(["main", "--quick", "--methods", "dead_reckoning", "--out",
                       tmp_path / "q", "--quiet"], capsys)
    assert rc == 0, err
    assert {s.method for s in calls[1][0]} == {"dead_reckoning"}
    assert {s.method for s in calls[2][0]} == {"dead_reckoning"}
    assert calls[1][1]["method_budgets"] == {}


@pytest.mark.parametrize("scale_status, expect", [("timeout", 0), ("skipped", 0), ("failed", 1)])
def test_main_job_plans_for_its_budget_stops_but_not_for_failures(monkeypatch, tmp_path,
                                                                  capsys, scale_status, expect):
    # `make main` must not report an error because the scaling part's budgets stopped the
    # baselines at the sizes they cannot reach; a failed run still makes the exit status 1
    def fake(specs, out, **kw):
        status = scale_status if kw.get("budget") is not None else "ok"
        return [RunRecord(spec=s, status=status if s.method != "hybrid" else "ok")
                for s in specs]

    monkeypatch.setattr(cli_harness, "run_sweep", fake)
    monkeypatch.setattr("compare.cli.harness.write_report", lambda *a, **k: None)
    rc, out, err = _run(["main", "--out", tmp_path / "m", "--quiet"], capsys)
    assert rc == expect, (out, err)
    if expect == 0:
        assert "stopped by the time budget, as this sweep plans" in out
    else:
        assert "run(s) failed (exit status 1)" in out

