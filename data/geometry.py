"""Pinhole geometry and rotations shared by the renderer, the cell binning, the ground truth and the pose readers."""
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
    """World points (N, 3) of the pixels that pixel centres uv (N, 2, columns u=x, v=y) fall on (pixel_index),
    with their z-depth: each point is projected from the very pixel its depth (and a label) is read at, not from
    half a pixel beside it (a block centre such as 1.5 reads pixel 2).

    Returns (xyz, valid); pixels with no finite positive depth are marked invalid (their xyz is 0).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    u, v = pixel_index(uv, camera)
    z = depth[v, u].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    x = (u - camera.cx) / camera.fx * z
    y = (v - camera.cy) / camera.fy * z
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


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz) with qw ≥ 0 of a rotation matrix (Shepperd's method, numerically safe branch)."""
    m = np.asarray(r, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-300))
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
