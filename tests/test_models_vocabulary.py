import numpy as np
import pytest
import torch

from models.backbone import load_backbone
from models.vocabulary import (VocabConfig, Vocabulary, block_hsv, build_vocabulary, cached_vocabulary,
                               colour_word_ids)
from models.words import WordExtractor, WordsConfig
from synthetic_frames import synthetic_frames

CFG = VocabConfig(num_visual_words=8, max_samples=1500, max_frames=6)


@pytest.fixture(scope="module")
def backbone():
    return load_backbone()


def test_vocabulary_is_deterministic_and_hashed(backbone, tmp_path):
    a = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    b = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    assert a.hash == b.hash and np.array_equal(a.centres, b.centres)
    assert a.size == 8 + CFG.hue_bins + 1 + CFG.intensity_bins
    c = build_vocabulary(synthetic_frames(6, x0=-40), backbone, VocabConfig(**{**CFG.__dict__, "seed": 1}))
    assert c.hash != a.hash
    p = a.save(tmp_path / "v.npz")
    assert Vocabulary.load(p).hash == a.hash
    with pytest.raises(ValueError, match="expected"):
        Vocabulary.load(p, expect_hash="0" * 16)


def test_tampered_vocabulary_file_is_refused(backbone, tmp_path):
    v = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    p = v.save(tmp_path / "v.npz")
    z = dict(np.load(p))
    z["centres"] = z["centres"] + 1.0
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ValueError, match="hash"):
        Vocabulary.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="cannot read"):
        Vocabulary.load(tmp_path / "missing.npz")


def test_cached_vocabulary_builds_once(backbone, tmp_path):
    calls = []

    def frames():
        calls.append(1)
        return synthetic_frames(6, x0=-40)
    a = cached_vocabulary("train-src", frames, backbone, CFG, tmp_path)
    b = cached_vocabulary("train-src", frames, backbone, CFG, tmp_path)
    assert a.hash == b.hash and len(calls) == 1


def test_concurrent_callers_build_the_vocabulary_once(backbone, tmp_path):
    # A fleet of robots starting together: all miss the cache, one builds under the lock, the others load it.
    import threading
    import time
    calls, hashes = [], []

    def frames():
        calls.append(1)
        time.sleep(0.3)   # keep the builder busy while the other callers reach the lock
        return synthetic_frames(6, x0=-40)

    def robot():
        hashes.append(cached_vocabulary("fleet-src", frames, backbone, CFG, tmp_path).hash)
    threads = [threading.Thread(target=robot) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(hashes) == 4 and len(set(hashes)) == 1
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".lock", ".npz"]


def test_empty_training_source_is_an_error(backbone):
    with pytest.raises(ValueError, match="no frames"):
        build_vocabulary(iter(()), backbone, CFG)


def test_colour_words_bins():
    rgb = torch.zeros(1, 3, 8, 16)
    rgb[:, 0, :, :8] = 255.0          # pure red block
    rgb[:, :, :, 8:] = 128.0          # grey block
    hsv = block_hsv(rgb, 8).permute(0, 2, 3, 1).reshape(-1, 3)
    hue, inten = colour_word_ids(hsv, 10, 12, 8, 0.12)
    assert hue.tolist() == [10, 10 + 12]                 # red → hue bin 0; grey → the grey bin
    assert inten.tolist() == [10 + 13 + 7, 10 + 13 + 4]


def test_words_per_frame_and_cache(backbone, tmp_path):
    v = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    ex = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0), backbone)
    fr = next(synthetic_frames(1))
    w = ex(fr)
    assert w.pixels.shape == (3 * 8 * 10, 2) and w.ids.shape == (3 * 8 * 10,)
    assert w.ids.min() >= 0 and w.ids.max() < v.size
    w2 = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0), backbone)(fr)
    assert np.array_equal(w.ids, w2.ids)
    # the default drops blocks within 24 px of the edge (80×64 image: 4×2 of the 10×8 blocks stay), same cache
    inner = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path)), backbone)(fr)
    assert inner.ids.shape == (3 * 4 * 2,) and (inner.pixels >= 24).all()
    assert inner.nan_skipped == 0
    assert any(tmp_path.rglob("*.npy"))
    bad = next(synthetic_frames(1))
    bad.rgb = bad.rgb.astype(np.float32)
    with pytest.raises(ValueError, match="uint8"):
        ex(bad)
