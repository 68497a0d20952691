import numpy as np
import pytest

from eval.fusion import fuse_snapshots, merge_own_topics
from eval.interleave import interleaved_groups, interleaving, label_contacts
from eval.methods import FusionConfig
from eval.metrics import CellGroundTruth, score_map
from models.cells import offset_ids, pack_cells, unpack_cells
from train.snapshot import LocalMap, Snapshot, TopicDescriptor

RNG = np.random.default_rng(3)


def grid(n=20):
    """An n × n patch of seafloor cells (z = 0) and their (x, y)."""
    xy = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    return pack_cells(np.c_[xy, np.zeros(len(xy), np.int64)]), xy


def test_offset_ids_match_packing_and_stop_at_the_range_end():
    keys = RNG.integers(-1000, 1000, (300, 3))
    offs = np.array([[1, -1, 0], [0, 0, -1], [-3, 2, 5]])
    assert (offset_ids(pack_cells(keys), offs) == np.stack([pack_cells(keys + o) for o in offs], 1)).all()
    end = (1 << 20) - 1
    got = offset_ids(pack_cells(np.array([[end, 0, 0]])), np.array([[1, 0, 0], [-1, 0, 0]]))
    assert got[0, 0] == -1 and unpack_cells(got[0, 1:]).tolist() == [[end - 1, 0, 0]]


def test_contacts_count_every_neighbour_pair_once_per_order():
    ids, xy = grid(3)
    c = label_contacts(ids, np.zeros(len(ids), np.int64), 1)
    # a 3 × 3 patch: corners have 3 neighbours, edges 5, the centre 8
    assert c[0, 0] == 4 * 3 + 4 * 5 + 8


def test_interleaved_labels_merge_and_labels_that_meet_along_a_boundary_do_not():
    ids, xy = grid(20)
    halves = (xy[:, 0] >= 10).astype(np.int64)                        # two terrains side by side
    speckled = np.where(RNG.random(len(ids)) < 0.4, 2, halves)        # the left terrain also has a second look
    speckled[halves == 1] = 1
    mix = interleaving(label_contacts(ids, speckled, 3))
    assert mix[0, 2] > 0.35 > mix[0, 1]
    table = interleaved_groups(ids, speckled, threshold=0.35, min_share=0.02)
    assert table.tolist() == [0, 1, 0]
    assert interleaved_groups(ids, speckled, threshold=0.0, min_share=0.02).tolist() == [0, 1, 2]


def test_a_label_below_the_minimum_share_is_left_alone():
    ids, xy = grid(20)
    labels = (xy[:, 0] >= 10).astype(np.int64)
    labels[[0, 45, 90]] = 2                                               # three scattered cells
    assert interleaved_groups(ids, labels, 0.35, min_share=0.02).tolist() == [0, 1, 2]
    assert interleaved_groups(ids, labels, 0.35, min_share=0.0)[2] in (0, 1)


_BASE = RNG.dirichlet(np.full(40, 0.1), size=2)
# the left terrain's two looks, then the right terrain (shared by every robot)
TERRAIN_LOOKS = np.stack([_BASE[0] + 0.9 * RNG.dirichlet(np.full(40, 0.1)),
                          _BASE[0] + 0.9 * RNG.dirichlet(np.full(40, 0.1)), _BASE[1]])


def _split_terrain_robot(name, ids, xy):
    """A robot that saw two terrains (left, right) and split the left one over two topics whose words differ
    (a texture with two looks), mixed cell by cell."""
    tw = TERRAIN_LOOKS * 1000 + RNG.random(TERRAIN_LOOKS.shape)
    right = xy[:, 0] >= 10
    topic = np.where(right, 2, np.where(RNG.random(len(ids)) < 0.5, 0, 1))
    theta = np.full((len(ids), 3), 0.01, np.float32)
    theta[np.arange(len(ids)), topic] = 1.0
    return Snapshot(name, 10, 1.0, "v", 0.8, TopicDescriptor(tw.astype(np.float32), tw.sum(1).astype(np.float32)),
                    LocalMap(ids, np.zeros((len(ids), 3)), np.ones(len(ids), np.float32), theta))


def test_fusion_and_the_single_robot_merge_a_terrain_split_over_interleaved_topics():
    ids, xy = grid(20)
    gt = CellGroundTruth(np.sort(ids), (unpack_cells(np.sort(ids))[:, 0] >= 10).astype(np.int64))
    snap = _split_terrain_robot("r0", ids, xy)
    off = FusionConfig(interleave_threshold=0.0)
    assert fuse_snapshots([snap], "clear-corr-0.65", off).num_labels == 3
    on = fuse_snapshots([snap], "clear-corr-0.65", FusionConfig())
    assert on.num_labels == 2 and score_map(on.cell_ids, on.labels, gt).ami == pytest.approx(1.0)
    merged = merge_own_topics(snap)
    assert merged.descriptor.num_topics == 2
    assert score_map(merged.local_map.cell_ids, merged.local_map.labels(), gt).ami == pytest.approx(1.0)
    assert fuse_snapshots([snap], "clear-cos-0.75").num_labels == 3   # the paper's method is left as it is


def test_fusion_config_refuses_interleave_settings_out_of_range():
    with pytest.raises(ValueError, match="interleave"):
        FusionConfig(interleave_threshold=1.5)
    with pytest.raises(ValueError, match="interleave"):
        FusionConfig(interleave_min_share=-0.1)


def test_flowback_sends_one_team_topic_for_the_split_terrain():
    import scipy.sparse as sp
    from eval.fusion import fuse_with_team_topics
    ids, xy = grid(20)
    gt = CellGroundTruth(np.sort(ids), (unpack_cells(np.sort(ids))[:, 0] >= 10).astype(np.int64))
    snaps = [_split_terrain_robot(f"r{i}", ids, xy) for i in range(2)]
    docs = []
    for s in snaps:   # each cell's words drawn from its topic's distribution
        p = s.descriptor.topic_word / s.descriptor.topic_word.sum(1, keepdims=True)
        docs.append(sp.csr_matrix(np.stack([RNG.multinomial(60, p[k] / p[k].sum()) for k in s.local_map.labels()])))
    fused, team = fuse_with_team_topics(snaps, docs)
    assert team.num_topics == 2 and fused.num_labels == 2
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)
