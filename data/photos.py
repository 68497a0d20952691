"""Real photographs as terrain: crops of the photos that ship inside installed wheels, made into seamless tiles.

The pool holds texture-like regions of scikit-image's and scikit-learn's bundled photos (brick, grass and gravel
are CC0 texture photos; the rest are crops of real photographs: lunar regolith, tree canopy, dahlia petals, wood
grain, cat fur, a retinal fundus, stained tissue, the Hubble deep field). A photo world draws its classes, their
tints (grey photos) and scales from its own seed, so two seeds show different imagery; nothing is downloaded.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True)
class Photo:
    source: str                 # "skimage:<name>" or "sklearn:<file name>"
    crop: tuple                 # (y0, y1, x0, x1) as fractions of the photo
    metres: float               # ground size that the crop's shorter side covers
    grey: bool                  # grey photos get a tint drawn from the world seed


PHOTOS = {
    "brick": Photo("skimage:brick", (0, 1, 0, 1), 3.0, True),
    "grass": Photo("skimage:grass", (0, 1, 0, 1), 2.5, True),
    "gravel": Photo("skimage:gravel", (0, 1, 0, 1), 2.0, True),
    "regolith": Photo("skimage:moon", (0, 1, 0, 1), 6.0, True),
    "canopy": Photo("sklearn:china.jpg", (0.72, 1.0, 0.45, 1.0), 2.0, False),
    "petals": Photo("sklearn:flower.jpg", (0.22, 0.78, 0.34, 0.66), 2.5, False),
    "wood": Photo("skimage:coffee", (0.0, 1.0, 0.0, 0.14), 1.5, False),
    "fur": Photo("skimage:chelsea", (0.0, 0.28, 0.3, 0.75), 1.2, False),
    "fundus": Photo("skimage:retina", (0.33, 0.67, 0.55, 0.85), 3.0, False),
    "tissue": Photo("skimage:immunohistochemistry", (0, 1, 0, 1), 3.0, False),
    "deepfield": Photo("skimage:hubble_deep_field", (0, 1, 0, 1), 4.0, False),
}
# Tints for grey photos: seafloor-like colours (sand, silt, algae, rock, coral).
_TINTS = np.array([[205, 190, 155], [150, 140, 120], [90, 130, 70], [120, 110, 100], [180, 140, 110],
                  [140, 120, 60], [170, 170, 175]], np.float32)


def photo_classes(seed: int, n: int = 8) -> tuple:
    """The n pool photos a photo world of this seed uses, in a seed-dependent order (names are class names)."""
    if not 2 <= n <= len(PHOTOS):
        raise ValueError(f"a photo world needs 2..{len(PHOTOS)} classes, got {n}")
    rng = np.random.default_rng([seed, 31])
    names = sorted(PHOTOS)
    return tuple(names[i] for i in rng.permutation(len(names))[:n])


@lru_cache(maxsize=None)
def _load_photo(source: str) -> np.ndarray:
    """(H, W, 3) float32 RGB 0..255 of a bundled photo (grey photos repeated over the channels)."""
    pkg, name = source.split(":", 1)
    if pkg == "skimage":
        from skimage import data as skdata
        img = getattr(skdata, name)()
    elif pkg == "sklearn":
        from sklearn.datasets import load_sample_image
        img = load_sample_image(name)
    else:
        raise ValueError(f"unknown photo source {source!r}")
    img = np.asarray(img, np.float32)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img[..., :3]


def crop(img: np.ndarray, box: tuple) -> np.ndarray:
    h, w = img.shape[:2]
    y0, y1, x0, x1 = box
    return img[int(y0 * h): max(int(y1 * h), int(y0 * h) + 8), int(x0 * w): max(int(x1 * w), int(x0 * w) + 8)]


def _quilt_tile(img: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
    """(t, t, 3) seamless tile stitched from random patches of the image (random spot, rotation and flip),
    cross-faded on a wrapping grid: no mirror axes, and no seam where the tile repeats."""
    p = int(min(img.shape[0], img.shape[1], t // 2)) // 2 * 2
    if p < 8:
        raise ValueError(f"photo too small for a {t}-texel tile (patch {p})")
    step = p // 2
    w1 = np.sin(np.pi * (np.arange(p) + 0.5) / p) ** 2 + 1e-3   # raised cosine cross-fade
    win = (w1[:, None] * w1[None, :])[..., None]
    acc = np.zeros((t, t, 3), np.float64)
    wsum = np.zeros((t, t, 1), np.float64)
    for y in range(0, t, step):
        for x in range(0, t, step):
            y0, x0 = rng.integers(0, img.shape[0] - p + 1), rng.integers(0, img.shape[1] - p + 1)
            patch = np.rot90(img[y0:y0 + p, x0:x0 + p], int(rng.integers(4)))
            if rng.random() < 0.5:
                patch = patch[:, ::-1]
            ys, xs = (np.arange(y, y + p) % t), (np.arange(x, x + p) % t)
            acc[np.ix_(ys, xs)] += win * patch
            wsum[np.ix_(ys, xs)] += win
    return (acc / wsum).astype(np.float32)


def photo_tile(name: str, t: int, texel_m: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(RGB tile (t, t, 3) float32 0..1, normalised luminance pattern (t, t)) of one pool photo.

    The crop is scaled so its shorter side covers `metres` × a seed-drawn factor; grey photos are tinted."""
    p = PHOTOS[name]
    img = crop(_load_photo(p.source), p.crop)
    metres = p.metres * float(rng.uniform(0.75, 1.35))
    scale = metres / texel_m / min(img.shape[:2])
    size = (max(8, int(round(img.shape[1] * scale))), max(8, int(round(img.shape[0] * scale))))
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    tile = _quilt_tile(img, t, rng) / 255.0
    lum = tile.mean(axis=2)
    pattern = (lum - lum.mean()) / (lum.std() + 1e-6)
    if p.grey:
        tint = _TINTS[rng.integers(len(_TINTS))] / 255.0 * rng.uniform(0.85, 1.15, 3)
        tile = np.clip(0.55 + 0.45 * np.tanh(pattern / 1.5), 0, None)[..., None] * tint * 1.2
    return np.clip(tile, 0, 1).astype(np.float32), pattern.astype(np.float32)
