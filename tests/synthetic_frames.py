"""Tiny synthetic RGB-D frames (real CC0 texture photos on a flat floor, downward camera) for tests and
smoke runs that must not depend on the world simulator."""
from __future__ import annotations

import numpy as np

from data.types import Camera, Frame


def _textures() -> list[np.ndarray]:
    from skimage import data as skd
    tints = [(1.0, 0.55, 0.4), (0.5, 1.0, 0.45), (0.75, 0.75, 0.8)]
    out = []
    for img, tint in zip((skd.brick(), skd.grass(), skd.gravel()), tints):
        g = img.astype(np.float32) / 255.0
        out.append(np.clip(g[..., None] * np.array(tint, np.float32) * 255.0, 0, 255).astype(np.uint8))
    return out


def down_pose(x: float, y: float, altitude: float) -> np.ndarray:
    """Camera-to-world pose of a camera at (x, y, altitude) looking straight down (OpenCV axes)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, altitude)
    return T


def synthetic_frames(n: int = 20, width: int = 80, height: int = 64, altitude: float = 2.0, step: float = 0.6,
                     stripe: float = 3.0, stream: str = "syn", y0: float = 0.0, x0: float = 0.0,
                     floor_z: float = 0.3):
    """A straight pass (floor at height floor_z, off the cell boundaries) over stripes of brick / grass / gravel, `stripe` metres wide along x."""
    tex = _textures()
    cam = Camera(width, height, fx=width * 0.8, fy=width * 0.8, cx=width / 2, cy=height / 2)
    uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    for i in range(n):
        px, py = x0 + i * step, y0
        X = px + (uu - cam.cx) / cam.fx * altitude
        Y = py - (vv - cam.cy) / cam.fy * altitude
        cls = (np.floor(X / stripe).astype(np.int64) % 3).astype(np.int32)
        tu = np.mod(np.floor(X * 120).astype(np.int64), 512)
        tv = np.mod(np.floor(Y * 120).astype(np.int64), 512)
        rgb = np.zeros((height, width, 3), np.uint8)
        for k in range(3):
            m = cls == k
            rgb[m] = tex[k][tv[m], tu[m]]
        yield Frame(rgb=rgb, depth=np.full((height, width), altitude, np.float32), pose=down_pose(px, py, floor_z + altitude),
                    camera=cam, labels=cls, t=float(i), index=i, stream=stream)
