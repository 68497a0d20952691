"""The Rerun recording of a mission (eval/recording.py): written, then read back with rerun's own reader."""
import numpy as np
import pytest

pytest.importorskip("rerun")

from eval.figures import label_colours
from eval.fusion import FusedMap
from eval.metrics import CellGroundTruth
from eval.node.node import FusionNode
from eval.recording import (CAMERA, CELLS_OWN, CELLS_TEAM, FUSED_CELLS, FUSED_TOP, TRAJECTORY, UNSEEN, WORLD,
                            MissionRecorder, RobotTrack, recorded_classes, recorded_entities, record_mission,
                            top_image)
from fleet_helpers import make_snapshot, simple_fuse
from train.fleet.auth import AuthConfig
from train.fleet.config import FleetConfig
from train.fleet.messages import Encoder
from train.fleet.transport import snapshot_key

ROBOTS = ("r00", "r01")


def tiny_mission():
    snaps = [make_snapshot(r, M=12, K=3, V=40, seed=i) for i, r in enumerate(ROBOTS)]
    fused = FusedMap(np.concatenate([s.local_map.cell_ids for s in snaps]),
                     np.concatenate([s.local_map.coords for s in snaps]),
                     np.concatenate([s.local_map.labels() for s in snaps]), np.repeat([0, 1], 12), np.ones(24),
                     list(ROBOTS), "test")
    rng = np.random.default_rng(0)
    tracks = [RobotTrack(s.robot, np.arange(6.0), rng.random((6, 3)),
                         [(t, rng.integers(0, 255, (4, 6, 3), dtype=np.uint8)) for t in (0.0, 3.0)], s)
              for s in snaps]
    return snaps, fused, tracks


def test_mission_recording_holds_the_fused_map_every_robot_and_the_label_context(tmp_path):
    _, fused, tracks = tiny_mission()
    series = {"cells_mapped": [(0.0, 4), (5.0, 24)], "ami": [(5.0, 0.5)]}
    path = record_mission(tmp_path / "m.rrd", tracks, fused, 0.8, series)
    got = recorded_entities(path)
    assert {"Points3D:class_ids", "Points3D:positions"} <= got[FUSED_CELLS]
    assert "SegmentationImage:buffer" in got[FUSED_TOP]
    for r in ROBOTS:
        assert "LineStrips3D:strips" in got[TRAJECTORY.format(robot=r)]
        assert "Image:buffer" in got[CAMERA.format(robot=r)]
        assert "Points3D:class_ids" in got[CELLS_OWN.format(robot=r)]
        assert "Points3D:class_ids" in got[CELLS_TEAM.format(robot=r)]
    assert {"metrics/cells_mapped", "metrics/ami"} <= set(got) and "metrics/bytes_up" not in got
    classes = recorded_classes(path)
    labels = np.unique(fused.deduplicated().labels)
    assert set(classes) == set(labels.tolist()) | {UNSEEN}
    for k, rgb in zip(labels, label_colours(labels)):   # the colours fused.png uses
        name, colour = classes[int(k)]
        assert name.startswith(f"label {k} (") and name.endswith("% of cells)") and colour == tuple(rgb)


def test_top_view_is_one_pixel_per_cell_with_unseen_elsewhere():
    _, fused, _ = tiny_mission()
    img = top_image(fused, 0.8)
    d = fused.deduplicated()
    assert img.dtype == np.uint16 and (img != UNSEEN).sum() == len(np.unique(d.cell_ids))


def test_live_without_a_viewer_still_writes_the_file(tmp_path):
    rec = MissionRecorder(tmp_path / "live.rrd", ROBOTS, live=True, url="rerun+http://127.0.0.1:9/proxy")
    rec.log_metric(1.0, "cells_mapped", 3)
    rec.close()
    assert "metrics/cells_mapped" in recorded_entities(tmp_path / "live.rrd")


class Clock:
    t = 100.0

    def __call__(self):
        return self.t


def test_fusion_node_records_each_fusion(tmp_path):
    clock = Clock()
    snaps = [make_snapshot(r, M=10, K=3, V=40, seed=i) for i, r in enumerate(ROBOTS)]
    ids = np.concatenate([s.local_map.cell_ids for s in snaps])
    gt = CellGroundTruth(ids, np.arange(len(ids)) % 2)
    cfg = FleetConfig(mission="m", fuse_every_s=0.0, auth=AuthConfig(mode="none"))
    node = FusionNode(cfg, tmp_path / "node", clock=clock,
                      fuse_fn=simple_fuse, ground_truth=gt, recorder=MissionRecorder(tmp_path / "node.rrd"))
    for r, snap in zip(ROBOTS, snaps):
        node.receive(snapshot_key("m", r), Encoder("m").encode(snap))
        clock.t += 2.0
        assert node.maybe_fuse() is not None
    node.close_recording()
    got = recorded_entities(tmp_path / "node.rrd")
    assert node.counters["recording_errors"] == 0
    assert {FUSED_CELLS, FUSED_TOP, WORLD} <= set(got)
    assert {f"metrics/{m}" for m in ("cells_mapped", "bytes_up", "bytes_down", "team_topics", "ami")} <= set(got)
    assert recorded_classes(tmp_path / "node.rrd")
