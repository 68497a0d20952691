"""Pinhole geometry shared by the renderer, the cell binning and the ground truth."""
from __future__ import annotations

import numpy as np

from data.types import Camera


def pixel_index(uv: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel (u, v) each pixel centre uv (N, 2) falls on (rounded, clipped to the image): the pixel
    backproject reads depth from, so labels read here belong to the same pixel."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
    v = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
    return u, v


def backproject(depth: np.ndarray, camera: Camera, pose: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of pixel centres uv (N, 2, columns u=x, v=y) with their z-depth.

    Returns (xyz, valid); pixels with no finite positive depth are marked invalid (their xyz is 0).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u, v = pixel_index(uv, camera)
    z = depth[v, u].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    x = (uv[:, 0] - camera.cx) / camera.fx * z
    y = (uv[:, 1] - camera.cy) / camera.fy * z
    pts = np.stack([x, y, z, np.ones_like(z)], axis=1) @ np.asarray(pose, dtype=np.float64).T
    xyz = np.where(valid[:, None], pts[:, :3], 0.0)
    return xyz, valid


def pixel_grid(camera: Camera, stride: int = 1) -> np.ndarray:
    """Pixel centres (N, 2) of a regular grid with the given stride, the centre of each stride×stride block."""
    off = (stride - 1) / 2.0
    us = np.arange(camera.width // stride) * stride + off
    vs = np.arange(camera.height // stride) * stride + off
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)
