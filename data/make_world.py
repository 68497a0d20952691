"""Write a simulated seafloor dataset (12 robot streams with labels) in the shoal-rgbd/1 format.

    python data/make_world.py --env 1 --preset small --seed 0 --out datasets/env1-small
    python data/make_world.py --env 1 --preset small --seed 1 --cameras strong --drift 1 --out datasets/env1-cam

--cameras gives every robot its own camera (data/cameras.py: CAMERA_PRESETS; fine-tune with
--set cameras.gain=0.2, cameras.low_res_share=0.25); --drift PCT its own dead-reckoning error (or
--set drift.heading_bias_deg=0.3). Both are drawn per robot from the world seed; both are off by default.
--set paths.overlap=0.2 (and paths.revisit=true) lays the robots' parts over their neighbours' (data/paths.py).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dataclasses import asdict

from data.atomic_files import atomic_write
from data.cameras import CAMERA_PRESETS, DriftConfig
from data.config_dicts import add_set_argument, overridden
from data.dataset import DatasetInfo, write_dataset
from data.paths import DEFAULT_FRAMES, PathConfig
from data.simulate import simulate_streams
from data.world import WorldConfig


def make_dataset(cfg: WorldConfig, out: Path, n_robots: int = 12, frames: int | None = None,
                 single_robot: bool = False, quiet: bool = False) -> DatasetInfo:
    frames = frames or DEFAULT_FRAMES[cfg.preset]
    streams = simulate_streams(cfg, n_robots, frames, single_robot=single_robot)
    world = next(iter(streams.values())).renderer.world
    start = time.perf_counter()
    total = sum(len(s) for s in streams.values())
    done = {"n": 0}

    def progress(stream: str, n: int) -> None:
        done["n"] += 1
        if not quiet and (n == len(streams[stream]) or n % 50 == 0):
            rate = done["n"] / max(time.perf_counter() - start, 1e-9)
            print(f"  {stream}: {n}/{len(streams[stream])} frames  (total {done['n']}/{total}, {rate:.1f} frames/s)",
                  flush=True)

    imagery = "" if cfg.imagery == "sim" else f"{cfg.imagery}-"
    name = f"env{cfg.env}-{imagery}{cfg.preset}-seed{cfg.seed}" + ("-single" if single_robot else "")
    info = write_dataset(out, streams, name=name, classes=list(world.class_names), progress=progress)
    atomic_write(out / "world_config.json", lambda p: p.write_text(_world_config_json(cfg)))   # how it was made
    if not quiet:
        print(f"wrote {out}: {len(info.streams)} streams × {frames} frames in {time.perf_counter() - start:.1f} s")
    return info


def _world_config_json(cfg: WorldConfig) -> str:
    """How the world was made; the camera, drift and layout settings only when on, so today's worlds' files are
    unchanged."""
    d = asdict(cfg)
    for k in ("cameras", "drift"):
        if getattr(cfg, k).off:
            del d[k]
    if cfg.paths == PathConfig():
        del d["paths"]
    return json.dumps(d, indent=1, sort_keys=True, default=str)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", type=int, choices=(1, 2), default=1)
    ap.add_argument("--preset", choices=("paper", "small"), default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--imagery", choices=("sim", "photo"), default="sim",
                    help="sim: procedural seafloor classes; photo: classes textured with real photographs")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--robots", type=int, default=12, help="multiple of 4 (4 quadrants × parts)")
    ap.add_argument("--frames", type=int, default=None, help="frames per robot (default: paper 250, small 70)")
    ap.add_argument("--single-robot", action="store_true", help="baseline: one robot over all 12 parts")
    ap.add_argument("--cameras", choices=sorted(CAMERA_PRESETS), default="none",
                    help="per-robot camera mismatch (white balance, exposure, gamma), drawn per robot by the seed")
    ap.add_argument("--drift", type=float, default=0.0, metavar="PCT",
                    help="per-robot navigation drift, %% of the distance travelled (heading bias, speed scale, "
                    "random walk); the dataset's poses.csv holds the robot's estimate, poses_true.csv the truth")
    add_set_argument(ap, "WorldConfig", "size_m=120, cameras.low_res_share=0.25")
    a = ap.parse_args(argv)
    if (a.out / "dataset.json").exists():
        ap.error(f"{a.out} already holds a dataset; choose another --out or delete it")
    print(f"building env {a.env}, {a.imagery} imagery, preset {a.preset}, seed {a.seed} → {a.out}", flush=True)
    if not 0.0 <= a.drift <= 50.0:
        ap.error(f"--drift must be in [0, 50] %, got {a.drift}")
    cfg = WorldConfig(env=a.env, preset=a.preset, seed=a.seed, imagery=a.imagery, cameras=CAMERA_PRESETS[a.cameras],
                      drift=DriftConfig.percent(a.drift))
    cfg = overridden(ap, cfg, a.set)
    make_dataset(cfg, a.out, a.robots, a.frames, a.single_robot)


if __name__ == "__main__":
    main()
