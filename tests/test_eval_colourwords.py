"""The flow-back's colour-word translation: a robot's camera moves its colour words; the node learns it back."""
import numpy as np
import pytest
import scipy.sparse as sp

from eval.colourwords import channel_em, estimate_translations
from train.teamtopics import colour_blocks, translate
from eval.fusion import colour_translated, fuse_with_team_topics
from eval.matching import FusionConfig
from eval.metrics import CellGroundTruth, score_map
from train.snapshot import LocalMap, Snapshot, TopicDescriptor

BINS = (6, 5)            # the test vocabulary's colour blocks: its last 11 words
V, CLASSES = 30, 4


def shift_matrix(b: int) -> np.ndarray:
    """A camera that reads every colour word one bin up (the last bin stays)."""
    return np.eye(b)[np.minimum(np.arange(b) + 1, b - 1)]


def test_channel_em_recovers_a_shift_and_keeps_the_identity_where_robots_agree():
    rng = np.random.default_rng(0)
    P = rng.dirichlet(np.full(6, 0.5), size=10)
    w = rng.uniform(50, 200, 10)
    T = channel_em(P, P @ shift_matrix(6), w, prior=1e-3 * w.sum())
    assert np.allclose(T.sum(1), 1.0) and np.abs(P @ T - P @ shift_matrix(6)).max() < 0.02
    assert np.array_equal(T[:-1].argmax(1), np.arange(1, 6))
    same = channel_em(P, P, w, prior=0.03 * w.sum())
    assert np.diag(same).min() > 0.99


def test_translate_moves_only_the_colour_words_and_keeps_each_row_s_mass():
    rng = np.random.default_rng(1)
    x = rng.poisson(2.0, size=(7, V)).astype(np.float64)
    blocks = colour_blocks(V, BINS)
    ts = [shift_matrix(6), shift_matrix(5)]
    y = translate(x, ts, blocks)
    assert np.array_equal(y[:, :blocks[0].start], x[:, :blocks[0].start])
    assert np.allclose(y.sum(1), x.sum(1))
    assert np.allclose(translate(sp.csr_matrix(x), ts, blocks).toarray(), y)
    with pytest.raises(ValueError, match="do not fit"):
        colour_blocks(5, BINS)


def camera_team(shifted: bool, n=4, cells=80, seed=2):
    """n robots over the same CLASSES terrains; robot r0's camera reads every intensity word one bin up."""
    rng = np.random.default_rng(seed)
    phi = rng.dirichlet(np.full(V, 0.2), size=CLASSES)
    blocks = colour_blocks(V, BINS)
    snaps, docs = [], []
    for i in range(n):
        cls = np.arange(cells) % CLASSES
        counts = np.stack([rng.multinomial(300, phi[c]) for c in cls]).astype(np.float64)
        if shifted and i == 0:
            counts = translate(counts, [np.eye(6), shift_matrix(5)], blocks)
        perm = rng.permutation(CLASSES)
        theta = np.full((cells, CLASSES), 0.01)
        theta[np.arange(cells), perm[cls]] = 1.0
        tw = np.zeros((CLASSES, V))
        np.add.at(tw, perm[cls], counts)
        ids = np.arange(cells, dtype=np.int64) + 1000 * i
        snaps.append(Snapshot(f"r{i}", 10, 1.0, "v", 0.8, TopicDescriptor(tw.astype(np.float32), tw.sum(1).astype(
            np.float32)), LocalMap(ids, np.zeros((cells, 3)), counts.sum(1).astype(np.float32), theta.astype(np.float32))))
        docs.append(counts)
    ids = np.sort(np.concatenate([s.local_map.cell_ids for s in snaps]))
    return snaps, docs, CellGroundTruth(ids, (ids % 1000) % CLASSES)


def test_flowback_with_translation_names_a_shifted_camera_s_cells_as_the_team_does():
    on, off = FusionConfig(), FusionConfig(colour_translation=False)
    snaps, docs, gt = camera_team(shifted=False)
    fused, _ = fuse_with_team_topics(snaps, docs, cfg=on)   # cameras that agree: the translation changes nothing
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)
    snaps, docs, gt = camera_team(shifted=True, seed=5)
    ami = {c.colour_translation: score_map(f.cell_ids, f.labels, gt).ami
           for c in (on, off) for f in [fuse_with_team_topics(snaps, docs, cfg=c)[0]]}
    assert ami[False] < 0.95 and ami[True] == pytest.approx(1.0)
    moved, tables, translations = colour_translated(snaps, "clear-corr-0.65", on)
    assert all(sorted(t) == [0, 1, 2, 3] for t in tables)           # every robot's terrains on the team's labels
    translated = translate(docs[0], translations[0], colour_blocks(V, on.colour_bins))
    assert np.allclose(translated.sum(1), docs[0].sum(1))             # the robot's words moved, none lost
    assert not np.allclose(translated, docs[0])
    with pytest.raises(ValueError, match="colour_prior"):
        FusionConfig(colour_prior=0.0)


def test_an_experiment_refuses_colour_bins_that_are_not_its_vocabulary_s():
    from data.config_dicts import apply_overrides
    from eval.experiment import ExperimentConfig, check_colour_bins
    check_colour_bins(ExperimentConfig())
    cfg = apply_overrides(ExperimentConfig(), ["runs.vocab.codebook.hue_bins=16"])
    with pytest.raises(ValueError, match=r"colour_bins=\[17,8\]"):
        check_colour_bins(cfg)
    check_colour_bins(apply_overrides(cfg, ["protocol.fusion.colour_bins=[17,8]"]))
    check_colour_bins(apply_overrides(cfg, ["protocol.fusion.colour_translation=false"]))
