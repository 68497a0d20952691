import numpy as np
import pytest

from data.types import Camera, Frame
from eval.metrics import (CellGroundTruth, cell_ground_truth, error_ratio, majority_vote, score_map, speckle,
                          track_axes)
from models.cells import cell_keys, pack_cells

CAM = Camera(40, 30, 20.0, 20.0, 20.0, 15.0)


def _down_frame(x, y, labels, alt=4.0, index=0):
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z looks down (world -z)
    pose[:3, 3] = [x, y, alt]
    return Frame(np.zeros((30, 40, 3), np.uint8), np.full((30, 40), alt, np.float32), pose, CAM, labels, 0.0, index)


def test_majority_vote_picks_most_pixels():
    votes = np.array([[7, 1, 5], [7, 2, 9], [3, 0, 1], [7, 1, 5]])  # cell 7: class 1 has 10 votes, class 2 has 9
    gt = majority_vote(votes)
    assert gt.cell_ids.tolist() == [3, 7] and gt.classes.tolist() == [0, 1]


def test_ground_truth_from_frames_matches_geometry():
    labels = np.zeros((30, 40), np.int32)
    labels[:, 20:] = 1  # right half of the image is class 1: world x > camera x
    labels[:2, :2] = -1  # unlabelled pixels are ignored
    gt = cell_ground_truth([_down_frame(10.0, 10.0, labels)], cell_size=1.0, stride=2)
    centres_x = np.floor(10.0 + np.array([-3.5, 3.5]))
    ids = pack_cells(cell_keys(np.array([[centres_x[0] + 0.5, 10.5, 0.1], [centres_x[1] + 0.5, 10.5, 0.1]]), 1.0))
    assert gt.lookup(ids).tolist() == [0, 1]
    assert gt.lookup(np.array([12345])).tolist() == [-1]


def test_frames_without_labels_add_nothing():
    gt = cell_ground_truth([_down_frame(0, 0, None)], cell_size=0.8)
    assert len(gt.cell_ids) == 0


def test_score_map_perfect_and_permuted_and_missing_cells():
    gt = CellGroundTruth(np.arange(100), np.repeat(np.arange(4), 25))
    perm = np.array([2, 0, 3, 1])[gt.classes]
    s = score_map(np.arange(100), perm, gt)
    assert s.ami == 1.0 and s.n_cells == 100
    ids = np.concatenate([np.arange(100), [1000, 1001]])  # cells without ground truth are left out
    assert score_map(ids, np.concatenate([perm, [0, 0]]), gt).n_cells == 100
    rnd = np.random.default_rng(0).integers(0, 4, 100)
    assert abs(score_map(np.arange(100), rnd, gt).ami) < 0.1


def _grid(n=6):
    """An n × n grid of cells at z = 0: ids and each cell's x, y index."""
    x, y = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return pack_cells(np.stack([x.ravel(), y.ravel(), np.zeros(n * n, np.int64)], 1)), x.ravel(), y.ravel()


def test_speckle_of_a_checkerboard_a_clean_map_and_stripes():
    ids, x, y = _grid()
    truth = np.zeros(len(ids), np.int64)
    board = speckle(ids, (x + y) % 2, truth)
    assert board["all"] == 1.0 and board["pairs"]["all"] == 2 * 6 * 5   # every neighbouring pair differs
    assert speckle(ids, np.full(len(ids), 3), truth)["all"] == 0.0
    rows = [np.stack([np.linspace(0.0, 6.0, 20), np.full(20, yc)], 1) for yc in (0.5, 2.5, 4.5)]   # tracks along x
    axes = track_axes(ids, 1.0, rows)
    assert (axes == 0).all()
    stripes = speckle(ids, y, truth, axes)   # one label per row of constant y: stripes along x, the tracks' way
    assert stripes["along"] == 0.0 and stripes["across"] == 1.0 and stripes["all"] == 0.5
    assert stripes["pairs"] == {"all": 60, "along": 30, "across": 30}
    assert speckle(ids, y, truth)["along"] is None   # no tracks: no split


def test_speckle_counts_only_pairs_of_one_true_class_and_one_level():
    ids, x, y = _grid()
    truth = (x >= 3).astype(np.int64)   # two classes split at x = 3
    assert speckle(ids, truth * 7, truth)["all"] == 0.0   # labels that change only where the class does: no speckle
    s = speckle(ids, truth, np.where(x == 0, -1, truth))   # unlabelled cells are left out
    assert s["pairs"]["all"] == 60 - 6 - 6 - 5   # less the pairs across the class edge, to x = 0, inside x = 0
    above = pack_cells(np.stack([x, y, np.ones_like(x)], 1))   # a level up: not a neighbour in x or y
    both = speckle(np.concatenate([ids, above]), np.concatenate([np.zeros(36), np.ones(36)]), np.zeros(72))
    assert both["all"] == 0.0 and both["pairs"]["all"] == 120
    assert speckle([], [], [])["all"] is None
    with pytest.raises(ValueError, match="duplicate"):
        speckle(np.concatenate([ids, ids[:1]]), np.zeros(37), np.zeros(37))
    with pytest.raises(ValueError, match="one of each"):
        speckle(ids, np.zeros(5), truth)


def test_track_axes_follow_a_lawnmower_and_its_turns():
    ids, x, y = _grid(10)
    lane = lambda yc, x0, x1: np.stack([np.linspace(x0, x1, 21), np.full(21, yc)], 1)  # noqa: E731
    turn = np.stack([np.full(5, 9.5), np.linspace(1.5, 7.5, 5)], 1)   # a leg along y at the east edge
    path = np.concatenate([lane(0.5, 0.0, 9.0), turn, lane(8.5, 9.0, 0.0)])
    axes = track_axes(ids, 1.0, [path, np.zeros((1, 2))])   # a one-pose track has no direction
    assert axes[(x == 4) & (y == 0)] == 0 and axes[(x == 9) & (y == 4)] == 1 and axes[(x == 4) & (y == 9)] == 0
    assert (track_axes(ids, 1.0, []) == -1).all() and (track_axes(ids, 1.0, [np.ones((4, 2))]) == -1).all()


def test_error_ratio_divides_by_the_best_single_robot():
    assert error_ratio(0.9, [0.6, 0.8]) == pytest.approx(0.5)   # 0.1 ÷ 0.2
    assert error_ratio(0.5, [0.75, float("nan")]) == pytest.approx(2.0)   # worse than one robot: above 1
    assert error_ratio(0.9, []) is None and error_ratio(0.9, [float("nan")]) is None
    assert error_ratio(float("nan"), [0.5]) is None and error_ratio(0.9, [1.0]) is None
