"""Render speed: frames/s of Renderer.render at the default 320×240 (prints numbers, asserts nothing)."""
from __future__ import annotations

import argparse
import time

from data.paths import team_plan
from data.render import Renderer
from data.world import WorldConfig, make_world


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--env", type=int, default=1)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--frames", type=int, default=200)
    a = ap.parse_args(argv)
    world = make_world(WorldConfig(env=a.env, preset=a.preset))
    r = Renderer(world)
    poses = team_plan(world, 12, 250)["r00"].poses
    for i in range(5):
        r.render(poses[i], seed=i)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(a.frames):
        r.render(poses[i % len(poses)], seed=i)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    c = r.camera
    print(f"render {c.width}x{c.height} env{a.env} {a.preset}: {a.frames / dt:.1f} frames/s "
          f"({1000 * dt / a.frames:.2f} ms/frame wall, {1000 * cpu / a.frames:.2f} ms/frame CPU time "
          f"= {a.frames / cpu:.1f} frames/s per busy core; {a.frames} frames)")


if __name__ == "__main__":
    main()
