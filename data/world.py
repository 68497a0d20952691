"""Procedural 2.5-D seafloor: a semantic class map and a height map, deterministic by seed.

World frame: x east, y north, z up (metres); the origin is the south-west corner of the area.
Env 1: every class recurs in every quadrant (with `sim` imagery, sand dominates).
Env 2: each quadrant holds mostly its own classes, so robots in different quadrants see little in common.
Imagery `sim` gives ten procedural seafloor classes; `photo` gives eight classes textured with real photographs
(data/photos.py), drawn per seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy import ndimage

from data.cameras import CameraSpread, DriftConfig
from data.paths import PathConfig

CLASS_NAMES = (
    "sand_pale", "sand_grey", "rock", "rubble", "seagrass", "seaweed",
    "coral_brain", "coral_branching", "coral_plate", "coral_soft",
)
SAND = (0, 1)

# Env 2: the classes each quadrant (SW, SE, NW, NE) mostly holds; other classes keep a small share.
ENV2_QUADRANT_CLASSES = ((0, 2, 6), (1, 4, 7), (3, 8), (5, 9))

# Relief per class: amplitude (m) of smooth bumps (coral heads, boulders) and of rough small-scale noise.
_RELIEF_BUMPS = np.array([0.00, 0.00, 0.35, 0.08, 0.05, 0.15, 0.55, 0.45, 0.40, 0.30], np.float32)
_RELIEF_ROUGH = np.array([0.01, 0.02, 0.12, 0.05, 0.03, 0.04, 0.05, 0.10, 0.04, 0.06], np.float32)

_PRESETS = {"paper": 250.0, "small": 60.0}
_IMAGERY = ("sim", "photo")


@dataclass(frozen=True)
class _Terrain:
    """The classes of a world and how each shapes the floor; `dominant` get Env 1's bias, `quadrants` Env 2's."""
    class_names: tuple
    relief_bumps: np.ndarray     # (C,) metres of smooth bumps (coral heads, boulders)
    relief_rough: np.ndarray     # (C,) metres of rough small-scale noise
    dominant: tuple
    quadrants: tuple             # (SW, SE, NW, NE) tuples of class ids


_SIM_TERRAIN = _Terrain(CLASS_NAMES, _RELIEF_BUMPS, _RELIEF_ROUGH, SAND, ENV2_QUADRANT_CLASSES)


def _photo_terrain(seed: int, n_classes: int = 8) -> _Terrain:
    """Real-photo classes drawn by seed, no dominant class, two classes per quadrant in Env 2, random relief."""
    from data.photos import photo_classes
    names = photo_classes(seed, n_classes)
    rng = np.random.default_rng([seed, 37])
    quads = tuple(tuple(range(q, n_classes, 4)) for q in range(4))
    return _Terrain(names, rng.uniform(0.0, 0.5, n_classes).astype(np.float32),
                   rng.uniform(0.01, 0.1, n_classes).astype(np.float32), (), quads)


def _terrain_for(cfg: "WorldConfig") -> _Terrain:
    return _SIM_TERRAIN if cfg.imagery == "sim" else _photo_terrain(cfg.seed)


@dataclass(frozen=True)
class WorldConfig:
    env: int = 1
    preset: str = "paper"
    seed: int = 0
    size_m: Optional[float] = None      # square side; None = the preset's (paper 250 m, small 60 m)
    resolution_m: float = 0.25          # class/height grid spacing
    patch_scale_m: float = 6.0          # smoothing of the class fields: patches of metres to tens of metres
    large_scale_m: float = 18.0
    sand_bias: float = 1.1              # Env 1: how strongly sand dominates
    env2_own_bias: float = 2.4          # Env 2: preference for a quadrant's own classes
    terrain_amp_m: float = 1.0          # gentle large-scale hills under everything
    boundary_warp_m: float = 0.3        # sub-cell wiggle of class boundaries (labels follow it exactly)
    imagery: str = "sim"                # "sim" (procedural classes) or "photo" (real photographs, drawn by seed)
    cameras: CameraSpread = field(default_factory=CameraSpread)   # per-robot cameras (data/cameras.py); off
    drift: DriftConfig = field(default_factory=DriftConfig)       # per-robot navigation drift; off
    paths: PathConfig = field(default_factory=PathConfig)         # the robots' layout (data/paths.py); disjoint

    def __post_init__(self):
        if self.env not in (1, 2):
            raise ValueError(f"WorldConfig.env must be 1 or 2, got {self.env!r}")
        if self.preset not in _PRESETS:
            raise ValueError(f"WorldConfig.preset must be one of {sorted(_PRESETS)}, got {self.preset!r}")
        if self.imagery not in _IMAGERY:
            raise ValueError(f"WorldConfig.imagery must be one of {_IMAGERY}, got {self.imagery!r}")
        if self.size_m is None:
            object.__setattr__(self, "size_m", _PRESETS[self.preset])  # frozen: fill the preset's once
        if self.size_m <= 0 or self.resolution_m <= 0:
            raise ValueError("WorldConfig.size_m and resolution_m must be positive")


@dataclass
class World:
    cfg: WorldConfig
    class_map: np.ndarray        # (G, G) uint8 class ids; row = y index (south→north), column = x index
    height: np.ndarray           # (G, G) float32 metres, z of the floor
    shade: np.ndarray            # (G, G) float32 brightness modulation ≈ 1, breaks texture repetition
    warp: np.ndarray             # (2, Wp, Wp) float32 periodic boundary warp (metres) at warp_res_m
    warp_res_m: float
    class_names: tuple = CLASS_NAMES
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @property
    def resolution(self) -> float:
        return self.cfg.resolution_m

    @property
    def size(self) -> float:
        return float(self.cfg.size_m)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres."""
        return (float(self.origin[0]), float(self.origin[1]),
                float(self.origin[0]) + self.size, float(self.origin[1]) + self.size)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.class_map.shape[0]
        ix = np.clip(((x - self.origin[0]) / self.resolution).astype(np.int32), 0, g - 1)
        iy = np.clip(((y - self.origin[1]) / self.resolution).astype(np.int32), 0, g - 1)
        return iy, ix

    def warped(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points displaced by the periodic warp field: class boundaries wiggle below the grid spacing."""
        w = self.warp.shape[1]
        jx = (x / self.warp_res_m).astype(np.int32) % w
        jy = (y / self.warp_res_m).astype(np.int32) % w
        return x + self.warp[0, jy, jx], y + self.warp[1, jy, jx]

    def class_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Exact ground-truth class at world points (what the renderer draws and labels)."""
        wx, wy = self.warped(np.asarray(x, np.float32), np.asarray(y, np.float32))
        iy, ix = self.cell_index(wx, wy)
        return self.class_map[iy, ix]

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Floor height, bilinear in the height grid (flat-index gathers: this is the renderer's hot spot)."""
        g = self.height.shape[0]
        inv = np.float32(1.0 / self.resolution)
        fx = np.clip((np.asarray(x, np.float32) - np.float32(self.origin[0])) * inv - 0.5, 0, g - 1.001)
        fy = np.clip((np.asarray(y, np.float32) - np.float32(self.origin[1])) * inv - 0.5, 0, g - 1.001)
        ix, iy = fx.astype(np.int32), fy.astype(np.int32)
        ax, ay = fx - ix, fy - iy
        i = iy * g + ix
        h = self.height.ravel()
        h00, h01, h10, h11 = h.take(i), h.take(i + 1), h.take(i + g), h.take(i + g + 1)
        top = h00 + ax * (h01 - h00)
        return top + ay * (h10 + ax * (h11 - h10) - top)

    def quadrant_of(self, x: float, y: float) -> int:
        """0 SW, 1 SE, 2 NW, 3 NE."""
        half = self.size / 2
        return int(x - self.origin[0] >= half) + 2 * int(y - self.origin[1] >= half)


def _smooth_noise(shape: tuple[int, int], sigma_cells: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean unit-std Gaussian random field; built coarse then upsampled so large sigmas stay cheap."""
    step = max(1, int(sigma_cells // 3))
    coarse = (shape[0] // step + 3, shape[1] // step + 3)
    f = ndimage.gaussian_filter(rng.standard_normal(coarse).astype(np.float32), sigma_cells / step, mode="wrap")
    if step > 1:
        f = ndimage.zoom(f, step, order=1)
    f = f[: shape[0], : shape[1]]
    return (f - f.mean()) / (f.std() + 1e-8)


def _class_priors(cfg: WorldConfig, terrain: _Terrain, g: int) -> np.ndarray:
    """(C, G, G) additive class preference per location: sand bias (Env 1) or quadrant ownership (Env 2)."""
    c = len(terrain.class_names)
    prior = np.zeros((c, g, g), np.float32)
    if cfg.env == 1:
        prior[list(terrain.dominant)] += cfg.sand_bias
        return prior
    # Env 2: a soft quadrant membership so the borders between quadrants are not ruler-straight.
    ramp = 1.0 / (1.0 + np.exp(-(np.arange(g) - g / 2) / (g / 40)))
    east, north = ramp[None, :], ramp[:, None]
    member = [(1 - east) * (1 - north), east * (1 - north), (1 - east) * north, east * north]
    for q, own in enumerate(terrain.quadrants):
        for k in own:
            prior[k] += cfg.env2_own_bias * member[q]
    return prior - cfg.env2_own_bias * 0.5


def _generate_class_map(cfg: WorldConfig, terrain: _Terrain, g: int, rng: np.random.Generator) -> np.ndarray:
    """Argmax over per-class random fields (two scales) plus the environment's priors."""
    s1 = cfg.patch_scale_m / cfg.resolution_m
    s2 = cfg.large_scale_m / cfg.resolution_m
    prior = _class_priors(cfg, terrain, g)
    scores = np.empty_like(prior)
    for k in range(len(terrain.class_names)):
        scores[k] = 0.7 * _smooth_noise((g, g), s1, rng) + 0.6 * _smooth_noise((g, g), s2, rng) + prior[k]
    return np.argmax(scores, axis=0).astype(np.uint8)


def _generate_height(cfg: WorldConfig, terrain: _Terrain, class_map: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Gentle hills plus class relief: coral heads rise, rock is rough, sand is flat."""
    g = class_map.shape[0]
    r = cfg.resolution_m
    hills = cfg.terrain_amp_m * _smooth_noise((g, g), 40.0 / r, rng)
    bumps = np.maximum(_smooth_noise((g, g), 0.6 / r, rng), 0.0)
    rough = _smooth_noise((g, g), 0.25 / r, rng)
    relief = terrain.relief_bumps[class_map] * bumps + terrain.relief_rough[class_map] * rough
    relief = ndimage.gaussian_filter(relief, 1.0)   # no cliffs at class boundaries
    return (hills + relief).astype(np.float32)


def _generate_warp(cfg: WorldConfig, rng: np.random.Generator, res: float = 0.05, n: int = 256) -> np.ndarray:
    """Periodic 2-D displacement field (n×n at res metres) used to wiggle class boundaries."""
    return np.stack([cfg.boundary_warp_m * smooth_noise_periodic(n, 0.3 / res, rng) for _ in range(2)]).astype(np.float32)


def smooth_noise_periodic(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Seamlessly tiling Gaussian random field (FFT filtering of white noise)."""
    white = rng.standard_normal((n, n))
    k = np.fft.fftfreq(n)
    kk = k[:, None] ** 2 + k[None, :] ** 2
    f = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-2 * (np.pi * sigma) ** 2 * kk)))
    return ((f - f.mean()) / (f.std() + 1e-12)).astype(np.float32)


def make_world(cfg: WorldConfig) -> World:
    rng = np.random.default_rng([cfg.seed, cfg.env, 7])
    g = int(round(cfg.size_m / cfg.resolution_m))
    terrain = _terrain_for(cfg)
    class_map = _generate_class_map(cfg, terrain, g, rng)
    height = _generate_height(cfg, terrain, class_map, rng)
    shade = (1.0 + 0.08 * _smooth_noise((g, g), 3.0 / cfg.resolution_m, rng)).astype(np.float32)
    warp = _generate_warp(cfg, rng)
    return World(cfg=cfg, class_map=class_map, height=height, shade=shade, warp=warp, warp_res_m=0.05,
                 class_names=terrain.class_names)


def class_fractions(world: World, quadrant: Optional[int] = None) -> np.ndarray:
    """Share of each class in the whole map or in one quadrant (0 SW, 1 SE, 2 NW, 3 NE)."""
    m = world.class_map
    if quadrant is not None:
        h = m.shape[0] // 2
        m = m[(quadrant // 2) * h:(quadrant // 2 + 1) * h, (quadrant % 2) * h:(quadrant % 2 + 1) * h]
    return np.bincount(m.ravel(), minlength=len(world.class_names)) / m.size
