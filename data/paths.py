"""Lawnmower coverage plans: the 12-robot team (4 quadrants × 3 parts) and the single-robot baseline.

By default the parts are disjoint (the paper's layout). `PathConfig.overlap` extends every part into its
neighbours (strips above and below, within and across quadrants, and the quadrant across the east–west boundary),
and `revisit` ends each part with a pass back across its lanes, so tracks meet and a robot's navigation drift meets
its neighbours' (docs/robustness.md).

Poses are 4×4 camera-to-world, OpenCV camera convention (z forward = world −z when looking down,
image up = direction of travel). World x east, y north, z up.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

# `World` in the annotations is data.world.World, not imported: data.world holds a PathConfig (WorldConfig.paths),
# and a module importing the other both ways would be a cycle (annotations are never evaluated here)

DEFAULT_FRAMES = {"paper": 250, "small": 70}


@dataclass(frozen=True)
class PathConfig:
    altitude_m: float = 4.0       # above the local (smoothed) floor: robots follow the terrain
    rate_hz: float = 3.0          # frame time stamps
    margin_m: float = 3.0         # keep the camera footprint inside the world
    tilt_jitter_deg: float = 1.5  # small roll/pitch wobble of a real vehicle
    seed: int = 0
    overlap: float = 0.0          # each part's lanes reach this × a part's height into every neighbouring part
    revisit: bool = False         # end each part with a pass back across its lanes (the track crosses itself)

    def __post_init__(self):
        if not (isinstance(self.overlap, (int, float)) and 0.0 <= self.overlap <= 0.5):
            raise ValueError(f"PathConfig.overlap must be in [0, 0.5] (a fraction of a part's height), "
                             f"got {self.overlap!r}")


@dataclass
class RobotPlan:
    name: str
    poses: np.ndarray     # (F, 4, 4) float64
    t: np.ndarray         # (F,) seconds, increasing
    parts: list           # (quadrant, part) pairs covered, in order


def _part_rect(world: World, quadrant: int, part: int, parts_per_quadrant: int, margin: float,
               overlap: float = 0.0) -> tuple:
    """(x0, y0, x1, y1) of one part's lanes: quadrants 0 SW, 1 SE, 2 NW, 3 NE, each cut into strips south→north.
    overlap: every edge facing a neighbour (not the world's edge, where the footprint must stay inside) moves out
    by overlap × the part's height; 0 is the disjoint layout exactly."""
    xmin, ymin, _, _ = world.bounds
    half = world.size / 2
    qx, qy = xmin + (quadrant % 2) * half, ymin + (quadrant // 2) * half
    h = half / parts_per_quadrant
    y0 = qy + part * h
    x0, y0_, x1, y1 = qx + margin, y0 + min(margin, h / 4), qx + half - margin, y0 + h - min(margin, h / 4)
    if overlap == 0:
        return (x0, y0_, x1, y1)
    e = overlap * h
    west = quadrant % 2 == 0            # a west quadrant's east side faces the east quadrant, and vice versa
    south_edge = quadrant // 2 == 0 and part == 0
    north_edge = quadrant // 2 == 1 and part == parts_per_quadrant - 1
    return (x0 if west else x0 - e, y0_ if south_edge else y0_ - e,
            x1 + e if west else x1, y1 if north_edge else y1 + e)


def _lawnmower_waypoints(rect: tuple, frames: int, revisit: bool = False) -> np.ndarray:
    """Boustrophedon lanes along x; the lane count makes lane spacing ≈ frame spacing along the path. revisit: then
    to the part's middle and back across every lane to the first (the path, and so the frame spacing, grows by
    about the part's height plus half its width: the frames per robot stay the same)."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    lanes = max(1, int(round(np.sqrt(max(h, 1e-6) * frames / max(w, 1e-6)))))
    ys = y0 + (np.arange(lanes) + 0.5) * h / lanes
    pts = []
    for i, y in enumerate(ys):
        xs = (x0, x1) if i % 2 == 0 else (x1, x0)
        pts += [(xs[0], y), (xs[1], y)]
    if revisit:
        xm = (x0 + x1) / 2
        pts += [(xm, ys[-1]), (xm, ys[0])]
    return np.asarray(pts, np.float64)


def _sample_path(waypoints: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (F, 2) evenly spaced by arc length along the polyline, and the heading (rad) at each."""
    seg = np.diff(waypoints, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.linspace(0.0, cum[-1], frames, endpoint=frames == 1) if cum[-1] > 0 else np.zeros(frames)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    a = ((s - cum[k]) / np.maximum(seg_len[k], 1e-9))[:, None]
    pos = waypoints[k] + a * seg[k]
    heading = np.arctan2(seg[k, 1], seg[k, 0])
    return pos, heading


def _camera_pose(x: float, y: float, z: float, heading: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """Downward camera: z_cam = world −z, image up (−y_cam) = heading, then small roll/pitch in the camera frame."""
    c, s = np.cos(heading), np.sin(heading)
    y_cam = np.array([-c, -s, 0.0])
    z_cam = np.array([0.0, 0.0, -1.0])
    r = np.stack([np.cross(y_cam, z_cam), y_cam, z_cam], axis=1)
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    ry = np.array([[cr, 0, sr], [0, 1, 0], [-sr, 0, cr]])
    pose = np.eye(4)
    pose[:3, :3] = r @ rx @ ry
    pose[:3, 3] = (x, y, z)
    return pose


def _follow_terrain_z(world: World, xy: np.ndarray, altitude: float) -> np.ndarray:
    """Camera height: altitude above the floor averaged over a few metres (vehicles don't bob over each coral)."""
    off = np.linspace(-2.0, 2.0, 5)
    ox, oy = np.meshgrid(off, off)
    px = xy[:, 0:1] + ox.ravel()[None]
    py = xy[:, 1:2] + oy.ravel()[None]
    return world.height_at(px, py).mean(axis=1).astype(np.float64) + altitude


def _poses_along(world: World, rect_list: list, frames_each: int, cfg: PathConfig, rng: np.random.Generator) -> np.ndarray:
    out = []
    for rect in rect_list:
        pos, heading = _sample_path(_lawnmower_waypoints(rect, frames_each, cfg.revisit), frames_each)
        z = _follow_terrain_z(world, pos, cfg.altitude_m)
        jit = np.radians(cfg.tilt_jitter_deg) * rng.standard_normal((frames_each, 2))
        out += [_camera_pose(p[0], p[1], zz, h, j[0], j[1]) for p, zz, h, j in zip(pos, z, heading, jit)]
    return np.stack(out)


def team_plan(world: World, n_robots: int = 12, frames: Optional[int] = None,
              cfg: PathConfig = PathConfig()) -> dict[str, RobotPlan]:
    """n_robots = 4 × parts per quadrant (12 = the paper's team); each robot covers its own part."""
    if n_robots < 4 or n_robots % 4:
        raise ValueError(f"team_plan: n_robots must be a positive multiple of 4 (4 quadrants), got {n_robots}")
    frames = frames or DEFAULT_FRAMES.get(world.cfg.preset, 250)
    ppq = n_robots // 4
    plans = {}
    for r in range(n_robots):
        q, p = divmod(r, ppq)
        rng = np.random.default_rng([cfg.seed, world.cfg.seed, r])
        poses = _poses_along(world, [_part_rect(world, q, p, ppq, cfg.margin_m, cfg.overlap)], frames, cfg, rng)
        name = f"r{r:02d}"
        plans[name] = RobotPlan(name, poses, np.arange(frames) / cfg.rate_hz, [(q, p)])
    return plans


def single_robot_plan(world: World, frames_per_part: Optional[int] = None, parts_per_quadrant: int = 3,
                      cfg: PathConfig = PathConfig()) -> RobotPlan:
    """The baseline: one robot runs all 4 × parts_per_quadrant parts in sequence (same frames as the team)."""
    frames_per_part = frames_per_part or DEFAULT_FRAMES.get(world.cfg.preset, 250)
    parts = [(q, p) for q in range(4) for p in range(parts_per_quadrant)]
    rects = [_part_rect(world, q, p, parts_per_quadrant, cfg.margin_m, cfg.overlap) for q, p in parts]
    rng = np.random.default_rng([cfg.seed, world.cfg.seed, 1000])
    poses = _poses_along(world, rects, frames_per_part, cfg, rng)
    return RobotPlan("r00", poses, np.arange(len(poses)) / cfg.rate_hz, parts)
