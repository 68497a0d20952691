"""The team camera calibration: offsets recovered from matched topics' colours and from the cells robots share,
groups kept apart, the robots' cell and topic colours from their frames (flat-fielded), the frames corrected per
stream, and the passes of train_dataset."""
from dataclasses import replace

import numpy as np
import pytest

import eval.runcache as runcache
from data.types import Camera, Frame
from eval.cameracal import (CalibrationConfig, camera_offsets, evidence, fit_offsets, label_colours, linked_groups,
                            shared_cells, with_offsets)
from eval.runcache import RunConfig, train_dataset
from models.cells import cell_keys, pack_cells
from models.photometric import LOG_LEVELS, PhotometricConfig, normalise_frames, offset_luts
from models.topic_colours import cell_log_colours, topic_means

RNG = np.random.default_rng(3)


def _team(true_b, labels_of, mu):
    """M, W of robots whose label l has log colour mu[l] + their offset, for the labels each one holds."""
    R, m = len(true_b), len(mu)
    M, W = np.zeros((R, m, 3)), np.zeros((R, m))
    for r, ls in enumerate(labels_of):
        for lab in ls:
            M[r, lab], W[r, lab] = mu[lab] + true_b[r], 1000.0
    return M, W


def test_offsets_are_recovered_up_to_the_team_mean():
    true_b = RNG.normal(0, 0.25, (5, 3))
    mu = RNG.normal(-1.0, 0.3, (4, 3))
    M, W = _team(true_b, [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)], mu)
    b = fit_offsets(M, W, prior=1e-6)
    assert np.allclose(b, true_b - true_b.mean(axis=0), atol=1e-3)


def test_each_linked_group_keeps_its_own_mean_and_a_lone_robot_its_camera():
    true_b = np.array([[0.3, 0.0, -0.3], [-0.1, 0.2, 0.1], [0.5, 0.5, 0.5], [0.4, 0.4, 0.4], [0.2, -0.2, 0.0]])
    mu = RNG.normal(-1.0, 0.3, (5, 3))
    M, W = _team(true_b, [(0,), (0, 1), (2, 3), (3,), (4,)], mu)   # {0, 1}, {2, 3} and robot 4 alone
    assert list(linked_groups(W)) == [0, 0, 1, 1, -1]
    b = fit_offsets(M, W, prior=1e-6)
    assert np.allclose(b[:2], true_b[:2] - true_b[:2].mean(axis=0), atol=1e-3)
    assert np.allclose(b[2:4], true_b[2:4] - true_b[2:4].mean(axis=0), atol=1e-3)
    assert np.array_equal(b[4], np.zeros(3))


def test_offsets_within_the_tolerance_are_not_corrected_and_labels_of_one_robot_compare_nothing():
    mu = np.array([[-1.0, -0.9, -1.1], [-0.6, -0.7, -0.5], [-1.4, -1.2, -1.0]])
    colours = [mu + d for d in (np.array([0.3, 0.3, 0.3]), np.array([-0.3, -0.3, -0.3]), np.zeros(3))]
    pixels = [np.array([500.0, 500.0, 500.0])] * 3
    tables = [np.array([0, 1, -1]), np.array([0, 1, 2]), np.array([0, -1, 2])]
    M, W = label_colours(colours, pixels, tables)
    assert M.shape == (3, 3, 3) and W[0, 2] == 0 and np.allclose(M[1, 2], mu[2] - 0.3)
    cfg = CalibrationConfig(tolerance=0.1, prior=1e-6)
    b = camera_offsets(*evidence(colours, pixels, tables, cfg), cfg)
    assert np.allclose(b[0], 0.3, atol=1e-3) and np.allclose(b[1], -0.3, atol=1e-3)
    assert np.array_equal(b[2], np.zeros(3))                         # |0.0| within the tolerance
    few = camera_offsets(*evidence(colours, [np.full(3, 50.0)] * 3, tables, CalibrationConfig()), CalibrationConfig())
    # (every label under min_pixels)
    assert not few.any()


def _flat_frame(colour, stream="r00", index=0):
    """A camera 2 m above a flat floor looking straight down, the image one colour."""
    cam = Camera(32, 24, 20.0, 20.0, 16.0, 12.0)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])                    # optical axis down
    pose[:3, 3] = (5.0, 5.0, 2.4)                                # the floor at z 0.4: inside one cell layer
    rgb = np.broadcast_to(np.asarray(colour, np.uint8), (24, 32, 3)).copy()
    return Frame(rgb=rgb, depth=np.full((24, 32), 2.0, np.float32), labels=None, pose=pose, camera=cam, t=float(index),
                 index=index, stream=stream)


def test_topic_colours_are_the_mean_log_colour_of_each_topics_cells():
    fr = _flat_frame((200, 100, 50))
    floor = np.unique(pack_cells(cell_keys(np.array([[x, y, 0.4] for x in np.arange(0.0, 10.0, 0.1)
                                                        for y in np.arange(0.0, 10.0, 0.1)]), 0.8)))
    topics = np.arange(len(floor)) % 2                          # two topics, a third never used
    mean, n = topic_means(*cell_log_colours([fr], floor)[:2], topics, 3)
    assert n[0] > 0 and n[1] > 0 and n[2] == 0 and n.sum() == 6 * 8
    assert np.allclose(mean[:2], LOG_LEVELS[[200, 100, 50]]) and not mean[2].any()
    none, n0 = topic_means(*cell_log_colours([fr], floor[:0])[:2], topics[:0], 3)   # outside the map: nowhere
    assert not n0.any() and not none.any()
    with pytest.raises(ValueError, match="topics outside"):
        topic_means(*cell_log_colours([fr], floor)[:2], topics + 2, 3)


def test_shared_cells_link_robots_the_labels_leave_apart_and_outweigh_the_labels():
    ids = [np.array([5, 1, 2, 9]), np.array([2, 7, 1]), np.array([8, 9])]
    true_b = [np.array([0.2, 0.0, -0.1]), np.array([-0.2, 0.1, 0.0]), np.array([0.0, -0.1, 0.1])]
    place = {1: -1.0, 2: -0.5, 5: -0.7, 7: -0.9, 8: -1.2, 9: -0.8}
    means = [np.array([place[c] + b for c in i]) for i, b in zip(ids, true_b)]
    pixels = [np.full(len(i), 100.0) for i in ids]
    pixels[0][3] = 10.0                                      # robot 0 saw cell 9 too little: robot 2 shares none
    M, W = shared_cells(ids, means, pixels, min_pixels=50)
    assert M.shape == (3, 2, 3) and (W > 0).sum(axis=0).tolist() == [2, 2] and not W[2].any()
    assert np.allclose(M[0, 0], place[1] + true_b[0]) and np.allclose(M[1, 1], place[2] + true_b[1])
    # one label of 50× their shared pixels, held by robots 0 and 1, says the opposite offsets: the cells decide
    colours = [np.array([[-1.0, -1.0, -1.0]]) + d for d in (-true_b[0], -true_b[1], np.zeros(3))]
    tables = [np.array([0]), np.array([0]), np.array([-1])]
    cfg = CalibrationConfig(tolerance=0.0, prior=1e-6)
    b = camera_offsets(*evidence(colours, [np.array([1e4])] * 3, tables, cfg, (M, W)), cfg)
    assert np.allclose(b[:2], np.array(true_b[:2]) - np.mean(true_b[:2], axis=0), atol=0.02) and not b[2].any()
    with pytest.raises(ValueError, match="twice"):
        shared_cells([np.array([1, 1])], [np.zeros((2, 3))], [np.ones(2)], 1)


def test_cell_colours_are_flat_fielded_by_the_streams_own_light_fall_off():
    fr = _flat_frame((120, 120, 120))
    fr.rgb[:, 16:] = 60                                       # the image's right half half as bright, every frame
    floor = np.unique(pack_cells(cell_keys(np.array([[x, y, 0.4] for x in np.arange(0.0, 10.0, 0.1)
                                                        for y in np.arange(0.0, 10.0, 0.1)]), 0.8)))
    means, n, field = cell_log_colours([fr], floor, regions=(1, 2))
    seen = n > 0
    assert seen.sum() > 1 and np.ptp(means[seen, 0]) > 0.5              # raw: bright and dark cells
    assert np.ptp((means - field)[seen, 0]) < 1e-6                      # flat-fielded: one floor, one colour


def test_camera_offsets_correct_their_own_stream_only():
    a, b = _flat_frame((100, 100, 100), "r00"), _flat_frame((100, 100, 100), "r01")
    cfg = PhotometricConfig(camera_offsets=(("r00", np.log(2.0), 0.0, -np.log(2.0)),))
    assert not cfg.off and PhotometricConfig().off
    out = list(normalise_frames([a, b], cfg))
    assert tuple(out[0].rgb[0, 0]) == (50, 100, 200) and np.array_equal(out[1].rgb, b.rgb)
    assert np.array_equal(offset_luts([0.0, 0.0, 0.0])[0], np.arange(256))   # no offset: every level kept
    for bad in [(("r00", 0.1, 0.1),), (("r00", 0.1, 0.1, 9.0),), (("r00", 0, 0, 0), ("r00", 0, 0, 0))]:
        with pytest.raises(ValueError, match="camera_offsets"):
            PhotometricConfig(camera_offsets=bad)
    with pytest.raises(ValueError, match="passes"):
        CalibrationConfig(passes=-1)
    held = with_offsets(PhotometricConfig(), {"r00": np.array([2.0, -0.2, -3.0])})   # passes that added up
    assert held.camera_offsets == (("r00", 1.3862, -0.2, -1.3862),)


def test_train_dataset_runs_a_pass_per_correction_and_stops_when_nothing_is_left(monkeypatch, tmp_path):
    passes, fits = [], iter([{"r00": np.array([0.3, 0.0, 0.0]), "r01": np.zeros(3)},
                             {"r00": np.array([0.05, 0.0, 0.0]), "r01": np.zeros(3)},
                             {"r00": np.zeros(3), "r01": np.zeros(3)}])

    def fake_pass(dataset, cfg, progress, with_single):
        passes.append((cfg.robot.photometric.camera_offsets, with_single))
        return runcache.DatasetRuns("w", tmp_path, 0.8, {}, {}, object() if with_single else None, [])
    monkeypatch.setattr(runcache, "_train_pass", fake_pass)
    monkeypatch.setattr(runcache, "team_camera_offsets", lambda dataset, runs, cfg: next(fits))
    runs = train_dataset(tmp_path, replace(RunConfig(), calibration=CalibrationConfig(passes=3)), lambda s: None)
    assert [p[1] for p in passes] == [False, False, False, True]   # the single robot once, on the final cameras
    assert passes[0][0] == () and passes[1][0] == (("r00", 0.3, 0.0, 0.0), ("r01", 0.0, 0.0, 0.0))
    assert passes[3][0] == (("r00", 0.35, 0.0, 0.0), ("r01", 0.0, 0.0, 0.0))   # the fits add up
    assert runs.camera_offsets == {"r00": (0.35, 0.0, 0.0), "r01": (0.0, 0.0, 0.0)}
    passes.clear()
    train_dataset(tmp_path, replace(RunConfig(), calibration=CalibrationConfig(passes=0)), lambda s: None)   # off
    assert passes == [((), True)]
