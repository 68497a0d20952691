"""Per-class appearance at the scale a camera 4 m up sees it: seamless texture tiles and micro-relief tiles.

Each `sim` class combines a procedural pattern with, for some classes, one of scikit-image's bundled CC0 photos
(brick, grass, gravel), tinted and scaled. Looks are meant to be distinct but not trivially separable:
the two sand shades differ subtly, and the corals differ more in texture than in colour.
Classes named after a photo of data/photos.py (the `photo` imagery) are that photo, tiled.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy import ndimage
from skimage import data as skdata

from data.photos import PHOTOS
from data.photos import photo_tile as real_photo_tile
from data.world import CLASS_NAMES, smooth_noise_periodic

# name: (base RGB, contrast, micro-relief amplitude in metres)
_LOOKS = {
    "sand_pale":       ((205, 190, 155), 0.22, 0.010),
    "sand_grey":       ((185, 178, 156), 0.22, 0.010),
    "rock":            ((125, 118, 106), 0.60, 0.050),
    "rubble":          ((190, 184, 172), 0.50, 0.030),
    "seagrass":        ((72, 128, 62), 0.60, 0.020),
    "seaweed":         ((122, 108, 52), 0.60, 0.030),
    "coral_brain":     ((178, 152, 104), 0.45, 0.040),
    "coral_branching": ((170, 140, 108), 0.55, 0.050),
    "coral_plate":     ((160, 132, 118), 0.45, 0.030),
    "coral_soft":      ((168, 136, 114), 0.45, 0.040),
}


@dataclass(frozen=True)
class TextureConfig:
    tile: int = 512          # texels per side (tiles repeat seamlessly)
    texel_m: float = 0.02    # 512 × 2 cm ≈ 10 m before a tile repeats; the world's shade field breaks repeats
    seed: int = 0


def normalise(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float32)
    return (a - a.mean()) / (a.std() + 1e-8)


def _warp_tile(img: np.ndarray, amp: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic domain warp (amp texels): hides the mirror symmetry and makes straight edges organic."""
    t = img.shape[0]
    y, x = np.mgrid[0:t, 0:t].astype(np.float32)
    dx, dy = (amp * smooth_noise_periodic(t, sigma, rng) for _ in range(2))
    return cv2.remap(img.astype(np.float32), x + dx, y + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def photo_tile(name: str, scale: float, t: int, rng: np.random.Generator, amp: float = 4.0) -> np.ndarray:
    """A bundled photo, scaled, made seamless by mirroring a quarter tile, then warped (normalised)."""
    img = getattr(skdata, name)().astype(np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    n = max(8, int(round(img.shape[0] * scale)))
    img = cv2.resize(img, (n, n), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    h = t // 2
    if n < h:
        img = np.pad(img, ((0, h - n), (0, h - n)), mode="symmetric")
    q = img[:h, :h]
    tile = np.block([[q, q[:, ::-1]], [q[::-1, :], q[::-1, ::-1]]])
    return normalise(_warp_tile(tile, amp, 40.0, rng))


def _ripple_pattern(t: int, waves: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Sand ripples: a wavy sinusoid with an integer number of waves per tile so it stays seamless."""
    y, x = np.mgrid[0:t, 0:t].astype(np.float32)
    phase = 2 * np.pi * (waves[0] * x + waves[1] * y) / t + 2.5 * smooth_noise_periodic(t, 12, rng)
    return np.sin(phase).astype(np.float32)


def _maze_pattern(t: int, rng: np.random.Generator) -> np.ndarray:
    """Brain coral: contour lines of a smooth field give meandering ridges."""
    return np.cos(9.0 * smooth_noise_periodic(t, 7, rng)).astype(np.float32)


def _branch_pattern(t: int, rng: np.random.Generator) -> np.ndarray:
    """Branching coral: bright branch tips over dark gaps between them."""
    tips = smooth_noise_periodic(t, 2.5, rng)
    clumps = smooth_noise_periodic(t, 10, rng)
    return normalise(np.tanh(2.0 * (tips + 0.5 * clumps)))


def _polyp_pattern(t: int, rng: np.random.Generator, n_seeds: int = 900) -> np.ndarray:
    """Soft coral: cups around random polyp centres (periodic distance to the nearest seed)."""
    seeds = np.ones((t, t), bool)
    seeds[rng.integers(0, t, n_seeds), rng.integers(0, t, n_seeds)] = False
    dist = ndimage.distance_transform_edt(np.tile(seeds, (3, 3)))[t:2 * t, t:2 * t]
    return normalise(np.sqrt(dist))


def _class_pattern(name: str, t: int, rng: np.random.Generator) -> np.ndarray:
    """Normalised grey pattern (zero mean, unit std) for one class."""
    n = lambda s: smooth_noise_periodic(t, s, rng)  # noqa: E731
    if name == "sand_pale":
        return normalise(0.6 * n(1.0) + 0.5 * _ripple_pattern(t, (70, 20), rng) + 0.3 * n(30))
    if name == "sand_grey":
        return normalise(0.6 * n(1.0) + 0.3 * _ripple_pattern(t, (30, 55), rng) + 0.4 * photo_tile("gravel", 0.3, t, rng))
    if name == "rock":
        return normalise(photo_tile("gravel", 1.6, t, rng, 8.0) + 0.6 * n(25))
    if name == "rubble":
        return normalise(photo_tile("gravel", 0.7, t, rng) + 0.3 * n(4))
    if name == "seagrass":
        return normalise(photo_tile("grass", 0.6, t, rng) + 0.3 * n(15))
    if name == "seaweed":
        return normalise(np.rot90(photo_tile("grass", 1.6, t, rng, 6.0)) + 0.7 * n(8))
    if name == "coral_brain":
        return normalise(_maze_pattern(t, rng) + 0.3 * n(20))
    if name == "coral_branching":
        return _branch_pattern(t, rng)
    if name == "coral_plate":
        return normalise(photo_tile("brick", 0.35, t, rng, 10.0) + 0.5 * n(6))
    if name == "coral_soft":
        return normalise(_polyp_pattern(t, rng) + 0.3 * n(2))
    raise ValueError(f"no texture recipe for class {name!r}")


def _colourise(pattern: np.ndarray, base: tuple, contrast: float, rng: np.random.Generator) -> np.ndarray:
    """Tint a grey pattern with the class colour plus slow per-channel colour drift."""
    t = pattern.shape[0]
    drift = np.stack([smooth_noise_periodic(t, 40, rng) for _ in range(3)], axis=-1) * 0.05
    lum = 1.0 + contrast * np.tanh(pattern / 1.5)[..., None]
    rgb = np.asarray(base, np.float32)[None, None] * (lum + drift)
    return np.clip(rgb, 0, 255).astype(np.uint8)


@dataclass
class TextureBank:
    rgb: np.ndarray       # (C, T, T, 3) uint8
    relief: np.ndarray    # (C, T, T) float32 metres, micro-relief added to depth
    texel_m: float

    @property
    def tile(self) -> int:
        return self.rgb.shape[1]


@lru_cache(maxsize=2)
def build_textures(cfg: TextureConfig = TextureConfig(), class_names: tuple = CLASS_NAMES) -> TextureBank:
    """Cached (a few seconds to build); the arrays are read-only because renderers share them."""
    rng = np.random.default_rng([cfg.seed, 11])
    t = cfg.tile
    rgb = np.empty((len(class_names), t, t, 3), np.uint8)
    relief = np.empty((len(class_names), t, t), np.float32)
    for k, name in enumerate(class_names):
        if name in PHOTOS:
            tile, pat = real_photo_tile(name, t, cfg.texel_m, rng)
            rgb[k] = np.clip(tile * 255.0, 0, 255).astype(np.uint8)
            relief[k] = 0.03 * np.tanh(pat / 2.0)
            continue
        if name not in _LOOKS:
            raise ValueError(f"no texture recipe for class {name!r}")
        base, contrast, amp = _LOOKS[name]
        pat = _class_pattern(name, t, rng)
        rgb[k] = _colourise(pat, base, contrast, rng)
        relief[k] = amp * np.tanh(pat / 2.0)
    rgb.flags.writeable = False
    relief.flags.writeable = False
    return TextureBank(rgb=rgb, relief=relief, texel_m=cfg.texel_m)
