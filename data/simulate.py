"""In-memory simulated robot streams: world + plan + renderer → Frames, rendered lazily (no disk)."""
from __future__ import annotations

import zlib
from typing import Iterator, Optional

import numpy as np
from torch.utils.data import IterableDataset

from data.cameras import CameraResponse, draw_cameras, drifted_poses
from data.paths import PathConfig, RobotPlan, single_robot_plan, team_plan
from data.render import RenderConfig, Renderer
from data.types import Frame
from data.world import World, WorldConfig, make_world


class _SimulatedStream(IterableDataset):
    """One robot's frames, rendered on iteration (re-iterable, deterministic: the same frames every pass).

    response: the robot's own camera (None: the ideal one); believed: the poses the robot records (its navigation's
    estimate; None: the true poses). Frames are rendered from the plan's true poses."""

    def __init__(self, renderer: Renderer, plan: RobotPlan, seed: int = 0, response: Optional[CameraResponse] = None,
                 believed: Optional[np.ndarray] = None):
        super().__init__()
        self.renderer, self.plan, self.seed = renderer, plan, seed
        self.response, self.believed = response, believed
        self.name = plan.name
        self.skipped: dict[str, int] = {}   # same interface as StreamDataset; rendering never skips

    def __len__(self) -> int:
        return len(self.plan.poses)

    def frame(self, i: int) -> Frame:
        pose = self.plan.poses[i]
        rgb, depth, labels = self.renderer.render(pose, seed=[self.seed, zlib.crc32(self.name.encode()), i],
                                                  response=self.response)
        if self.believed is None:
            return Frame(rgb=rgb, depth=depth, pose=pose.copy(), camera=self.renderer.camera, labels=labels,
                         t=float(self.plan.t[i]), index=i, stream=self.name)
        return Frame(rgb=rgb, depth=depth, pose=self.believed[i].copy(), camera=self.renderer.camera, labels=labels,
                     t=float(self.plan.t[i]), index=i, stream=self.name, true_pose=pose.copy())

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)


def simulate_streams(cfg: WorldConfig, n_robots: int = 12, frames: Optional[int] = None,
                     render_cfg: RenderConfig = RenderConfig(), path_cfg: Optional[PathConfig] = None,
                     world: Optional[World] = None, single_robot: bool = False) -> dict[str, _SimulatedStream]:
    """{"r00": stream, ...}. single_robot=True gives the baseline: one robot over all 12 parts in sequence. Each
    robot's camera and navigation drift come from cfg.cameras and cfg.drift (data/cameras.py; off by default), the
    layout from cfg.paths unless path_cfg is given."""
    world = world or make_world(cfg)
    path_cfg = path_cfg or cfg.paths
    renderer = Renderer(world, cfg=render_cfg)
    if single_robot:
        plans = {"r00": single_robot_plan(world, frames, cfg=path_cfg)}
    else:
        plans = team_plan(world, n_robots, frames, cfg=path_cfg)
    cams = draw_cameras(cfg.cameras, sorted(plans), cfg.seed)
    believed = {n: None if cfg.drift.off else drifted_poses(p.poses, cfg.drift, cfg.seed, n) for n, p in plans.items()}
    return {n: _SimulatedStream(renderer, p, seed=cfg.seed, response=cams[n], believed=believed[n])
            for n, p in plans.items()}
