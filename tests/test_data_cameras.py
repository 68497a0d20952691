"""Per-robot cameras and navigation drift in the simulator: off by default, deterministic, the truth kept apart."""
import zlib

import numpy as np
import pytest

from data.cameras import (CAMERA_PRESETS, CameraSpread, DriftConfig, draw_cameras, drifted_poses, lower_resolution)
from data.dataset import StreamDataset, write_dataset
from data.make_world import main as make_world_main
from data.simulate import simulate_streams
from data.world import WorldConfig
from eval.groundtruth import ground_truth_from_dataset

WORLD = dict(env=2, preset="small", seed=5)


def first_frames(cfg: WorldConfig, names=("r00", "r05"), n: int = 2) -> dict:
    streams = simulate_streams(cfg, 12, 6)
    return {s: [streams[s].frame(i) for i in range(n)] for s in names}


def test_knobs_are_off_by_default_and_frames_are_the_ideal_ones():
    cfg = WorldConfig(**WORLD)
    assert cfg.cameras.off and cfg.drift.off
    streams = simulate_streams(cfg, 12, 6)
    s = streams["r03"]
    assert s.response is None and s.believed is None
    fr = s.frame(2)
    rgb, depth, labels = s.renderer.render(s.plan.poses[2], seed=[cfg.seed, zlib.crc32(b"r03"), 2])
    assert np.array_equal(fr.rgb, rgb) and np.array_equal(fr.depth, depth) and np.array_equal(fr.labels, labels)
    assert fr.true_pose is None and np.array_equal(fr.pose, s.plan.poses[2])


def test_cameras_are_drawn_per_robot_deterministically_and_change_only_colour():
    ideal = first_frames(WorldConfig(**WORLD))
    strong = WorldConfig(**WORLD, cameras=CAMERA_PRESETS["strong"])
    a, b = first_frames(strong), first_frames(strong)
    for s in ideal:
        for fi, fa, fb in zip(ideal[s], a[s], b[s]):
            assert np.array_equal(fa.rgb, fb.rgb)                      # the same world seed: the same cameras
            assert not np.array_equal(fa.rgb, fi.rgb)                  # another camera than the ideal one
            assert np.array_equal(fa.depth, fi.depth) and np.array_equal(fa.labels, fi.labels)
    cams = draw_cameras(CAMERA_PRESETS["strong"], [f"r{i:02d}" for i in range(12)], seed=5)
    gains = np.array([c.gain for c in cams.values()])
    assert len({tuple(g) for g in gains}) == 12 and (gains >= 0.7).all() and (gains <= 1.3).all()
    assert all(1 / 1.25 - 1e-9 <= c.gamma <= 1.25 + 1e-9 for c in cams.values())
    assert draw_cameras(CAMERA_PRESETS["strong"], list(cams), seed=6) != cams   # another seed, other cameras


def test_a_quarter_of_the_team_at_half_resolution_has_less_detail():
    cams = draw_cameras(CameraSpread(low_res_share=0.25), [f"r{i:02d}" for i in range(12)], seed=5)
    low = [n for n, c in cams.items() if c.scale < 1]
    assert len(low) == 3 and all(c.colour_identity for c in cams.values())
    rgb = first_frames(WorldConfig(**WORLD), ("r00",), 1)["r00"][0].rgb
    half = lower_resolution(rgb, 0.5)
    assert half.shape == rgb.shape
    detail = lambda im: np.abs(np.diff(im.astype(np.float64), axis=1)).mean()
    assert detail(half) < 0.8 * detail(rgb)


def test_drift_moves_the_recorded_poses_not_the_frames_and_the_truth_stays_true(tmp_path):
    n = 12
    ideal = simulate_streams(WorldConfig(**WORLD), 12, n)["r01"]
    drift = simulate_streams(WorldConfig(**WORLD, drift=DriftConfig.percent(2.0)), 12, n)["r01"]
    f0, fi, fd = drift.frame(0), ideal.frame(n - 1), drift.frame(n - 1)
    assert np.allclose(f0.pose[:3, 3], f0.true_pose[:3, 3])            # it starts at a true fix (its heading biased)
    assert not np.allclose(f0.pose[:3, :3], f0.true_pose[:3, :3])
    assert np.array_equal(fd.rgb, fi.rgb) and np.array_equal(fd.true_pose, fi.pose)   # rendered from the truth
    err = np.linalg.norm(fd.pose[:2, 3] - fd.true_pose[:2, 3])
    path = np.linalg.norm(np.diff(drift.plan.poses[:, :2, 3], axis=0), axis=1).sum()
    assert 0 < err < 0.1 * path and fd.pose[2, 3] == fd.true_pose[2, 3]   # depth is absolute
    assert np.array_equal(drifted_poses(ideal.plan.poses, DriftConfig.percent(2.0), 5, "r01"), drift.believed)
    # the dataset records the estimate; the ground truth places cells with the true poses
    write_dataset(tmp_path / "d", {"r01": (drift.frame(i) for i in range(n))})
    est = list(StreamDataset(tmp_path / "d", "r01"))
    true = list(StreamDataset(tmp_path / "d", "r01", true_poses=True))
    assert np.allclose(est[-1].pose, fd.pose) and np.allclose(true[-1].pose, fd.true_pose)
    write_dataset(tmp_path / "t", {"r01": (ideal.frame(i) for i in range(n))})
    gt_d, gt_t = (ground_truth_from_dataset(tmp_path / k, ["r01"], 0.8) for k in ("d", "t"))
    assert np.array_equal(gt_d.cell_ids, gt_t.cell_ids) and np.array_equal(gt_d.classes, gt_t.classes)


def test_bad_camera_and_drift_settings_are_clear_errors(tmp_path, capsys):
    for bad in (dict(gain=1.5), dict(gamma=-0.1), dict(low_res_share=2.0), dict(low_res_scale=0.0)):
        with pytest.raises(ValueError, match="CameraSpread"):
            CameraSpread(**bad)
    with pytest.raises(ValueError, match="DriftConfig.random_walk_pct"):
        DriftConfig(random_walk_pct=-1.0)
    for argv in (["--set", "cameras.gain=2"], ["--drift", "-1"], ["--set", "cameras.colour=1"],
                 ["--cameras", "wild"]):
        with pytest.raises(SystemExit) as e:
            make_world_main(["--out", str(tmp_path / "w"), *argv])
        assert e.value.code == 2
    assert "cameras" in capsys.readouterr().err
