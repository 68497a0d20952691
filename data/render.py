"""Vectorised ray-casting renderer of the 2.5-D seafloor: RGB, z-depth and ground-truth labels per pixel.

Per pixel: cast the camera ray onto the height field (a few fixed-point steps; the camera looks roughly
down so they converge), look up the exact class there, sample that class's texture tile, add micro-relief
to the depth, then apply underwater imaging: per-channel attenuation and backscatter with range, uneven
lighting / vignetting, a per-frame exposure jitter, and sensor noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from data.cameras import CameraResponse, apply_response, lower_resolution
from data.textures import TextureBank, TextureConfig, build_textures
from data.types import UNLABELLED, Camera
from data.world import World


@dataclass(frozen=True)
class RenderConfig:
    width: int = 320
    height: int = 240
    hfov_deg: float = 70.0
    attenuation: tuple = (0.16, 0.06, 0.045)   # per metre, R G B: red dies first underwater
    backscatter: tuple = (0.06, 0.24, 0.30)    # colour of the water veil, 0..1
    vignette: float = 0.45                     # brightness loss at the image corners
    light_offset: tuple = (0.25, -0.15)        # on-board light off-centre (fractions of width/height)
    exposure_jitter: float = 0.04
    noise_sigma: float = 2.5                   # sensor noise, 8-bit units
    depth_noise_m: float = 0.003
    raycast_steps: int = 2
    texture: TextureConfig = field(default_factory=TextureConfig)


def _default_camera(cfg: RenderConfig = RenderConfig()) -> Camera:
    f = (cfg.width / 2) / np.tan(np.radians(cfg.hfov_deg) / 2)
    return Camera(cfg.width, cfg.height, float(f), float(f), (cfg.width - 1) / 2, (cfg.height - 1) / 2)


def _camera_rays(camera: Camera) -> np.ndarray:
    """(N, 3) ray directions in the camera frame with unit z, so ray parameter t equals z-depth."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float32), np.arange(camera.height, dtype=np.float32))
    return np.stack([(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy,
                     np.ones(u.size, np.float32)], axis=1).astype(np.float32)


def _light_map(camera: Camera, cfg: RenderConfig) -> np.ndarray:
    """(N,) multiplicative brightness: cos⁴-like vignetting times an off-centre light spot."""
    u, v = np.meshgrid(np.linspace(-1, 1, camera.width), np.linspace(-1, 1, camera.height))
    r2 = (u ** 2 + v ** 2) / 2
    spot = np.exp(-((u - cfg.light_offset[0] * 2) ** 2 + (v - cfg.light_offset[1] * 2) ** 2) / 1.5)
    return ((1 - cfg.vignette * r2) * (0.75 + 0.35 * spot)).ravel().astype(np.float32)


def _raycast(world: World, origin: np.ndarray, dirs: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter t (= z-depth) where each ray meets the floor, and a validity mask (rays going down)."""
    dz = dirs[:, 2]
    valid = dz < -1e-3
    inv = np.where(valid, -1.0 / np.where(valid, dz, -1.0), 0.0).astype(np.float32)
    h = world.height_at(np.float32(origin[0]), np.float32(origin[1]))
    t = (origin[2] - h) * inv
    for _ in range(steps):
        h = world.height_at(origin[0] + t * dirs[:, 0], origin[1] + t * dirs[:, 1])
        t = np.maximum((origin[2] - h) * inv, 0.0)
    return t.astype(np.float32), valid & (t > 0)


def underwater(col: np.ndarray, rng_m: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """Attenuate each channel with range and blend toward the water's backscatter colour."""
    trans = np.exp(-np.asarray(cfg.attenuation, np.float32)[None, :] * rng_m[:, None])
    veil = np.asarray(cfg.backscatter, np.float32)[None, :]
    return col * trans + veil * (1.0 - trans)


class Renderer:
    def __init__(self, world: World, camera: Optional[Camera] = None, cfg: RenderConfig = RenderConfig(),
                 textures: Optional[TextureBank] = None):
        self.world, self.cfg = world, cfg
        self.camera = camera or _default_camera(cfg)
        # Photo worlds draw their tints and photo scales from the world's seed; sim textures are fixed.
        tex_cfg = cfg.texture if world.cfg.imagery == "sim" else replace(cfg.texture, seed=world.cfg.seed)
        self.textures = textures or build_textures(tex_cfg, world.class_names)
        self.rays = _camera_rays(self.camera)
        self.ray_len = np.linalg.norm(self.rays, axis=1).astype(np.float32)
        self.light = _light_map(self.camera, cfg)
        self.tex_flat = self.textures.rgb.reshape(-1, 3)
        self.relief_flat = self.textures.relief.ravel()
        n = self.rays.shape[0]
        self.noise_bank = np.random.default_rng(world.cfg.seed + 99).standard_normal(n * 3 * 2).astype(np.float32)

    def surface_lookup(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Class, texel index and shade at floor points."""
        w = self.world
        cls = w.class_at(x, y).astype(np.int64)
        t, s = self.textures.tile, self.textures.texel_m
        tx = (x / s).astype(np.int64) % t
        ty = (y / s).astype(np.int64) % t
        iy, ix = w.cell_index(x, y)
        return cls, (cls * t + ty) * t + tx, w.shade[iy, ix]

    def render(self, pose: np.ndarray, seed=None, response: Optional[CameraResponse] = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (H,W,3) uint8, depth (H,W) float32 metres, labels (H,W) int32) for a camera-to-world pose;
        `response`: this robot's own camera (data/cameras.py; None = the ideal one), which changes only the colour."""
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"render: pose must be a finite 4x4 matrix, got shape {pose.shape}")
        cfg, cam = self.cfg, self.camera
        rng = np.random.default_rng(seed)
        origin = pose[:3, 3].astype(np.float32)
        r = pose[:3, :3].astype(np.float32)
        # Rays have unit z; spelled out instead of a matmul so BLAS threads never spin on this tiny product.
        dirs = self.rays[:, 0:1] * r[:, 0] + self.rays[:, 1:2] * r[:, 1] + r[:, 2]
        t, valid = _raycast(self.world, origin, dirs, cfg.raycast_steps)
        x, y = origin[0] + t * dirs[:, 0], origin[1] + t * dirs[:, 1]
        xmin, ymin, xmax, ymax = self.world.bounds
        valid &= (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)
        cls, tex_idx, shade = self.surface_lookup(x, y)
        # Micro-relief raises the surface along the ray: z-depth shrinks by height / (-dz).
        t = t - self.relief_flat[tex_idx] / np.maximum(-dirs[:, 2], 1e-3)
        if cfg.depth_noise_m > 0:
            t = t + cfg.depth_noise_m * self.noise_slice(rng, t.size)
        col = self.tex_flat[tex_idx].astype(np.float32) * (1.0 / 255.0)
        gain = self.light * shade * np.float32(1.0 + cfg.exposure_jitter * rng.standard_normal())
        col = underwater(col * gain[:, None], t * self.ray_len, cfg)
        if response is not None and not response.colour_identity:
            col = apply_response(col, response)
        col = col * 255.0 + cfg.noise_sigma * self.noise_slice(rng, col.size).reshape(col.shape)
        veil = np.asarray(cfg.backscatter, np.float32) * 255.0
        col[~valid] = veil
        h, w = cam.height, cam.width
        rgb = np.clip(col, 0, 255).astype(np.uint8).reshape(h, w, 3)
        if response is not None:
            rgb = lower_resolution(rgb, response.scale)
        depth = np.where(valid, t, 0.0).astype(np.float32).reshape(h, w)
        labels = np.where(valid, cls, UNLABELLED).astype(np.int32).reshape(h, w)
        return rgb, depth, labels

    def noise_slice(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n standard-normal values from a precomputed bank at a random offset (much cheaper than fresh draws)."""
        off = int(rng.integers(0, self.noise_bank.size - n + 1))
        return self.noise_bank[off:off + n]
