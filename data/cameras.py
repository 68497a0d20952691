"""Per-robot cameras and navigation for the simulator: beyond the paper's identical cameras and exact poses.

A real team's vehicles differ: white balance, exposure, gamma and resolution vary between cameras, and each vehicle
knows its pose only by dead reckoning. `CameraSpread` and `DriftConfig` (fields of WorldConfig, off by default, so
today's worlds are unchanged) give every robot its own camera response and navigation error, drawn from the stated
ranges by the world seed and the robot's name. The renderer draws true frames; the response changes only the
colour image (depth and labels are the true ones); the drift changes only the poses the dataset records (what the
robot believes), while frames are rendered from, and ground truth is written in, the true poses.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraSpread:
    """How much robots' cameras differ; each robot draws uniformly in these ranges (0 = identical cameras).

    gain: per-channel gains (white balance) in [1 - gain, 1 + gain]; exposure: a brightness factor in
    [1 - exposure, 1 + exposure]; gamma: the response exponent in [1 / (1 + gamma), 1 + gamma];
    low_res_share: the share of the team (rounded) whose camera has `low_res_scale` × the resolution (rendered at
    full size, downscaled and upscaled back: the same pixels, less detail)."""
    gain: float = 0.0
    exposure: float = 0.0
    gamma: float = 0.0
    low_res_share: float = 0.0
    low_res_scale: float = 0.5

    def __post_init__(self):
        for k in ("gain", "exposure"):
            if not 0.0 <= getattr(self, k) < 1.0:
                raise ValueError(f"CameraSpread.{k} must be in [0, 1), got {getattr(self, k)!r}")
        if not 0.0 <= self.gamma <= 2.0:
            raise ValueError(f"CameraSpread.gamma must be in [0, 2], got {self.gamma!r}")
        if not 0.0 <= self.low_res_share <= 1.0:
            raise ValueError(f"CameraSpread.low_res_share must be in [0, 1], got {self.low_res_share!r}")
        if not 0.05 <= self.low_res_scale <= 1.0:
            raise ValueError(f"CameraSpread.low_res_scale must be in [0.05, 1], got {self.low_res_scale!r}")

    @property
    def off(self) -> bool:
        return self.gain == self.exposure == self.gamma == self.low_res_share == 0.0


# `shoal-make-world --cameras NAME`: strong is the mismatch issue 37 measured (gains 0.7–1.3, gamma 0.8–1.25);
# mild is what a team of one vehicle model with auto white balance shows.
CAMERA_PRESETS = {"none": CameraSpread(), "mild": CameraSpread(gain=0.1, exposure=0.1, gamma=0.1),
                  "strong": CameraSpread(gain=0.3, exposure=0.2, gamma=0.25)}


@dataclass(frozen=True)
class CameraResponse:
    """One robot's camera: per-channel gains (R, G, B), exposure, gamma and resolution scale (1 = full)."""
    gain: tuple = (1.0, 1.0, 1.0)
    exposure: float = 1.0
    gamma: float = 1.0
    scale: float = 1.0

    @property
    def colour_identity(self) -> bool:
        return self.gain == (1.0, 1.0, 1.0) and self.exposure == 1.0 and self.gamma == 1.0


def _robot_rng(seed: int, name: str, what: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode()), what])


def draw_cameras(spread: CameraSpread, names: list[str], seed: int) -> dict[str, Optional[CameraResponse]]:
    """Each robot's camera (None: the ideal one), drawn by the world seed and the robot's name."""
    if spread.off:
        return {n: None for n in names}
    n_low = int(round(spread.low_res_share * len(names)))
    low = set(sorted(names, key=lambda n: _robot_rng(seed, n, 1).random())[:n_low])
    out = {}
    for n in names:
        u = _robot_rng(seed, n, 0).uniform(-1.0, 1.0, 5)
        out[n] = CameraResponse(tuple(float(1.0 + spread.gain * x) for x in u[:3]), float(1.0 + spread.exposure * u[3]),
                                float((1.0 + spread.gamma) ** u[4]), spread.low_res_scale if n in low else 1.0)
    return out


def apply_response(col: np.ndarray, resp: CameraResponse) -> np.ndarray:
    """Linear colour (N, 3) in 0..1 as this camera records it: gain and exposure, clipped, then its gamma."""
    g = np.asarray(resp.gain, np.float32) * np.float32(resp.exposure)
    return np.power(np.clip(col * g[None, :], 0.0, 1.0), np.float32(1.0 / resp.gamma))


def lower_resolution(rgb: np.ndarray, scale: float) -> np.ndarray:
    """The image a camera of `scale` × the resolution gives, brought back to this size (area down, linear up)."""
    if scale >= 1.0:
        return rgb
    h, w = rgb.shape[:2]
    small = cv2.resize(rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class DriftConfig:
    """Dead-reckoning error per robot (DVL + INS): a constant heading bias (σ degrees), a speed-scale error (σ % of
    the distance) and a random walk (σ per step, % of the step's length, per horizontal axis), each robot's drawn by
    the world seed. The robot starts at a true fix; depth (z) is absolute (a pressure sensor). 0 = exact poses.
    A heading bias of b rad moves a point d metres from the start by b·d, so σ 0.57° ≈ 1 % of the distance."""
    heading_bias_deg: float = 0.0
    speed_scale_pct: float = 0.0
    random_walk_pct: float = 0.0

    def __post_init__(self):
        for k in ("heading_bias_deg", "speed_scale_pct", "random_walk_pct"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 50.0):
                raise ValueError(f"DriftConfig.{k} must be in [0, 50], got {v!r}")

    @property
    def off(self) -> bool:
        return self.heading_bias_deg == self.speed_scale_pct == self.random_walk_pct == 0.0

    @classmethod
    def percent(cls, pct: float) -> "DriftConfig":
        """`shoal-make-world --drift PCT`: every error at PCT % of the distance (heading bias PCT/100 rad)."""
        return cls(float(np.degrees(pct / 100.0)), float(pct), float(pct))


def drifted_poses(poses: np.ndarray, cfg: DriftConfig, seed: int, name: str) -> np.ndarray:
    """(F, 4, 4) poses as the robot estimates them by dead reckoning from its true poses (F, 4, 4)."""
    rng = _robot_rng(seed, name, 2)
    bias = np.radians(cfg.heading_bias_deg) * rng.standard_normal()
    scale = 1.0 + cfg.speed_scale_pct / 100.0 * rng.standard_normal()
    c, s = np.cos(bias), np.sin(bias)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    step = np.diff(poses[:, :2, 3], axis=0)
    walk = cfg.random_walk_pct / 100.0 * np.linalg.norm(step, axis=1, keepdims=True) * rng.standard_normal(step.shape)
    est_step = scale * step @ rz[:2, :2].T + walk
    est = poses.copy()
    est[1:, :2, 3] = poses[0, :2, 3] + np.cumsum(est_step, axis=0)
    est[:, :3, :3] = rz @ poses[:, :3, :3]
    return est
