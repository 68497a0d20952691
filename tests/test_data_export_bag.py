"""Bag export: a simulated stream written as a robot's bag (jpeg colour, raw or compressedDepth depth, Odometry with
the camera only on /tf_static) imports back to the dataset's frames; shoal-map maps two such bags."""
import json
from dataclasses import replace

import numpy as np
import pytest

from data.dataset import StreamDataset
from data.export_bag import T_BODY_CAMERA, ExportConfig, export_bag, main as export_main, topics
from data.import_bag import BagImportConfig, import_bag
from data.make_world import make_dataset
from data.world import WorldConfig

FRAMES = 6


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    ds = tmp_path_factory.mktemp("world") / "env1"
    make_dataset(WorldConfig(env=1, preset="small", seed=0), ds, n_robots=4, frames=FRAMES, quiet=True)
    return ds


def import_cfg(cfg: ExportConfig, **kw) -> BagImportConfig:
    t = topics(cfg)
    return BagImportConfig(t["rgb"], t["depth"], t["pose"], t["camera_info"], **kw)


@pytest.mark.parametrize("cfg", [ExportConfig("mcap", "jpeg", "compressed"), ExportConfig("ros1", "jpeg", "raw")],
                         ids=["mcap-jpeg-compressedDepth", "ros1-jpeg-16UC1"])
def test_export_imports_back_to_the_dataset(world, tmp_path, cfg):
    bag = tmp_path / ("r01.bag" if cfg.storage == "ros1" else "r01")
    assert export_bag(world, "r01", bag, cfg) == FRAMES
    info, skipped = import_bag(bag, tmp_path / "ds", import_cfg(cfg))
    assert not skipped and not (tmp_path / "ds" / "r00" / "labels").exists()   # bags carry no labels
    want, got = list(StreamDataset(world, "r01")), list(StreamDataset(info.root, "r00"))
    assert len(got) == len(want) == FRAMES and info.camera == StreamDataset(world, "r01").info.camera
    for w, g in zip(want, got):
        assert abs(w.t - g.t) < 1e-6
        assert np.allclose(g.pose, w.pose, atol=1e-6)
        assert np.abs(g.depth - w.depth).max() <= 0.0005 + 1e-6   # millimetres either way
        assert np.abs(g.rgb.astype(int) - w.rgb).mean() < 4         # jpeg at quality 95
    # the odometry is the vehicle's, not the camera's: without /tf_static the poses are off by the extrinsic
    info, _ = import_bag(bag, tmp_path / "body", import_cfg(cfg, body_to_camera=np.eye(4)))
    body = [f.pose for f in StreamDataset(info.root, "r00")]
    assert all(np.allclose(b @ T_BODY_CAMERA, w.pose, atol=1e-6) and not np.allclose(b, w.pose, atol=1e-2)
               for b, w in zip(body, want))


def test_export_cli_refuses_an_existing_bag(world, tmp_path, capsys):
    args = [str(world), "--stream", "r00", "--out", str(tmp_path / "b"), "--colour", "png", "--max-frames", "2"]
    assert export_main(args) == 0
    assert "2 frames" in capsys.readouterr().out
    assert export_main(args) == 2 and "already exists" in capsys.readouterr().err


def test_shoal_map_maps_exported_bags(world, tmp_path, capsys):
    from eval.tools.shoal_map import main
    cfg = ExportConfig()   # mcap, jpeg, raw depth: the defaults a user gets
    for s in ("r00", "r02"):
        export_bag(world, s, tmp_path / s, cfg)
    t = topics(cfg)
    flags = ["--rgb", t["rgb"], "--depth", t["depth"], "--pose", t["pose"], "--camera-info", t["camera_info"],
             "--max-frames", str(FRAMES), "--workers", "1"]
    out = tmp_path / "map"
    bags = ["--bag", f"r00={tmp_path / 'r00'}", "--bag", f"r02={tmp_path / 'r02'}"]
    assert main([*bags, "--out", str(out), *flags]) == 0
    assert all((out / f).is_file() for f in ("fused.npz", "fused.png", "report.json"))
    report = json.loads((out / "report.json").read_text())
    assert "ami" not in report and sorted(report["robots"]) == ["r00", "r02"]
    assert all(r["frames_used"] == FRAMES for r in report["robots"].values())
    missing = tmp_path / "nope"
    assert main(["--bag", f"r00={tmp_path / 'r00'}", "--bag", f"r01={missing}", "--out", str(tmp_path / "m2"),
                 *flags]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "Traceback" not in err
    assert not (tmp_path / "m2" / "imported" / "r00").exists()   # refused before importing anything


def test_export_rejects_unknown_settings(world, tmp_path):
    with pytest.raises(ValueError, match="unsupported export"):
        export_bag(world, "r00", tmp_path / "b", replace(ExportConfig(), depth="rvl"))
