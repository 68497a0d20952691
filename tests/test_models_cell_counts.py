import numpy as np
import pytest
import torch

from data.geometry import pixel_grid
from data.types import Camera, Frame
from models.cell_counts import CellConfig, CellMap, count_frame_words
from models.cells import neighbour_ids, pack_cells
from models.vocabulary import visual_word_ids
from models.words import Words
from synthetic_frames import down_pose

CAM = Camera(16, 16, fx=16.0, fy=16.0, cx=8.0, cy=8.0)


def frame(depth=2.0, x=0.0):
    d = np.full((16, 16), depth, np.float32)
    return Frame(np.zeros((16, 16, 3), np.uint8), d, down_pose(x, 0.0, 2.3), CAM, None, 0.0, 0)


def words(V=5):
    pix = np.tile(pixel_grid(CAM, 8), (2, 1)).astype(np.float32)
    return Words(pix, np.arange(8) % V)


def test_counts_go_to_the_right_cells():
    cc = count_frame_words(words(), frame(), 5, CellConfig(cell_size=0.8))
    # 2×2 blocks at ±0.5 m around the camera on the floor z=0.3 → 4 cells, 2 words each
    assert len(cc.cell_ids) == 4 and cc.counts.sum() == 8
    assert np.allclose(cc.coords[:, 2], 0.4)
    assert np.all(np.asarray(cc.counts.sum(axis=1)).ravel() == 2)


def test_revisits_accumulate_without_new_cells():
    m = CellMap(5, 0.8, capacity=2)
    cc = count_frame_words(words(), frame(), 5)
    r1 = m.add(cc)
    r2 = m.add(cc)
    assert np.array_equal(r1, r2) and len(m) == 4
    assert m.counts.sum() == 16
    cc2 = count_frame_words(words(), frame(x=0.8), 5)     # shifted one cell: 2 old + 2 new cells
    m.add(cc2)
    assert len(m) == 6 and m.counts.sum() == 24
    assert np.array_equal(m.rows_of(np.array([pack_cells(np.array([[99, 99, 99]]))[0]])), [-1])
    st = CellMap.from_state(m.state())
    assert np.array_equal(st.ids, m.ids) and np.array_equal(st.counts, m.counts)


def test_neighbour_counts_sum_cross_neighbours():
    m = CellMap(5, 0.8)
    m.add(count_frame_words(words(), frame(), 5))
    nb = m.neighbour_counts(np.arange(len(m)), 1)
    # in a 2×2 square every cell has exactly 2 cross neighbours in the map, 2 words each
    assert np.all(nb.sum(axis=1) == 4)
    assert neighbour_ids(m.ids[:1], 1).shape == (1, 6)


def test_no_depth_gives_no_cells_and_bad_shapes_raise():
    assert len(count_frame_words(words(), frame(depth=0.0), 5).cell_ids) == 0
    f = frame()
    f.depth = f.depth[:8]
    with pytest.raises(ValueError, match="depth"):
        count_frame_words(words(), f, 5)
    with pytest.raises(ValueError, match="word ids"):
        count_frame_words(words(), frame(), 3)


def test_nan_features_get_no_word():
    f = torch.randn(4, 6)
    f[1, 2] = float("nan")
    ids = visual_word_ids(f, torch.zeros(6), torch.eye(6), torch.randn(3, 6))
    assert ids[1] == -1 and (ids[[0, 2, 3]] >= 0).all()
