"""``splam simulate`` and ``splam dataset info``, in process and through the console script."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compare.cli.data import format_info
from compare.cli.main import main
from compare.data import simulate as sim
from compare.data.datasets import describe
from compare.data.io import load_dataset
from hybrid.data import Dataset

SPLAM = Path(sys.executable).parent / "splam"

#: expected ``dataset info`` lines of the real datasets
REAL = {
    "victoria": {"poses": "6969", "steps": "6968", "sightings": "3640", "landmarks": "151",
                 "landmarks_measured": "151", "ground_truth": "no", "duration_s": "nan",
                 "sensor": "range_bearing", "sightings_per_step_max": "2"},
    "plaza1": {"poses": "9658", "steps": "9657", "sightings": "3529", "landmarks": "4",
               "ground_truth": "yes", "sensor": "range_only", "anchors": "4"},
    "plaza2": {"poses": "4091", "steps": "4090", "sightings": "1816", "landmarks": "4",
               "ground_truth": "yes", "sensor": "range_only", "anchors": "4"},
}


def _parse(out: str) -> dict[str, str]:
    return dict(line.split(": ", 1) for line in out.strip().splitlines())


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _assert_same(a: Dataset, b: Dataset) -> None:
    for f in ("odometry", "odometry_cov", "meas_offsets", "meas_ids", "meas_z", "meas_cov",
              "landmark_ids", "anchor_ids", "times", "true_poses", "true_landmarks",
              "initial_pose", "initial_cov"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.domain == b.domain and a.sensor == b.sensor


# ----------------------------------------------------------------------------- simulate
def test_simulate_paper_bit_identical_to_library(tmp_path, capsys):
    out = tmp_path / "paper.npz"
    rc, text, _ = _run(["simulate", "--scenario", "paper", "--seed", 3, "--steps", 50, "-o",
                        out], capsys)
    assert rc == 0
    ds = load_dataset(out)
    assert ds.n_steps == 50
    assert text.strip().startswith(f"wrote {out}: ")
    assert f"51 poses, 50 steps, 13 landmarks, {ds.n_measurements} sightings, 1 anchors" in text
    ref = sim.paper_scenario(sim.PaperScenarioConfig(n_steps=50), rng=np.random.default_rng(3))
    _assert_same(ds, ref)
    # the same seed again: the same file contents; another seed: different noise
    again = tmp_path / "again.npz"
    assert _run(["simulate", "--scenario", "paper", "--seed", 3, "--steps", 50, "-o", again],
                capsys)[0] == 0
    _assert_same(load_dataset(again), ds)
    other = tmp_path / "other.npz"
    _run(["simulate", "--scenario", "paper", "--seed", 4, "--steps", 50, "-o", other], capsys)
    assert not np.array_equal(load_dataset(other).meas_z, ds.meas_z)


def test_simulate_paper_defaults_and_anchors(tmp_path, capsys):
    out = tmp_path / "p3.npz"
    rc, text, _ = _run(["simulate", "--scenario", "paper", "--anchors", 3, "--anchors-unknown",
                        "-o", out], capsys)
    assert rc == 0
    ds = load_dataset(out)
    assert ds.n_steps == sim.PaperScenarioConfig().run_steps == 1006
    assert ds.anchor_ids.tolist() == [0, 1, 6] and ds.anchor_positions is None
    assert "3 anchors (estimated)" in text


def test_simulate_scaling_family(tmp_path, capsys):
    out = tmp_path / "s.npz"
    rc, text, _ = _run(["simulate", "--scenario", "scaling", "--family", "domain_k9", "--size",
                        2000, "--trajectory", "circle", "--steps", 200, "--seed", 7, "-o", out],
                       capsys)
    assert rc == 0
    ds = load_dataset(out)
    ref = sim.scaling_scenario(sim.scaling_family("domain_k9", 2000, trajectory="circle",
                                                  n_steps=200, anchors_known=True),
                               rng=np.random.default_rng(7))
    _assert_same(ds, ref)
    assert f"201 poses, 200 steps, 2000 landmarks, {ds.n_measurements} sightings" in text


def test_simulate_scaling_plain(tmp_path, capsys):
    out = tmp_path / "s2.npz"
    rc, _, _ = _run(["simulate", "--scenario", "scaling", "--size", 300, "--anchors", 4,
                     "--trajectory", "random_waypoints", "--steps", 80, "-o", out], capsys)
    assert rc == 0
    ds = load_dataset(out)
    assert len(ds.landmark_ids) == 300 and len(ds.anchor_ids) == 4 and ds.n_steps == 80


@pytest.mark.parametrize("argv, match", [
    (["--scenario", "paper", "--family", "density"], "--family only applies"),
    (["--scenario", "paper", "--trajectory", "circle"], "--trajectory only applies"),
    (["--scenario", "paper", "--anchors", 2], "n_anchors"),
    (["--scenario", "paper", "--steps", 0], "--steps"),
    (["--scenario", "scaling", "--family", "density"], "needs --size"),
    (["--scenario", "scaling", "--size", 5, "--anchors", 9], "n_anchors"),
    (["--scenario", "paper", "--seed", -1], "--seed must be an integer >= 0, got -1"),
])
def test_simulate_bad_options(tmp_path, capsys, argv, match):
    out = tmp_path / "x.npz"
    rc, _, err = _run(["simulate", *argv, "-o", out], capsys)
    assert rc == 2
    assert "splam simulate: error:" in err and match in err
    assert not out.exists()


@pytest.mark.parametrize("name", ["x.txt", "x", "x.npz.bak"])
def test_simulate_refuses_an_output_that_is_not_npz(tmp_path, capsys, name):
    out = tmp_path / name
    rc, _, err = _run(["simulate", "--scenario", "paper", "--steps", 5, "-o", out], capsys)
    assert rc == 2
    assert "-o/--output must name a .npz file" in err and name in err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_simulate_scaling_without_family_is_the_plain_config_and_help_says_so(tmp_path,
                                                                              capsys):
    plain, cov = tmp_path / "plain.npz", tmp_path / "cov.npz"
    assert _run(["simulate", "--scenario", "scaling", "--size", 1000, "--steps", 5, "-o",
                 plain], capsys)[0] == 0
    assert _run(["simulate", "--scenario", "scaling", "--family", "coverage", "--size", 1000,
                 "--steps", 5, "-o", cov], capsys)[0] == 0
    assert len(load_dataset(plain).anchor_ids) == 9
    assert len(load_dataset(cov).anchor_ids) == 180
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "without --family" in text and "K = 9" in text and "K = 180 at M = 1000" in text


def test_unknown_scenario_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--scenario", "moon", "-o", str(tmp_path / "x.npz")])
    assert exc.value.code == 2
    assert "invalid choice: 'moon'" in capsys.readouterr().err


# ----------------------------------------------------------------------------- dataset info
@pytest.fixture(scope="module")
def real_info() -> dict[str, dict[str, str]]:
    from compare.cli.data import format_info
    from compare.data.datasets import load_named

    return {name: _parse(format_info(describe(load_named(name)))) for name in REAL}


@pytest.mark.parametrize("name", list(REAL))
def test_dataset_info_real(name, capsys, real_info):
    rc, text, _ = _run(["dataset", "info", name], capsys)
    assert rc == 0
    info = _parse(text)
    assert info == real_info[name]
    for key, value in REAL[name].items():
        assert info[key] == value, key
    if name != "victoria":
        assert float(info["duration_s"]) > 0


def test_dataset_info_of_saved_file(tmp_path, capsys):
    ds = sim.paper_scenario(sim.PaperScenarioConfig(n_laps=0.5), rng=np.random.default_rng(1))
    from compare.data.io import save_dataset

    path = save_dataset(ds, tmp_path / "half.npz")
    rc, text, _ = _run(["dataset", "info", path], capsys)
    assert rc == 0
    info = _parse(text)
    d = describe(ds)
    assert int(info["poses"]) == d["poses"] == ds.n_steps + 1
    assert int(info["sightings"]) == ds.n_measurements
    assert float(info["sightings_per_step_mean"]) == pytest.approx(
        ds.n_measurements / ds.n_steps, rel=1e-5)
    assert float(info["duration_s"]) == pytest.approx(ds.n_steps * 0.1)
    assert info["ground_truth"] == "yes" and info["anchor_ids"] == "0"


@pytest.mark.parametrize("make, match", [
    (lambda p: None, "not found"),
    (lambda p: p.write_bytes(b"\x00garbage" * 20), "corrupt"),
    (lambda p: p.write_bytes(b""), "truncated"),
])
def test_dataset_info_bad_file(tmp_path, capsys, make, match):
    p = tmp_path / "bad.npz"
    make(p)
    rc, text, err = _run(["dataset", "info", p], capsys)
    assert rc == 2 and text == ""
    assert err.startswith("splam dataset: error:") and match in err and str(p) in err


def test_dataset_info_of_the_paper_scenario(capsys):
    rc, text, err = _run(["dataset", "info", "paper"], capsys)
    assert rc == 0 and "default configuration and seed 0" in err
    info = _parse(text)
    ds = sim.paper_scenario(sim.PaperScenarioConfig(), rng=np.random.default_rng(0))
    assert info == _parse(format_info(describe(ds)))
    assert (info["steps"], info["landmarks"]) == ("1006", "13")


def test_dataset_info_of_the_scaling_scenario_says_how_to_inspect_one(capsys):
    rc, text, err = _run(["dataset", "info", "scaling"], capsys)
    assert rc == 2 and text == ""
    assert "needs a family and a size" in err and "splam simulate --scenario scaling" in err


def test_dataset_info_unknown_name(capsys):
    rc, _, err = _run(["dataset", "info", "atlantis"], capsys)
    assert rc == 2 and "unknown dataset 'atlantis'" in err


# ----------------------------------------------------------------------------- console script
def _splam(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(SPLAM), *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_console_script(tmp_path):
    assert SPLAM.exists(), f"console script missing: {SPLAM}"
    h = _splam("--help")
    assert h.returncode == 0 and "simulate" in h.stdout and "dataset" in h.stdout
    out = tmp_path / "cs.npz"
    s = _splam("simulate", "--scenario", "paper", "--seed", 2, "--steps", 30, "-o", out)
    assert s.returncode == 0, s.stderr
    assert "31 poses, 30 steps, 13 landmarks" in s.stdout
    info = _parse(_splam("dataset", "info", out).stdout)
    assert (info["poses"], info["steps"], info["landmarks"]) == ("31", "30", "13")
    bad = _splam("dataset", "info", tmp_path / "missing.npz")
    assert bad.returncode == 2 and "not found" in bad.stderr


@pytest.mark.slow  # three more interpreter start-ups (gtsam, scipy imports): ~1-3 s each
@pytest.mark.parametrize("name", list(REAL))
def test_console_script_real_names(name):
    r = _splam("dataset", "info", name)
    assert r.returncode == 0, r.stderr
    got = _parse(r.stdout)
    for key, value in REAL[name].items():
        assert got[key] == value, (name, key)


def test_version_prints_the_package_version_and_the_commit(capsys):
    import importlib.metadata

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"splam {importlib.metadata.version('hybrid-splam')}")
    root = Path(__file__).parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True)
    if (root / ".git").exists() and head.returncode == 0:
        assert f"(commit {head.stdout.strip()}" in out
