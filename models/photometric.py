"""Per-robot photometric normalisation before the words, self-calibrated from the robot's own first frames.

Two cameras over one terrain should give the same words. A camera's white balance, exposure and gamma act on each
channel as I' = (g·I)^(1/γ): in log intensity an affine map, log I' = (log I + log g) / γ. So each robot measures,
over the valid pixels of its first `calibration_frames` frames (no label, no other robot), the mean and the spread
of each channel's log intensity, and maps them onto the team's fixed targets: "white-balance" matches each
channel's mean relative to the robot's own mean brightness (the colour balance, which terrain hardly moves: it
differs between robots' terrains mostly in brightness), "gain" the means themselves (a geometric grey-world: also
exposure), "gain-gamma" the means and the spreads (also gamma). A mean within `tolerance` of its target is left
where it is, and one beyond is brought to the band's edge: terrain moves a robot's colour balance a little too
(what a robot over seagrass sees is greener than sand), and correcting that away costs the map more than the
camera does (docs/decisions/photometric-normalisation.md). Each
channel's map is a 256-entry lookup table, so a frame costs one gather. `working_width` brings every camera to the
team's common detail (down to that width and back), so a low-resolution camera's words match the others'.
`camera_offsets` are the team calibration's per-stream log colour offsets (eval/cameracal.py), subtracted from each
frame first. Why these settings: docs/decisions/photometric-normalisation.md.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np

from data.types import Frame

MODES = ("none", "white-balance", "gain", "gain-gamma")
LOG_LEVELS = np.log((np.arange(256) + 0.5) / 256.0)   # the log intensity of each 8-bit level


@dataclass(frozen=True)
class PhotometricConfig:
    mode: str = "none"                       # "none", "white-balance", "gain" (+ exposure), "gain-gamma" (+ gamma)
    calibration_frames: int = 15             # the robot's first frames it calibrates on (the vocabulary's frames)
    target_log_mean: tuple = (-1.3, -0.9, -1.0)    # per channel R G B: the team's agreed mean log intensity
    target_log_std: tuple = (0.35, 0.3, 0.33)      # and its spread ("gain-gamma"); both the ideal simulated
                                                   # camera's over training worlds (seed 1, env 1 and 2)
    tolerance: float = 0.1                   # log units each channel's mean may sit off the target uncorrected:
                                             # terrain alone moves robots' colour balance by 0.03-0.09 (seed 1)
    max_gain: float = 4.0                    # bounds on the correction: a stream that is not a camera's (a
    max_slope: float = 3.0                   # black or constant one) is not stretched without limit
    working_width: int = 0                   # > 0: every image down to this width and back (the team's detail)
    camera_offsets: tuple = ()               # ((stream, dR, dG, dB), …): log offsets the team calibration fitted,
                                             # subtracted from that stream's frames before anything else

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"PhotometricConfig.mode must be one of {MODES}, got {self.mode!r}")
        if not (isinstance(self.calibration_frames, int) and self.calibration_frames >= 1):
            raise ValueError("PhotometricConfig.calibration_frames must be a positive int, "
                             f"got {self.calibration_frames!r}")
        for k in ("target_log_mean", "target_log_std"):
            v = getattr(self, k)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in v):
                raise ValueError(f"PhotometricConfig.{k} must be 3 finite numbers (R, G, B), got {v!r}")
        if not all(x > 0 for x in self.target_log_std) or not all(x < 0 for x in self.target_log_mean):
            raise ValueError("PhotometricConfig: target_log_std must be positive and target_log_mean negative "
                             f"(intensities below 1), got {self.target_log_mean}, {self.target_log_std}")
        if not (isinstance(self.tolerance, (int, float)) and 0.0 <= self.tolerance <= 1.0):
            raise ValueError(f"PhotometricConfig.tolerance must be in [0, 1] (log units), got {self.tolerance!r}")
        if self.max_gain < 1.0 or self.max_slope < 1.0:
            raise ValueError("PhotometricConfig.max_gain and max_slope must be ≥ 1, "
                             f"got {self.max_gain}, {self.max_slope}")
        if not (isinstance(self.working_width, int) and self.working_width >= 0):
            raise ValueError(f"PhotometricConfig.working_width must be an int ≥ 0, got {self.working_width!r}")
        bound = np.log(self.max_gain)
        for o in self.camera_offsets:
            if not (isinstance(o, (tuple, list)) and len(o) == 4 and isinstance(o[0], str)
                    and all(isinstance(x, (int, float)) and np.isfinite(x) and abs(x) <= bound for x in o[1:])):
                raise ValueError("PhotometricConfig.camera_offsets must be (stream, dR, dG, dB) entries with "
                                 f"|d| ≤ log(max_gain) = {bound:.2f}, got {o!r}")
        if len({o[0] for o in self.camera_offsets}) != len(self.camera_offsets):
            raise ValueError("PhotometricConfig.camera_offsets names a stream twice")

    @property
    def off(self) -> bool:
        return self.mode == "none" and self.working_width == 0 and not self.camera_offsets


def offset_luts(offsets: Sequence[float]) -> np.ndarray:
    """(3, 256) uint8 lookup tables subtracting each channel's log offset (a gain of exp(−d))."""
    out = np.exp(LOG_LEVELS[None, :] - np.asarray(offsets, np.float64)[:, None]) * 256.0 - 0.5
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _channel_histograms(frames: Sequence[Frame]) -> np.ndarray:
    """(3, 256) counts of each channel's 8-bit levels over the pixels with depth (the floor, not open water)."""
    hist = np.zeros((3, 256), np.float64)
    for fr in frames:
        px = fr.rgb[fr.depth > 0] if fr.depth is not None and (fr.depth > 0).any() else fr.rgb.reshape(-1, 3)
        for c in range(3):
            hist[c] += np.bincount(px[:, c], minlength=256)
    return hist


def _calibrate(frames: Sequence[Frame], cfg: PhotometricConfig) -> np.ndarray:
    """(3, 256) uint8 lookup tables mapping this camera's levels to the team's, from its calibration frames."""
    hist = _channel_histograms(frames)
    w = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1.0)
    mean = w @ LOG_LEVELS
    std = np.sqrt(np.maximum((w * (LOG_LEVELS[None] - mean[:, None]) ** 2).sum(axis=1), 1e-12))
    target = np.asarray(cfg.target_log_mean, np.float64)
    if cfg.mode == "white-balance":   # the robot's own brightness kept, only the channels' balance moved
        target = target - target.mean() + mean.mean()
    luts = np.empty((3, 256), np.uint8)
    for c in range(3):
        slope = 1.0
        if cfg.mode == "gain-gamma":
            slope = float(np.clip(cfg.target_log_std[c] / std[c], 1.0 / cfg.max_slope, cfg.max_slope))
        off = target[c] - slope * mean[c]
        off = np.sign(off) * max(abs(off) - cfg.tolerance, 0.0)   # a dead band: terrain's own colour is kept
        shift = float(np.clip(off, -np.log(cfg.max_gain), np.log(cfg.max_gain)))
        out = np.exp(slope * LOG_LEVELS + shift) * 256.0 - 0.5
        luts[c] = np.clip(np.round(out), 0, 255).astype(np.uint8)
    return luts


def _apply_luts(rgb: np.ndarray, luts: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 through each channel's lookup table."""
    return np.stack([luts[c][rgb[..., c]] for c in range(3)], axis=-1)


def working_resolution(rgb: np.ndarray, width: int) -> np.ndarray:
    """The image with the detail of a `width`-pixel-wide camera (area down, linear up); unchanged if not wider."""
    h, w = rgb.shape[:2]
    if width <= 0 or w <= width:
        return rgb
    small = cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def normalise_frames(frames: Iterable[Frame], cfg: PhotometricConfig) -> Iterator[Frame]:
    """The frames with every stream's colour normalised by its own first frames (each source stream is one camera:
    the single-robot baseline chains the team's streams), at the working resolution. Frames without colour pass."""
    if cfg.off:
        yield from frames
        return
    if cfg.camera_offsets:
        frames = offset_corrected(frames, {o[0]: offset_luts(o[1:]) for o in cfg.camera_offsets})
        if cfg.mode == "none" and cfg.working_width == 0:
            yield from frames
            return
    luts: dict[str, np.ndarray] = {}
    pending: list[Frame] = []
    for fr in frames:
        if fr.rgb is None:
            yield fr
            continue
        if pending and fr.stream != pending[0].stream:   # a stream shorter than the calibration: use what it gave
            yield from flush(pending, luts, cfg)
            pending = []
        if fr.stream in luts or cfg.mode == "none":
            yield normalised(fr, luts.get(fr.stream), cfg)
            continue
        pending.append(fr)
        if len(pending) == cfg.calibration_frames:
            yield from flush(pending, luts, cfg)
            pending = []
    yield from flush(pending, luts, cfg)


def offset_corrected(frames: Iterable[Frame], luts: dict[str, np.ndarray]) -> Iterator[Frame]:
    """Each frame of a stream with a calibration through that stream's tables; other frames unchanged."""
    for fr in frames:
        lut = luts.get(fr.stream)
        yield fr if lut is None or fr.rgb is None else replace(fr, rgb=_apply_luts(fr.rgb, lut))


def flush(pending: list[Frame], luts: dict, cfg: PhotometricConfig) -> Iterator[Frame]:
    """Calibrate a stream on its buffered first frames and hand them on, normalised."""
    if not pending:
        return
    luts[pending[0].stream] = _calibrate([working(fr, cfg) for fr in pending], cfg)
    yield from (normalised(fr, luts[fr.stream], cfg) for fr in pending)


def working(fr: Frame, cfg: PhotometricConfig) -> Frame:
    return fr if cfg.working_width == 0 else replace(fr, rgb=working_resolution(fr.rgb, cfg.working_width))


def normalised(fr: Frame, luts: np.ndarray | None, cfg: PhotometricConfig) -> Frame:
    fr = working(fr, cfg)
    return fr if luts is None else replace(fr, rgb=_apply_luts(fr.rgb, luts))
