"""shoal-rgbd/1 write → read round trip, and skips for bad frames."""
import json

import cv2
import numpy as np
import pytest

from data.dataset import (StreamDataset, iter_frames, quaternion_to_rotation, read_info, rotation_to_quaternion,
                          write_dataset)
from data.simulate import simulate_streams
from data.types import UNLABELLED, Camera, Frame
from data.world import WorldConfig


@pytest.fixture(scope="module")
def sim_frames():
    streams = simulate_streams(WorldConfig(env=2, preset="small", seed=2), 4, 4)
    return {k: list(v) for k, v in list(streams.items())[:2]}


@pytest.fixture()
def ds(tmp_path, sim_frames):
    classes = ["c%d" % i for i in range(10)]
    info = write_dataset(tmp_path / "ds", sim_frames, name="t", classes=classes)
    return info, sim_frames


def test_round_trip(ds):
    info, frames = ds
    assert info.streams == ["r00", "r01"] and info.name == "t" and info.depth_scale == 0.001
    meta = json.loads((info.root / "dataset.json").read_text())
    assert meta["format"] == "shoal-rgbd/1" and set(meta["camera"]) == {"width", "height", "fx", "fy", "cx", "cy"}
    header = (info.root / "r00" / "poses.csv").read_text().splitlines()[0]
    assert header == "frame,t,x,y,z,qw,qx,qy,qz"
    for s in info.streams:
        d = StreamDataset(info.root, s)
        got = list(d)
        assert not d.skipped and len(got) == len(frames[s])
        for a, b in zip(frames[s], got):
            assert np.array_equal(a.rgb, b.rgb)
            assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6
            assert np.array_equal(a.labels, b.labels) and b.labels.dtype == np.int32
            assert np.allclose(a.pose, b.pose, atol=1e-12) and a.t == b.t and a.index == b.index
            assert b.camera == a.camera and b.stream == s


def test_unlabelled_and_16bit_labels(tmp_path):
    cam = Camera(8, 6, 5.0, 5.0, 3.5, 2.5)
    lab = np.arange(48, dtype=np.int32).reshape(6, 8) * 10
    lab[0, 0] = UNLABELLED
    fr = Frame(np.zeros((6, 8, 3), np.uint8), np.full((6, 8), 2.0, np.float32), np.eye(4), cam, lab, 0.0, 0)
    info = write_dataset(tmp_path / "d", {"a": [fr]}, classes=[str(i) for i in range(500)])
    raw = cv2.imread(str(info.root / "a" / "labels" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 65535
    back = next(iter_frames(info.root, "a"))
    assert np.array_equal(back.labels, lab)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.standard_normal(4)
        r = quaternion_to_rotation(q)
        assert np.allclose(quaternion_to_rotation(rotation_to_quaternion(r)), r, atol=1e-12)
    r180 = np.diag([1.0, -1.0, -1.0])   # trace −1 branch
    assert np.allclose(quaternion_to_rotation(rotation_to_quaternion(r180)), r180)


def corrupt(info, stream):
    d = info.root / stream
    (d / "rgb" / "000001.png").write_bytes(b"not a png at all")
    cv2.imwrite(str(d / "depth" / "000002.png"), np.zeros((240, 320), np.uint16))
    cv2.imwrite(str(d / "depth" / "000003.png"), np.ones((100, 100), np.uint16))


def test_bad_frames_are_counted_skips(ds, caplog):
    info, frames = ds
    corrupt(info, "r00")
    d = StreamDataset(info.root, "r00")
    got = list(d)
    assert [f.index for f in got] == [0]
    assert d.skipped == {"bad rgb": 1, "bad depth": 2}
    assert "000001.png" in caplog.text and "r00 frame 000002 skipped: bad depth" in caplog.text


def test_geometry_only_reader_skips_the_colour_image(ds):
    """load_rgb=False (the ground truth): no colour decode, so a bad colour PNG no longer drops the frame's depth
    and labels; everything else as the full reader."""
    info, frames = ds
    corrupt(info, "r00")
    d = StreamDataset(info.root, "r00", load_rgb=False)
    got = list(d)
    assert [f.index for f in got] == [0, 1] and all(f.rgb is None for f in got)
    assert d.skipped == {"bad depth": 2}
    full = next(iter(StreamDataset(info.root, "r00")))
    assert np.array_equal(got[0].depth, full.depth) and np.array_equal(got[0].labels, full.labels)


def test_rgb_must_be_8bit_colour(ds, caplog):
    """Grey or 16-bit RGB PNGs are counted skips, not silently converted; an alpha channel is dropped."""
    info, frames = ds
    d = info.root / "r00" / "rgb"
    rgb = frames["r00"]
    cv2.imwrite(str(d / "000001.png"), cv2.cvtColor(rgb[1].rgb, cv2.COLOR_RGB2GRAY))
    cv2.imwrite(str(d / "000002.png"), rgb[2].rgb[..., ::-1].astype(np.uint16) * 257)
    cv2.imwrite(str(d / "000003.png"), cv2.cvtColor(rgb[3].rgb, cv2.COLOR_RGB2BGRA))
    ds_ = StreamDataset(info.root, "r00")
    got = list(ds_)
    assert [f.index for f in got] == [0, 3] and np.array_equal(got[1].rgb, rgb[3].rgb)
    assert ds_.skipped == {"bad rgb": 2}
    assert "frame 000002 skipped: bad rgb: not 8-bit colour (uint16" in caplog.text


def test_missing_label_png_in_labelled_stream(ds, caplog):
    info, _ = ds
    (info.root / "r01" / "labels" / "000002.png").unlink()
    d = StreamDataset(info.root, "r01")
    assert [f.index for f in d] == [0, 1, 3]
    assert d.skipped == {"bad labels": 1}
    assert "r01 frame 000002 skipped: bad labels: missing" in caplog.text and "labels/000002.png" in caplog.text
    d = StreamDataset(info.root, "r01", load_labels=False)   # labels not wanted: the frame is fine
    assert [f.index for f in d] == [0, 1, 2, 3] and not d.skipped


def test_writer_refuses_mixed_labelled_stream(tmp_path, sim_frames):
    a, b = sim_frames["r00"][:2]
    b = Frame(b.rgb, b.depth, b.pose, b.camera, None, b.t, b.index, b.stream)
    with pytest.raises(ValueError, match="r00 frame 1: lacks labels"):
        write_dataset(tmp_path / "d", {"r00": [a, b]})


def test_missing_pose_row_and_bad_row(ds):
    info, _ = ds
    p = info.root / "r01" / "poses.csv"
    lines = p.read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split(",")[5], "nan")   # frame 1: NaN in the pose
    del lines[3]                                                 # frame 2: row missing
    p.write_text("\n".join(lines) + "\n")
    d = StreamDataset(info.root, "r01")
    assert [f.index for f in d] == [0, 3]
    assert d.skipped == {"bad pose row": 1, "missing pose row": 1}   # each skipped frame counted once


def test_clear_errors(tmp_path, ds):
    info, _ = ds
    with pytest.raises(ValueError, match="dataset.json"):
        read_info(tmp_path / "nope")
    with pytest.raises(ValueError, match="no stream 'r09'"):
        StreamDataset(info.root, "r09")
    (info.root / "r00" / "poses.csv").write_text("a,b\n")
    with pytest.raises(ValueError, match="header"):
        list(StreamDataset(info.root, "r00"))


def test_depth_encoding_rejects_nan_and_out_of_range(tmp_path):
    cam = Camera(4, 3, 2.0, 2.0, 1.5, 1.0)
    depth = np.array([[np.nan, 1.0, 2.0, -1.0], [0.0, 70.0, 1.2345, np.inf], [1, 1, 1, 1]], np.float32)
    fr = Frame(np.zeros((3, 4, 3), np.uint8), depth, np.eye(4), cam, None, 0.0, 0)
    info = write_dataset(tmp_path / "d", {"a": [fr]})
    back = next(iter_frames(info.root, "a"))
    assert back.labels is None
    want = np.array([[0, 1, 2, 0], [0, 0, 1.2345, 0], [1, 1, 1, 1]], np.float32)  # 70 m > 65.535 m → no depth
    assert np.allclose(back.depth, want, atol=6e-4)
