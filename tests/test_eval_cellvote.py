"""The shared-cell vote: only cells several robots label differently move, to their block's weighted label."""
import numpy as np

from eval.cellvote import vote_shared_cells
from eval.matching import FusionConfig
from models.cells import pack_cells


def test_only_disagreeing_shared_cells_take_their_blocks_vote():
    keys = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 0, 0), (9, 9, 0), (9, 9, 0), (5, 5, 0)]
    ids = pack_cells(np.array(keys))
    labels = np.array([3, 3, 3, 7, 4, 4, 8])        # (1, 0, 0): robots disagree; (9, 9, 0): they agree
    weights = np.array([1.0, 1.0, 1.0, 5.0, 1.0, 1.0, 1.0])
    out = vote_shared_cells(ids, labels, weights)
    # the block of (1, 0, 0): label 3 weighs 3, label 7 weighs 5 → both rows of the cell take 7; nothing else moves
    assert out.tolist() == [3, 7, 3, 7, 4, 4, 8]
    weights[3] = 2.0
    assert vote_shared_cells(ids, labels, weights).tolist() == [3, 3, 3, 3, 4, 4, 8]
    assert labels.tolist() == [3, 3, 3, 7, 4, 4, 8]                       # the input is not changed


def test_disjoint_maps_are_left_exactly_and_the_vote_is_off_by_default():
    ids = pack_cells(np.array([(i, j, 0) for i in range(4) for j in range(4)]))
    labels = np.arange(16) % 3
    assert vote_shared_cells(ids, labels, np.ones(16)) is labels
    assert vote_shared_cells(ids[:0], labels[:0], np.ones(0)).size == 0
    assert FusionConfig().shared_cell_vote is False
