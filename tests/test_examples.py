"""The plug-in example ``examples/mymapper.py`` meets the contract and runs through
``splam compare`` as ``examples.mymapper:MyMapper`` (README, "Writing your own mapper")."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compare.core.methods import resolve_method
from compare.data.simulate import PaperScenarioConfig, paper_scenario
from hybrid.checks import check_mapper

ROOT = Path(__file__).parents[1]
TARGET = "examples.mymapper:MyMapper"


@pytest.mark.parametrize("known", [True, False], ids=["known_anchors", "estimated_anchors"])
def test_mymapper_passes_the_contract_checks_and_maps(known):
    cls = resolve_method(TARGET)
    ds = paper_scenario(PaperScenarioConfig(n_anchors=3, anchors_known=known),
                        rng=np.random.default_rng(7)).truncated(60)
    check_mapper(cls, ds)
    m = cls(ds.info)
    for s in ds.steps():
        m.step(s)
    est = m.landmarks()
    assert len(est.ids) >= 3 and not np.isin(est.ids, ds.anchor_ids).any()
    # dead reckoning over 60 steps: every landmark within 0.5 m (measured: 0.05 m)
    assert np.hypot(*(est.mean - ds.true_landmark(est.ids)).T).max() < 0.5


def _splam(args, cwd, pythonpath):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    code = "import sys; from compare.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, check=False, timeout=300)


def test_splam_compare_runs_the_example_from_the_root(tmp_path):
    """The README command at a tiny size, from the repository root with PYTHONPATH set to
    it (as the README says)."""
    out = tmp_path / "out"
    args = ["compare", "--scenario", "paper", "--methods", TARGET, "dead_reckoning",
            "--steps", "20", "--seeds", "1", "--quiet", "--no-figures", "--out", str(out)]
    proc = _splam(args, ROOT, str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    text = json.dumps(results)
    assert "MyMapper" in text
    assert (out / "report.md").exists() and "MyMapper" in (out / "report.md").read_text()


def test_without_the_path_the_module_is_not_found(tmp_path):
    """Run from elsewhere with only the project's packages importable (not its root as a
    path entry for ``examples``): the command names the missing module."""
    site = tmp_path / "site"
    site.mkdir()
    for pkg in ("compare", "hybrid", "baselines"):
        (site / pkg).symlink_to(ROOT / pkg)
    args = ["compare", "--methods", TARGET, "--steps", "5", "--seeds", "1", "--quiet",
            "--no-figures", "--out", str(tmp_path / "out")]
    proc = _splam(args, tmp_path, str(site))
    assert proc.returncode != 0
    assert "No module named 'examples'" in proc.stderr
