import numpy as np

from data.types import Camera, Frame
from eval.metrics import CellGroundTruth, cell_ground_truth, majority_vote, score_map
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
