"""Lossless, code-free dataset files: round trips and every kind of bad file."""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from compare.data.io import SCHEMA_VERSION, load_dataset, save_dataset
from compare.data.simulate import (
    PaperScenarioConfig,
    ScalingConfig,
    paper_scenario,
    scaling_scenario,
)
from hybrid.data import Dataset, Grid, SensorKind
from hybrid.errors import DataError, FileFormatError
from tests._hyp import examples

ARRAY_FIELDS = [f.name for f in dataclasses.fields(Dataset)
                if f.name not in ("name", "sensor", "domain", "max_range", "meta")]


def same_json(a, b) -> bool:
    """Equality of JSON-like values with NaN equal to NaN and types kept apart."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) ==
                                                     math.copysign(1, b))
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_json(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same_json(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def assert_same_dataset(a: Dataset, b: Dataset) -> None:
    """Every field equal: arrays bit for bit with the same dtype and shape."""
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
        if x.dtype.kind == "f":  # bit-exact, signed zeros included
            assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), name
    assert a.name == b.name and type(b.name) is str
    assert a.sensor is b.sensor
    assert a.domain == b.domain
    assert a.max_range == b.max_range
    assert same_json(a.meta, b.meta)


@pytest.fixture(scope="module")
def paper() -> Dataset:
    return paper_scenario(PaperScenarioConfig(n_steps=120), rng=np.random.default_rng(0))


@pytest.fixture()
def saved(tmp_path, paper) -> Path:
    return save_dataset(paper, tmp_path / "paper.npz")


def rewrite(src: Path, dst: Path, **changes) -> Path:
    """Copy an archive member by member, replacing (array) or deleting (None) members."""
    with np.load(src, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            members.pop(k)
        else:
            members[k] = v
    with open(dst, "wb") as fh:
        np.savez_compressed(fh, **members)
    return dst


# ============================================================================ round trips
class TestRoundTrip:
    def test_paper_scenario(self, saved, paper):
        assert_same_dataset(paper, load_dataset(saved))

    @pytest.mark.parametrize("kw", [
        dict(sensor="range_only", anchors_known=False),
        dict(trajectory="circle", fov=1.5, max_per_step=3),
    ])
    def test_scaling_scenarios_with_and_without_optionals(self, tmp_path, kw):
        ds = scaling_scenario(ScalingConfig(n_landmarks=300, side=30.0, n_anchors=3,
                                            n_steps=80, **kw), rng=np.random.default_rng(1))
        back = load_dataset(save_dataset(ds, tmp_path / "s.npz"))
        assert_same_dataset(ds, back)
        if not kw.get("anchors_known", True):
            assert back.anchor_positions is None

    def test_all_optionals_absent_and_present(self, tmp_path, paper):
        bare = dataclasses.replace(paper, times=None, true_poses=None, true_landmarks=None,
                                   anchor_positions=None, pose_ids=None, meta={},
                                   max_range=float("inf"))
        back = load_dataset(save_dataset(bare, tmp_path / "bare.npz"))
        assert_same_dataset(bare, back)
        assert not back.has_ground_truth
        full = dataclasses.replace(paper, pose_ids=np.arange(paper.n_steps + 1,
                                                             dtype=np.int64) * 3 + 7)
        back = load_dataset(save_dataset(full, tmp_path / "full.npz"))
        assert_same_dataset(full, back)

    def test_dtypes_and_awkward_values_are_kept(self, tmp_path, paper):
        odd = dataclasses.replace(
            paper, name="a\x00b\x00\x00 ünïcødé \u2603\x00",
            meas_ids=paper.meas_ids.astype(np.int32),
            odometry=paper.odometry.copy(),
            meta={"nan": float("nan"), "inf": float("-inf"), "neg0": -0.0, "big": 2**70,
                  "np": np.float64(0.1), "flag": True, "none": None, "nested": {"a": [1, "x"]}},
        )
        odd.odometry[0, 1] = -0.0
        odd.odometry[1, 0] = 5e-324  # a subnormal
        back = load_dataset(save_dataset(odd, tmp_path / "odd.npz"))
        assert_same_dataset(dataclasses.replace(odd, meta={**odd.meta, "np": 0.1}), back)
        assert back.meas_ids.dtype == np.int32

    def test_readable_without_pickle_and_strings_are_unicode(self, saved):
        with np.load(saved, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        assert int(arrays["schema_version"]) == SCHEMA_VERSION == 1
        for k in ("name_json", "sensor", "meta_json"):
            assert arrays[k].dtype.kind == "U" and arrays[k].shape == ()
        assert not any(a.dtype.hasobject for a in arrays.values())
        assert bool(arrays["has_times"]) and not bool(arrays["has_pose_ids"])
        assert "pose_ids" not in arrays
        np.testing.assert_array_equal(Grid.from_array(arrays["domain"]).as_array(),
                                      arrays["domain"])
        assert zipfile.is_zipfile(saved)


@st.composite
def datasets(draw) -> Dataset:
    """Small random valid datasets covering every optional field and both sensors."""
    sensor = draw(st.sampled_from(list(SensorKind)))
    d = sensor.dim
    T = draw(st.integers(0, 6))
    fin = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
    ids = np.array(sorted(draw(st.sets(st.integers(-2**40, 2**40), min_size=1, max_size=6))),
                   dtype=np.int64)
    counts = draw(st.lists(st.integers(0, 3), min_size=T, max_size=T))
    N = sum(counts)
    z = np.array(draw(st.lists(st.lists(fin, min_size=d, max_size=d), min_size=N,
                               max_size=N)), dtype=float).reshape(N, d)
    z[:, 0] = np.abs(z[:, 0])
    var = np.array(draw(st.lists(st.floats(1e-6, 10.0), min_size=N * d, max_size=N * d)))
    cov = np.zeros((N, d, d))
    idx = np.arange(d)
    cov[:, idx, idx] = var.reshape(N, d)
    n_anchor = draw(st.integers(0, len(ids)))
    anchors = ids[:n_anchor]

    def maybe(a):
        return a if draw(st.booleans()) else None

    meta_value = st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4),
                                                                   inner, max_size=3),
        max_leaves=6)
    return Dataset(
        name=draw(st.text(max_size=12)), sensor=sensor,
        initial_pose=np.array(draw(st.lists(fin, min_size=3, max_size=3))),
        initial_cov=np.diag(draw(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3))),
        odometry=np.array(draw(st.lists(st.lists(fin, min_size=3, max_size=3), min_size=T,
                                        max_size=T)), dtype=float).reshape(T, 3),
        odometry_cov=np.tile(np.eye(3) * draw(st.floats(0.0, 1.0)), (T, 1, 1)),
        meas_offsets=np.concatenate(([0], np.cumsum(counts))).astype(np.int64),
        meas_ids=np.array(draw(st.lists(st.sampled_from(ids.tolist()), min_size=N,
                                        max_size=N)), dtype=np.int64),
        meas_z=z, meas_cov=cov, landmark_ids=ids, anchor_ids=anchors,
        domain=Grid(draw(fin), 0.0, 1e6 + 1.0, draw(st.floats(0.5, 9.0)),
                    draw(st.integers(1, 50)), draw(st.integers(1, 50))),
        max_range=draw(st.floats(1e-3, 1e9) | st.just(float("inf"))),
        times=maybe(np.cumsum(np.array(draw(st.lists(st.floats(0, 10), min_size=T + 1,
                                                     max_size=T + 1))))),
        true_poses=maybe(np.array(draw(st.lists(st.floats(allow_nan=True, width=64),
                                                min_size=3 * (T + 1),
                                                max_size=3 * (T + 1)))).reshape(T + 1, 3)),
        true_landmarks=maybe(np.full((len(ids), 2), np.nan)),
        anchor_positions=maybe(np.ones((len(anchors), 2))),
        pose_ids=maybe(np.arange(T + 1, dtype=np.int64) + draw(st.integers(-5, 5))),
        meta=draw(st.dictionaries(st.text(max_size=6), meta_value, max_size=5)),
    )


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.data_too_large])
@given(ds=datasets())
def test_round_trip_property(tmp_path_factory, ds):
    path = tmp_path_factory.mktemp("rt") / "d.npz"
    assert_same_dataset(ds, load_dataset(save_dataset(ds, path)))


# ============================================================================ atomic writes
class TestAtomicWrite:
    def test_only_the_target_is_left_behind(self, tmp_path, paper):
        save_dataset(paper, tmp_path / "x.npz")
        save_dataset(paper, tmp_path / "x.npz")  # overwrite
        assert sorted(os.listdir(tmp_path)) == ["x.npz"]

    def test_unstorable_meta_writes_nothing(self, tmp_path, paper, saved):
        before = saved.read_bytes()
        for bad in ({"t": (1, 2)}, {"k": {1: 2}}, {"o": object()}):
            with pytest.raises(DataError, match="meta"):
                save_dataset(dataclasses.replace(paper, meta=bad), saved)
        assert saved.read_bytes() == before
        assert sorted(os.listdir(tmp_path)) == ["paper.npz"]

    def test_failure_while_writing_keeps_the_old_file(self, tmp_path, paper, saved,
                                                      monkeypatch):
        before = saved.read_bytes()

        def broken(fh, **arrays):
            fh.write(b"PK\x03\x04 half an archive")
            raise OSError("disk full")

        monkeypatch.setattr(np, "savez_compressed", broken)
        with pytest.raises(OSError, match="disk full"):
            save_dataset(paper, saved)
        assert saved.read_bytes() == before
        assert sorted(os.listdir(tmp_path)) == ["paper.npz"]


# ============================================================================ bad files
class TestBadFiles:
    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.npz"):
            load_dataset(tmp_path / "nope.npz")

    @pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.99])
    def test_truncated(self, tmp_path, saved, fraction):
        data = saved.read_bytes()
        bad = tmp_path / "truncated.npz"
        bad.write_bytes(data[:int(len(data) * fraction)])
        with pytest.raises(FileFormatError, match="truncated") as info:
            load_dataset(bad)
        assert str(bad) in str(info.value) and info.value.path == str(bad)

    def test_random_bytes_are_corrupt(self, tmp_path):
        bad = tmp_path / "random.npz"
        bad.write_bytes(np.random.default_rng(0).bytes(4096))
        with pytest.raises(FileFormatError, match="corrupt") as info:
            load_dataset(bad)
        assert str(bad) in str(info.value)

    def test_damaged_member_is_corrupt(self, tmp_path, saved):
        data = bytearray(saved.read_bytes())
        with zipfile.ZipFile(saved) as zf:
            big = max(zf.infolist(), key=lambda i: i.compress_size)
        start = big.header_offset + 30 + len(big.filename) + 8  # inside its deflate stream
        data[start:start + 64] = np.random.default_rng(1).bytes(64)
        bad = tmp_path / "damaged.npz"
        bad.write_bytes(bytes(data))
        with pytest.raises(FileFormatError, match="corrupt") as info:
            load_dataset(bad)
        assert str(bad) in str(info.value)

    def test_a_single_npy_is_not_a_dataset(self, tmp_path):
        bad = tmp_path / "array.npz"
        with open(bad, "wb") as fh:
            np.save(fh, np.arange(3))
        with pytest.raises(FileFormatError, match="corrupt"):
            load_dataset(bad)

    @pytest.mark.parametrize("member", ["meas_z", "schema_version", "name_json", "has_times",
                                        "times", "domain"])
    def test_missing_member(self, tmp_path, saved, member):
        bad = rewrite(saved, tmp_path / "missing.npz", **{member: None})
        with pytest.raises(FileFormatError, match=f"missing '{member}'") as info:
            load_dataset(bad)
        assert str(bad) in str(info.value)

    @pytest.mark.parametrize("version", [0, 2, 99])
    def test_wrong_version(self, tmp_path, saved, version):
        bad = rewrite(saved, tmp_path / "v.npz", schema_version=np.array(version))
        with pytest.raises(FileFormatError, match=f"version {version} not supported") as info:
            load_dataset(bad)
        assert str(bad) in str(info.value)

    def test_pickled_member_is_refused_and_never_executed(self, tmp_path, saved):
        marker = tmp_path / "executed"

        class Payload:
            def __reduce__(self):
                return (Path.touch, (marker,))

        obj = np.empty(1, dtype=object)
        obj[0] = Payload()
        with np.load(saved, allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
        members["meas_z"] = obj
        bad = tmp_path / "pickle.npz"
        with open(bad, "wb") as fh:
            np.savez(fh, allow_pickle=True, **members)
        # sanity: the payload would run if unpickled
        assert pickle.loads(pickle.dumps(Payload())) is None and marker.exists()
        marker.unlink()
        with pytest.raises(FileFormatError, match="pickle"):
            load_dataset(bad)
        assert not marker.exists()

    @pytest.mark.parametrize("member, value, what", [
        ("name_json", np.array(3.0), "unicode"),
        ("meta_json", np.array("{not json"), "JSON"),
        ("meta_json", np.array("[1, 2]"), "object"),
        ("sensor", np.array("sonar"), "sensor"),
        ("has_times", np.array([1, 0]), "has_times"),
        ("odometry", np.array(["a", "b"]), "odometry"),
        ("schema_version", np.array([1, 1]), "schema_version"),
        ("domain", np.array([0.0, 0.0, -1.0, 10.0, 20.0, 20.0]), "grid"),
    ])
    def test_malformed_members(self, tmp_path, saved, member, value, what):
        bad = rewrite(saved, tmp_path / "m.npz", **{member: value})
        with pytest.raises(FileFormatError, match=what) as info:
            load_dataset(bad)
        assert str(bad) in str(info.value)

    def test_invalid_contents_name_file_step_and_landmark(self, tmp_path, saved, paper):
        ids = paper.meas_ids.copy()
        row = int(paper.meas_offsets[3]) + 1
        ids[row] = 99
        bad = rewrite(saved, tmp_path / "ids.npz", meas_ids=ids)
        with pytest.raises(FileFormatError) as info:
            load_dataset(bad)
        msg = str(info.value)
        assert str(bad) in msg and "invalid contents" in msg
        assert "step 3" in msg and "landmark 99" in msg
        assert isinstance(info.value.__cause__, DataError)

    def test_invalid_values_nan_and_negative_range(self, tmp_path, saved, paper):
        z = paper.meas_z.copy()
        z[int(paper.meas_offsets[5]), 0] = -1.0
        bad = rewrite(saved, tmp_path / "neg.npz", meas_z=z)
        with pytest.raises(FileFormatError, match="step 5.*negative range"):
            load_dataset(bad)
        odo = paper.odometry.copy()
        odo[7, 2] = np.nan
        bad = rewrite(saved, tmp_path / "nan.npz", odometry=odo)
        with pytest.raises(FileFormatError, match="step 7.*not finite"):
            load_dataset(bad)
        bad = rewrite(saved, tmp_path / "shape.npz", meas_offsets=np.array([0]))
        with pytest.raises(FileFormatError, match="invalid contents"):
            load_dataset(bad)

