import numpy as np
import pytest
import torch

from models.cell_counts import count_frame_words
from models.backbone import load_backbone
from models.vocabulary import (VocabConfig, Vocabulary, backbone_input, block_hsv, build_vocabulary, cached_vocabulary,
                               cnn_input_mode, colour_word_ids, relative_colour_ids)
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


def test_word_kinds_switch_drops_whole_word_types(backbone, tmp_path):
    v = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    fr = next(synthetic_frames(1))
    every = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0), backbone)(fr)
    vis = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0, kinds=("visual",)), backbone)(fr)
    colour = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0, kinds=("hue", "intensity")),
                           backbone)(fr)
    assert vis.ids.shape == (8 * 10,) and (vis.ids < v.num_visual).all()
    assert colour.ids.shape == (2 * 8 * 10,) and (colour.ids >= v.num_visual).all()
    assert np.array_equal(np.sort(np.concatenate([vis.ids, colour.ids])), np.sort(every.ids))
    with pytest.raises(ValueError, match="kinds"):
        WordsConfig(kinds=("visual", "texture"))
    with pytest.raises(ValueError, match="kinds"):
        WordsConfig(kinds=())


def test_kind_weights_weigh_each_word_type_in_the_cell_counts(backbone, tmp_path):
    v = build_vocabulary(synthetic_frames(6, x0=-40), backbone, CFG)
    fr = next(synthetic_frames(1))
    one = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0), backbone)(fr)
    half = WordExtractor(v, WordsConfig(cache_dir=str(tmp_path), border_px=0, kind_weights=(1.0, 0.5, 0.25)),
                         backbone)(fr)
    assert one.weights is None and np.array_equal(one.ids, half.ids)
    kind = np.where(half.ids < v.num_visual, 0, np.where(half.ids < v.num_visual + v.cfg.hue_bins + 1, 1, 2))
    assert np.array_equal(half.weights, np.array([1.0, 0.5, 0.25], np.float32)[kind])
    a, b = (count_frame_words(w, fr, v.size).counts.toarray() for w in (one, half))
    colour = slice(v.num_visual, v.num_visual + v.cfg.hue_bins + 1)
    assert np.allclose(b[:, : v.num_visual], a[:, : v.num_visual]) and np.allclose(b[:, colour], 0.5 * a[:, colour])
    assert np.allclose(b[:, colour.stop:], 0.25 * a[:, colour.stop:]) and b.sum() > 0
    for bad in ((1.0, 0.5), (0.0, 0.0, 0.0), (1.0, -0.5, 1.0), (1.0, float("nan"), 1.0)):
        with pytest.raises(ValueError, match="kind_weights"):
            WordsConfig(kind_weights=bad)


def _gained(rgb: torch.Tensor, gain) -> torch.Tensor:
    return rgb * torch.tensor(gain, dtype=rgb.dtype)[None, :, None, None]


def test_frame_relative_colour_words_ignore_a_cameras_channel_gains():
    torch.manual_seed(0)
    blocks = torch.rand(2, 3, 8, 12) * 150.0 + 30.0                # a colour per 8×8 block, below 255 after the gains
    rgb = blocks.repeat_interleave(8, dim=2).repeat_interleave(8, dim=3) + torch.rand(2, 3, 64, 96) * 10.0
    gain = (0.7, 1.0, 1.3)                                         # white balance and exposure of a strong camera
    args = (8, 10, 12, 8, 0.5, 0.04)
    hue, inten = relative_colour_ids(rgb, *args)
    hue_g, inten_g = relative_colour_ids(_gained(rgb, gain), *args)
    assert hue.shape == inten.shape == (2 * 8 * 12,)
    assert (hue >= 10).all() and (hue <= 10 + 12).all() and (inten >= 10 + 13).all() and (inten < 10 + 13 + 8).all()
    assert (hue == hue_g).float().mean() > 0.97 and (inten == inten_g).float().mean() > 0.97
    assert len(torch.unique(hue)) > 6 and len(torch.unique(inten)) > 3   # the words still tell blocks apart
    # the absolute words move under the same gains: what the relative ones are for
    hsv = block_hsv(rgb, 8).permute(0, 2, 3, 1).reshape(-1, 3)
    hsv_g = block_hsv(_gained(rgb, gain), 8).permute(0, 2, 3, 1).reshape(-1, 3)
    assert (colour_word_ids(hsv, 10, 12, 8, 0.12)[0] != colour_word_ids(hsv_g, 10, 12, 8, 0.12)[0]).float().mean() > 0.3
    scripted = torch.jit.script(relative_colour_ids)               # the onboard export computes the same words
    assert torch.equal(scripted(rgb, *args)[0], hue)


def test_frame_relative_colour_words_of_a_grey_frame_are_grey_and_middle():
    hue, inten = relative_colour_ids(torch.full((1, 3, 16, 16), 90.0), 8, 0, 12, 8, 0.5, 0.04)
    assert hue.tolist() == [12] * 4 and inten.tolist() == [13 + 4] * 4


def test_grey_world_cnn_input_cancels_channel_gains():
    torch.manual_seed(1)
    x = torch.rand(1, 3, 32, 32) * 120.0
    a, b = backbone_input(x, 1), backbone_input(_gained(x, (0.7, 1.1, 1.3)), 1)
    assert torch.allclose(a, b, atol=1e-3)
    assert torch.allclose(a.mean(dim=(2, 3)), torch.full((1, 3), 96.0), atol=1e-3)
    s, t = backbone_input(x, 2), backbone_input(_gained(x, (0.7, 1.1, 1.3)) + 5.0, 2)   # an offset cancels too
    assert torch.allclose(s, t, atol=1e-3) and torch.allclose(s.std(dim=(2, 3)), torch.full((1, 3), 40.0), atol=0.1)
    assert backbone_input(x, 0) is x
    assert [cnn_input_mode(VocabConfig(cnn_input=m)) for m in ("raw", "grey-world", "standardised")] == [0, 1, 2]
    with pytest.raises(ValueError, match="cnn_input"):
        VocabConfig(cnn_input="sepia")
    with pytest.raises(ValueError, match="colour_reference"):
        VocabConfig(colour_reference="scene")


def test_settings_added_later_leave_a_default_vocabularys_hash_as_it_was():
    # the hash of this vocabulary before colour_reference / cnn_input existed: cached words, runs and mission files
    # keyed by it stay valid; a changed setting still changes the hash
    v = Vocabulary(np.zeros(3), np.eye(3), np.ones((4, 3)), VocabConfig())
    assert v.hash == "68fda5a1cf0489e8"
    assert Vocabulary(v.mean, v.components, v.centres, VocabConfig(cnn_input="grey-world")).hash != v.hash
