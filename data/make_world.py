"""Write a simulated seafloor dataset (12 robot streams with labels) in the shoal-rgbd/1 format.

    python data/make_world.py --env 1 --preset small --seed 0 --out datasets/env1-small
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from data.atomic_files import atomic_write
from data.config_dicts import add_set_argument, config_json, overridden
from data.dataset import DatasetInfo, write_dataset
from data.paths import DEFAULT_FRAMES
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
    atomic_write(out / "world_config.json", lambda p: p.write_text(config_json(cfg)))   # how it was made
    if not quiet:
        print(f"wrote {out}: {len(info.streams)} streams × {frames} frames in {time.perf_counter() - start:.1f} s")
    return info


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
    add_set_argument(ap, "WorldConfig", "size_m=120")
    a = ap.parse_args(argv)
    if (a.out / "dataset.json").exists():
        ap.error(f"{a.out} already holds a dataset; choose another --out or delete it")
    print(f"building env {a.env}, {a.imagery} imagery, preset {a.preset}, seed {a.seed} → {a.out}", flush=True)
    cfg = overridden(ap, WorldConfig(env=a.env, preset=a.preset, seed=a.seed, imagery=a.imagery), a.set)
    make_dataset(cfg, a.out, a.robots, a.frames, a.single_robot)


if __name__ == "__main__":
    main()
