"""Typed records that leave the data stage. Everything downstream sees frames only through these."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

UNLABELLED = -1  # in-memory label value for pixels without ground truth


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels (OpenCV convention: z forward, x right, y down)."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        try:
            return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                       float(d["cx"]), float(d["cy"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"bad camera record {d!r}: {e}") from None


@dataclass
class Frame:
    """One RGB-D observation.

    rgb: (H, W, 3) uint8, or None from a reader asked for geometry and labels only (the ground truth);
    depth: (H, W) float32 metres along the optical axis, 0 = no depth;
    pose: (4, 4) float64 camera-to-world, as the robot knows it; labels: (H, W) int32 class ids or None,
    UNLABELLED = -1; true_pose: the true camera-to-world pose where it differs from `pose` (a simulated robot's
    navigation drift; the ground truth is placed with it), else None.
    """
    rgb: Optional[np.ndarray]
    depth: np.ndarray
    pose: np.ndarray
    camera: Camera
    labels: Optional[np.ndarray]
    t: float
    index: int
    stream: str = ""
    true_pose: Optional[np.ndarray] = None
