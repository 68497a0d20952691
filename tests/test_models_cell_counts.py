import numpy as np
import pytest
import torch

from data.geometry import pixel_grid
from data.types import Camera, Frame
from models.cell_counts import CellConfig, CellMap, count_frame_words
from models.cells import grid_neighbours, neighbour_ids, pack_cells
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
    assert m.csr().sum() == 16 and m.dense(r1).sum() == 16
    cc2 = count_frame_words(words(), frame(x=0.8), 5)     # shifted one cell: 2 old + 2 new cells
    m.add(cc2)
    assert len(m) == 6 and m.csr().sum() == 24 and m.word_totals().sum() == 24 and m.word_frequency().sum() == 24
    assert np.array_equal(m.rows_of(np.array([pack_cells(np.array([[99, 99, 99]]))[0]])), [-1])
    st = CellMap.from_state(m.state())
    assert np.array_equal(st.ids, m.ids) and np.array_equal(st.csr().toarray(), m.csr().toarray())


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


def random_frames(rng, n_frames=40, V=7):
    """CellCounts of frames that revisit cells of a 6×6×2 grid at random (a dense reference is easy to keep)."""
    from models.cell_counts import CellCounts
    import scipy.sparse as sp
    for _ in range(n_frames):
        keys = np.unique(rng.integers(0, [6, 6, 2], (rng.integers(1, 12), 3)), axis=0)
        ids = pack_cells(keys)
        dense = rng.integers(0, 3, (len(ids), V)) * (rng.random((len(ids), V)) < 0.4)
        yield CellCounts(ids, np.zeros((len(ids), 3)), sp.csr_matrix(dense.astype(np.float32)))


def test_sparse_map_agrees_with_a_dense_reference():
    rng, V = np.random.default_rng(0), 7
    m, ref, order = CellMap(V, 0.8, capacity=2), {}, []
    for cc in random_frames(rng, V=V):
        rows = m.add(cc)
        for i, c in zip(cc.cell_ids.tolist(), cc.counts.toarray()):
            if i not in ref:
                ref[i] = np.zeros(V)
                order.append(i)
            ref[i] += c
        assert np.array_equal(m.ids[rows], cc.cell_ids)
    dense = np.stack([ref[i] for i in order])
    assert np.array_equal(m.ids, order) and np.array_equal(m.csr().toarray(), dense)
    assert np.array_equal(m.dense(np.arange(len(m))[::-1]), dense[::-1])
    assert np.allclose(m.word_totals(), dense.sum(1)) and np.allclose(m.word_frequency(), dense.sum(0))
    nb = neighbour_ids(m.ids, 1)
    want_nb = np.stack([sum((ref[j] for j in row.tolist() if j in ref), np.zeros(V)) for row in nb])
    assert np.array_equal(m.neighbour_counts(np.arange(len(m)), 1), want_nb)
    assert np.allclose(m.documents(1, 0.5).toarray(), dense + 0.5 * want_nb)
    # the neighbour table from the cell ids alone is the map's own, in any order of the ids
    assert np.array_equal(grid_neighbours(m.ids), m._nb[: len(m)])
    perm = np.random.default_rng(1).permutation(len(m))
    nb_perm = grid_neighbours(m.ids[perm])
    assert np.array_equal(np.where(nb_perm >= 0, perm[np.maximum(nb_perm, 0)], -1), m._nb[: len(m)][perm])
    assert grid_neighbours(np.zeros(0, np.int64)).shape == (0, 6)
    back = CellMap.from_state(m.state())
    assert np.array_equal(back.ids, m.ids) and np.array_equal(back.csr().toarray(), dense)


def test_extend_keeps_first_seen_order_and_sums_repeats():
    rng, V = np.random.default_rng(1), 7
    frames = list(random_frames(rng, 25, V))
    one = CellMap(V, 0.8)
    for cc in frames:
        one.add(cc)
    import scipy.sparse as sp
    bulk = CellMap(V, 0.8)
    bulk.extend(np.concatenate([f.cell_ids for f in frames[:10]]), sp.vstack([f.counts for f in frames[:10]]))
    for cc in frames[10:]:
        bulk.add(cc)
    assert np.array_equal(bulk.ids, one.ids) and np.array_equal(bulk.csr().toarray(), one.csr().toarray())


def test_map_journal_rebuilds_the_map_from_a_base_and_segments(tmp_path):
    from train.mapstore import MapJournal
    rng, V = np.random.default_rng(2), 7
    m, j = CellMap(V, 0.8), MapJournal(tmp_path)
    lists = []
    for n, cc in enumerate(random_frames(rng, 60, V), start=1):
        m.add(cc)
        j.record(cc)
        if n % 5 == 0:
            lists.append(j.save(m, n))
            back = MapJournal(tmp_path).load(lists[-1], V, 0.8)
            assert np.array_equal(back.ids, m.ids) and np.array_equal(back.csr().toarray(), m.csr().toarray())
    assert any(len(f) > 1 for f in lists) and sum(len(f) == 1 for f in lists) > 1   # segments, then new bases
    on_disk = {p.name for p in tmp_path.glob("*.npz")}
    assert on_disk == set(lists[-1]) | set(lists[-2])                               # old files pruned
