"""The robots' photometric step: two cameras over one terrain give the same words; each stream calibrates itself."""
from dataclasses import replace

import numpy as np
import pytest

from data.cameras import CameraResponse, lower_resolution
from data.config_dicts import apply_overrides
from data.simulate import simulate_streams
from data.world import WorldConfig
from models.backbone import load_backbone
from models.photometric import PhotometricConfig, normalise_frames, working_resolution
from models.vocabulary import VocabConfig, build_vocabulary
from models.words import WordExtractor, WordsConfig
from train.config import RobotConfig

N = 4


@pytest.fixture(scope="module")
def views():
    """The same 4 frames through the ideal camera and through two others (white balance, exposure, gamma)."""
    s = simulate_streams(WorldConfig(env=1, preset="small", seed=5, size_m=24.0), 4, N)["r00"]
    ideal = [s.frame(i) for i in range(N)]
    cams = {"a": CameraResponse((0.75, 1.0, 1.25), 1.15), "b": CameraResponse((1.25, 0.9, 0.8), 0.85, 1.1)}
    out = {k: [replace(f, rgb=s.renderer.render(f.pose, seed=[5, i], response=c)[0], stream=k)
               for i, f in enumerate(ideal)] for k, c in cams.items()}
    return ideal, out


@pytest.fixture(scope="module")
def extractor(views):
    vocab = build_vocabulary(views[0], load_backbone(), VocabConfig(num_visual_words=8, max_samples=1500, max_frames=N))
    return WordExtractor(vocab, WordsConfig(cache_dir=""))


def agreement(extractor, fa, fb) -> float:
    wa, wb = extractor.extract_many(fa), extractor.extract_many(fb)
    return float(np.mean(np.concatenate([a.ids == b.ids for a, b in zip(wa, wb)])))


def test_two_cameras_give_nearly_the_same_words_after_the_step(views, extractor):
    _, cam = views
    before = agreement(extractor, cam["a"], cam["b"])
    cfg = PhotometricConfig(mode="gain-gamma", calibration_frames=N, tolerance=0.0)
    a, b = (list(normalise_frames(cam[k], cfg)) for k in "ab")
    after = agreement(extractor, a, b)
    assert after >= 0.9 and after > before + 0.1, (before, after)
    for mode in ("gain", "white-balance"):   # each corrects part of the difference: the colour balance at least
        part = PhotometricConfig(mode=mode, calibration_frames=N)
        assert agreement(extractor, *(list(normalise_frames(cam[k], part)) for k in "ab")) > before


def test_a_camera_within_the_tolerance_keeps_its_frames(views):
    ideal, _ = views
    own = list(normalise_frames(ideal, PhotometricConfig(mode="white-balance", calibration_frames=N,
                                                         target_log_mean=(-1.25, -0.85, -0.95))))
    far = list(normalise_frames(ideal, PhotometricConfig(mode="white-balance", calibration_frames=N,
                                                         target_log_mean=(-0.9, -0.85, -1.3))))
    assert all(np.array_equal(x.rgb, y.rgb) for x, y in zip(own, ideal))
    assert not np.array_equal(far[0].rgb, ideal[0].rgb)


def test_off_by_default_and_each_stream_calibrates_on_its_own_first_frames(views):
    ideal, cam = views
    assert RobotConfig().photometric.off
    assert list(normalise_frames(ideal, PhotometricConfig())) == ideal            # the same frames, untouched
    cfg = PhotometricConfig(mode="white-balance", calibration_frames=2)
    alone = {k: list(normalise_frames(cam[k], cfg)) for k in "ab"}
    chained = list(normalise_frames(cam["a"] + cam["b"], cfg))               # the single robot's chained parts
    assert all(np.array_equal(x.rgb, y.rgb) for x, y in zip(chained, alone["a"] + alone["b"]))
    again = list(normalise_frames(cam["a"], cfg))
    assert all(np.array_equal(x.rgb, y.rgb) for x, y in zip(again, alone["a"]))   # deterministic


def test_the_working_width_gives_every_camera_the_same_detail(views):
    rgb = views[0][0].rgb
    camera_low = lower_resolution(rgb, 0.5)            # the same view by a half-resolution camera
    gap = lambda x, y: np.abs(x.astype(int) - y.astype(int)).mean()
    a, b = working_resolution(rgb, 160), working_resolution(camera_low, 160)
    assert a.shape == rgb.shape and np.array_equal(working_resolution(rgb, 320), rgb)
    assert gap(a, b) < 0.5 * gap(rgb, camera_low), (gap(a, b), gap(rgb, camera_low))


def test_bad_photometric_settings_are_clear_errors():
    for bad, msg in ((dict(mode="grey"), "mode must be one of"), (dict(calibration_frames=0), "calibration_frames"),
                     (dict(target_log_mean=(-1.0, -1.0)), "target_log_mean"), (dict(working_width=-5), "working_width"),
                     (dict(target_log_std=(0.3, 0.0, 0.3)), "positive"), (dict(max_gain=0.5), "max_gain"),
                     (dict(tolerance=-0.1), "tolerance")):
        with pytest.raises(ValueError, match=msg):
            PhotometricConfig(**bad)
    with pytest.raises(ValueError, match="mode must be one of"):
        apply_overrides(RobotConfig(), ["photometric.mode=grey-world"])
    assert apply_overrides(RobotConfig(), ["photometric.mode=gain"]).photometric.mode == "gain"
