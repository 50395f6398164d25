"""``splam gate``: the slow variant, the analysis of convergence with and without the gate,
E2 against the printed eq. 13, and the command at a tiny size (issue 9/9, section 1)."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from compare.cli.main import main
from compare.experiments import gate as G
from compare.run.sweep import run_sweep


# ============================================================================ grid
def test_grid_sizes_labels_and_validation():
    specs = G.gate_specs(range(G.DEFAULT_SEEDS))
    # per (variant, K, seed): E1 x {off, 0, 0.1}, E2 x {off, 0}, E2_printed x {0}
    assert len(specs) == G.DEFAULT_SEEDS * 2 * 2 * 6
    assert len({s.run_id for s in specs}) == len(specs)
    full = G.gate_specs([0], full_grid=True)
    assert len(full) == 2 * 2 * 3 * 3
    one = G.gate_specs([3], variants=["slow"], anchors=[1], estimators=["E2"], eps=[0.05])
    assert [s.display for s in one] == ["E2, no gate", "E2, gate eps=0.05"]
    p = one[1].dataset.param_dict
    assert p["sigma_range"] == pytest.approx(2 * G.PAPER_NOISE["sigma_range"])
    assert p["sigma_bearing"] == pytest.approx(math.radians(2.0))
    assert [G.classify(s) for s in one] == [G.GateKey("slow", 1, "E2", None),
                                            G.GateKey("slow", 1, "E2", 0.05)]
    paper = G.gate_specs([0], variants=["paper"], anchors=[3], estimators=["E1"], eps=[0.0])
    assert "sigma_range" not in paper[0].dataset.param_dict  # the paper's own defaults
    assert G.classify(paper[1]) == G.GateKey("paper", 3, "E1", 0.0)
    for bad, match in (({"variants": ["noisy"]}, r"unknown variant 'noisy'; known: paper"),
                       ({"estimators": ["E3"]}, r"unknown estimator 'E3'; known: E1"),
                       ({"eps": [0.5]}, r"gate eps must be in \[0, 0\.5\), got 0\.5"),
                       ({"eps": [-0.1]}, r"gate eps must be in \[0, 0\.5\), got -0\.1"),
                       ({"eps": [0.1, 0.1]}, r"gate eps values given more than once"),
                       ({"eps": [], "gate_off": False}, r"no gate setting: give eps values")):
        with pytest.raises(ValueError, match=match):
            G.gate_specs([0], **bad)


# ============================================================================ analysis
STEPS = np.array([10, 20, 30, 40, 50])
NAN = math.nan


def _record(spec, curves, rejected=0.0):
    p = np.array(curves, dtype=float).T            # (C, L)
    ck = SimpleNamespace(steps=STEPS, p_true=p, rmse=np.linspace(1.0, 0.1, len(STEPS)))
    return SimpleNamespace(spec=spec, ok=True, checkpoints=ck,
                           stats={"gate_rejected_frac": rejected, "a1_violated_frac": 0.4,
                                  "a1_min_diagonal_mean": 0.52})


def _records(off_curves, on_curves):
    specs = G.gate_specs([0, 1], variants=["slow"], anchors=[1], estimators=["E1"],
                         eps=[0.0])
    by = {(s.seed, G.classify(s).eps): s for s in specs}
    return ([_record(by[(seed, None)], off_curves) for seed in (0, 1)]
            + [_record(by[(seed, 0.0)], on_curves, rejected=0.25) for seed in (0, 1)])


def test_convergence_steps_from_hand_made_curves():
    curves = [[NAN, 0.3, 0.6, 0.95, 0.95],     # > 0.5 from 30, > 0.9 from 40
              [0.2, 0.95, 0.4, 0.92, 0.99],    # dips: both from 40
              [0.2, 0.3, 0.3, 0.3, 0.3],       # never
              [NAN, NAN, NAN, NAN, NAN]]       # never seen: left out
    s = G.summarise(_records(curves, curves))
    off = s[G.GateKey("slow", 1, "E1", None)]
    assert off.n_seeds == 2 and off.seeds == (0, 1)
    c5, c9 = off.conv[0.5], off.conv[0.9]
    assert c5.n == 6  # 3 seen landmarks x 2 seeds
    assert sorted(c5.steps.tolist()) == [30, 30, 40, 40, math.inf, math.inf]
    assert sorted(c9.steps.tolist()) == [40, 40, 40, 40, math.inf, math.inf]
    assert c9.median == 40 and c9.converged_frac == pytest.approx(2 / 3)
    assert off.p_final == pytest.approx([(0.95 + 0.99 + 0.3) / 3] * 2)
    assert off.p_curves.shape == (2, 5) and math.isnan(off.p_curves[0, 0]) is False
    assert off.p_curves[0, 0] == pytest.approx(0.2)  # mean over the seen landmarks
    on = s[G.GateKey("slow", 1, "E1", 0.0)]
    assert on.rejected_frac == pytest.approx([0.25, 0.25])


def test_verdict_holds_when_slower_without_the_gate():
    slow = [[0.2, 0.3, 0.6, 0.7, 0.95]] * 3   # > 0.9 only at 50
    fast = [[0.5, 0.95, 0.96, 0.97, 0.99]] * 3  # > 0.9 from 20
    vs = G.verdicts(G.summarise(_records(slow, fast)))
    assert len(vs) == 1
    v = vs[0]
    assert v.converges_off and v.slower_off and v.holds
    assert "holds: without the gate the median step to P(true cell) > 0.9 is 50 against 20 " \
           "with it (gate eps=0)" in v.sentence
    assert "the gate rejected 25% of the updates" in v.sentence
    assert G.headline(vs).endswith("over all 1 (variant, K, estimator) settings it holds "
                                   "for 1.")
    # the other way round: faster without the gate
    v2 = G.verdicts(G.summarise(_records(fast, slow)))[0]
    assert v2.converges_off and not v2.slower_off and not v2.holds
    assert "does not hold (without the gate it is not slower)" in v2.sentence
    # no convergence without the gate
    never = [[0.2, 0.3, 0.6, 0.7, 0.8]] * 3
    v3 = G.verdicts(G.summarise(_records(never, fast)))[0]
    assert not v3.converges_off and not v3.holds
    assert "only 0% of landmark runs end above 0.9" in v3.sentence
    assert "median step to P(true cell) > 0.9 is never against 20" in v3.sentence


def test_section_lists_verdict_table_and_figure(tmp_path):
    slow = [[0.2, 0.3, 0.6, 0.7, 0.95]] * 3
    fast = [[0.5, 0.95, 0.96, 0.97, 0.99]] * 3
    lines = G.gate_section(tmp_path, _records(slow, fast), figures=True)
    text = "\n".join(lines)
    assert "'converges without the gate, but slower' holds" in text
    assert "| slow | 1 | E1 | no gate | 2 |" in text
    assert (tmp_path / "figures" / "gate__slow__K1.png").is_file()
    assert G.gate_section(tmp_path, [], figures=False)[-2].startswith("No successful run")


# ============================================================================ real runs
def _run(tmp_path, specs):
    return run_sweep(specs, tmp_path / "runs", jobs=0, quiet=True)


def test_slow_variant_has_convergence_dynamics(tmp_path):
    """Two seeds, K = 3, E1 with the gate (the defaults), 200 steps: on the slow variant
    the median step to P(true cell) > 0.9 is well after the paper defaults' (about 6
    there, tens to hundreds on the slow variant), while the gate still accepts most
    sightings and the A1 diagonal is lower."""
    specs = G.gate_specs([0, 1], anchors=[3], estimators=["E1"], eps=[0.0], gate_off=False,
                         steps=200)
    res = _run(tmp_path, specs)
    assert all(r.ok for r in res)
    s = G.summarise(res)
    paper, slow = s[G.GateKey("paper", 3, "E1", 0.0)], s[G.GateKey("slow", 3, "E1", 0.0)]
    assert paper.conv[0.9].median <= 20
    assert slow.conv[0.9].median >= 3 * paper.conv[0.9].median + 20
    assert np.all(slow.rejected_frac < 0.5)          # A1 holds for most sightings
    assert np.all(paper.rejected_frac < 0.05)
    assert np.all(slow.a1_diagonal < paper.a1_diagonal - 0.1)


def test_e2_printed_is_biased_against_e2(tmp_path):
    """Eq. 13 as printed settles below one on the true cell; the corrected E2 does not."""
    specs = G.gate_specs([0], variants=["paper"], anchors=[3], estimators=["E2", "E2_printed"],
                         eps=[0.0], gate_off=False, steps=80)
    s = G.summarise(_run(tmp_path, specs))
    e2, printed = s[G.GateKey("paper", 3, "E2", 0.0)], s[G.GateKey("paper", 3, "E2_printed", 0.0)]
    assert e2.p_final[0] > 0.9
    assert printed.p_final[0] < e2.p_final[0] - 0.2
    assert printed.conv[0.9].converged_frac == 0.0
    (line,) = G.printed_bias(s)
    assert "with E2 against" in line and "with E2_printed" in line


# ============================================================================ command
def test_command_tiny_writes_report_and_resumes(tmp_path, capsys):
    out = tmp_path / "g"
    argv = ["gate", "--seeds", "1", "--steps", "12", "--jobs", "0", "--quiet",
            "--variants", "slow", "--anchors", "3", "--estimators", "E1", "E2_printed",
            "--eps", "0", "0.05", "--out", str(out)]
    assert main(argv) == 0
    report = (out / "report.md").read_text()
    assert "### Verdict: converges without the gate, but slower?" in report
    assert "'converges without the gate, but slower'" in report
    assert "E2 (corrected eq. 13) against" not in report  # no E2 in this sweep
    assert (out / "figures" / "gate__slow__K3.png").is_file()
    res = json.loads((out / "results.json").read_text())
    assert {r["spec"]["label"] for r in res["runs"]} >= {"E1, no gate", "E1, gate eps=0",
                                                 "E1, gate eps=0.05", "E2_printed, gate eps=0"}
    assert res["config"]["arguments"]["command"] == "gate"
    before = sorted(p.name for p in (out / "runs").iterdir())
    assert main(argv + ["--resume"]) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == before
    capsys.readouterr()
    assert main(argv[:-2] + ["--seeds", "2", "--out", str(out), "--resume"]) == 2
    assert "--seeds" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["--eps", "0.5"], ["--eps", "x"], ["--anchors", "2"],
                                 ["--estimators", "E9"], ["--variants", "noisy"],
                                 ["--seeds", "0"], ["--steps", "0"]])
def test_command_rejects_bad_arguments(tmp_path, bad, capsys):
    argv = ["gate", "--steps", "5", "--seeds", "1", "--jobs", "0", "--quiet",
            "--out", str(tmp_path / "o"), *bad]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc == 2
    assert not (tmp_path / "o" / "runs").exists()
