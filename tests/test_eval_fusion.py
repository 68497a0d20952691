import numpy as np
import pytest

from eval.fusion import FusedMap, fuse_snapshots, merge_own_topics
from eval.methods import get
from eval.metrics import CellGroundTruth, score_map
from train.snapshot import LocalMap, Snapshot, TopicDescriptor

V, CLASSES = 60, 4
RNG = np.random.default_rng(0)
PHI = RNG.dirichlet(np.full(V, 0.05), size=CLASSES)  # one well-separated word distribution per class


def _robot(name, cells, classes, perm, extra_unused=0, dup=None, vocab="v1"):
    """A robot whose topic perm[c] describes class c; optional duplicate topic and never-used topics."""
    K = CLASSES + extra_unused + (1 if dup is not None else 0)
    tw = np.zeros((K, V))
    tw[perm] = PHI * 1000 + RNG.random((CLASSES, V))
    theta = np.full((len(cells), K), 0.01)
    theta[np.arange(len(cells)), perm[classes]] = 1.0
    if dup is not None:  # topic K-1 duplicates the topic of class `dup` and wins half of its cells
        tw[K - 1] = PHI[dup] * 800 + RNG.random(V)
        half = np.flatnonzero(classes == dup)[::2]
        theta[half, K - 1] = 2.0
    w = tw.sum(1)
    coords = np.zeros((len(cells), 3))
    return Snapshot(name, 10, 1.0, vocab, 0.8, TopicDescriptor(tw.astype(np.float32), w.astype(np.float32)),
                    LocalMap(cells, coords, np.ones(len(cells), np.float32), theta.astype(np.float32)))


def _world(n=200):
    cells = np.arange(n, dtype=np.int64)
    return cells, CellGroundTruth(cells, cells % CLASSES)


def test_clear_recovers_permuted_topics_where_id_fails():
    cells, gt = _world()
    snaps = [_robot(f"r{i}", cells, gt.classes, RNG.permutation(CLASSES), extra_unused=2) for i in range(4)]
    for m in ("clear-cos-0.75", "clear-to-0.75", "clear-corr-auto", "clear-corr-0.65", "hungarian-l2", "hungarian-cos", "spectral"):
        f = fuse_snapshots(snaps, m)
        assert len(f.cell_ids) == 4 * len(cells)  # every robot's cells are kept
        assert score_map(f.cell_ids, f.labels, gt).ami == pytest.approx(1.0), m
    assert score_map(*_cells_labels(fuse_snapshots(snaps, "id")), gt).ami < 0.9


def _cells_labels(f: FusedMap):
    return f.cell_ids, f.labels


def test_auto_merges_a_robots_duplicate_topics():
    cells, gt = _world()
    snaps = [_robot("r0", cells, gt.classes, np.arange(CLASSES), dup=1),
             _robot("r1", cells, gt.classes, np.array([2, 3, 0, 1]))]
    assert score_map(*_cells_labels(fuse_snapshots(snaps, "clear-corr-auto")), gt).ami == pytest.approx(1.0)
    merged = merge_own_topics(snaps[0])
    assert merged.descriptor.num_topics == CLASSES
    assert score_map(merged.local_map.cell_ids, merged.local_map.labels(), gt).ami == pytest.approx(1.0)


def test_deduplicated_keeps_one_label_per_cell():
    cells, gt = _world(40)
    snaps = [_robot(f"r{i}", cells, gt.classes, RNG.permutation(CLASSES)) for i in range(3)]
    d = fuse_snapshots(snaps, "clear-cos-0.75").deduplicated()
    assert d.cell_ids.tolist() == cells.tolist()
    assert score_map(d.cell_ids, d.labels, gt).ami == pytest.approx(1.0)


def test_fusion_refuses_mismatched_vocabulary_and_unknown_methods():
    cells, gt = _world(20)
    a = _robot("a", cells, gt.classes, np.arange(CLASSES))
    b = _robot("b", cells, gt.classes, np.arange(CLASSES), vocab="other")
    with pytest.raises(ValueError, match="vocabulary mismatch"):
        fuse_snapshots([a, b], "clear-cos-0.75")
    with pytest.raises(ValueError, match="unknown method"):
        get("clear-xx-0.3")
    with pytest.raises(ValueError, match="no snapshots"):
        fuse_snapshots([], "id")


def test_the_registry_builds_pattern_methods_and_the_table_lists_them():
    from eval.matching import match_topics
    from eval.methods import REGISTRY, get
    from eval.report import table1
    assert [m.name for m in REGISTRY][:3] == ["id", "hungarian-l1", "hungarian-l2"]
    m = get("clear-hellinger-0.6")
    assert (m.matching, m.single, m.needs) == ("clear-hellinger-0.6", False, frozenset())
    from eval.matching import matching
    assert (matching(m.matching).metric, matching(m.matching).tau) == ("hellinger", 0.6)
    d = np.array([[5.0, 1, 0, 0], [0, 0, 1, 5]])
    labels = match_topics([d, d[::-1].copy()], "clear-hellinger-0.6")
    assert labels[0] == labels[3] and labels[1] == labels[2] and labels[0] != labels[1]
    res = {"datasets": {"w": {"ami": {"clear-hellinger-0.6": {"2": {"mean": 0.5, "std": 0.0}}}}}}
    assert "| CLEAR, τ = 0.6 | hellinger | 0.500 (0.000) |" in table1(res)


def test_unique_pairs_is_numpy_unique_of_stacked_rows():
    from eval.fusion import unique_pairs
    rng = np.random.default_rng(5)
    for n in (1, 7, 5000):
        a, b = rng.integers(-3, 400, n), rng.integers(0, 9, n)
        pairs, inv = np.unique(np.stack([a, b], 1), axis=0, return_inverse=True)
        got, got_inv = unique_pairs(a, b)
        assert np.array_equal(got, pairs) and np.array_equal(got_inv, inv.ravel())
    a = rng.choice(np.array([-2 ** 62, -5, 0, 3, 2 ** 61, 2 ** 62 + 7]), 500)   # packed cell ids span int64
    b = rng.integers(-1, 4, 500)
    pairs, inv = np.unique(np.stack([a, b], 1), axis=0, return_inverse=True)
    got, got_inv = unique_pairs(a, b)
    assert np.array_equal(got, pairs) and np.array_equal(got_inv, inv.ravel())


def test_the_fleet_fuses_with_the_recommended_matching():
    # train/ cannot import eval/, so the fleet spells the name out; this keeps the two from drifting apart
    from eval.methods import RECOMMENDED
    from train.fleet.config import FleetConfig
    assert FleetConfig().fusion_method == RECOMMENDED
    from eval.matching import matching
    assert matching(get(RECOMMENDED).matching).tau == float(RECOMMENDED.rsplit("-", 1)[1])
