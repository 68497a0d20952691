"""Bags vs datasets: does a mission recorded as robot bags map as well as the same mission read as a dataset?

    python eval/bench/bench_bags.py [--envs 1 2] [--robots 12] [--frames 70] [--max-frames N]
        [--storage mcap [sqlite3 ros1]] [--dataset DIR ...] [--seeds 0 1 2] [--out reports/bench-bags]

Per labelled world (built with data/make_world.py's `small` preset, seed 0, unless --dataset gives them): the
mission on the dataset (eval/mission.py); every robot's stream exported as a bag (data/export_bag.py: jpeg colour,
compressedDepth, Odometry + /tf_static), imported back (data/import_bag.py) and the same mission on the imports.
Both fused maps are scored against the ORIGINAL dataset's ground truth (bags carry no labels). Prints a markdown
table (and, with several --seeds of the robots' training, each path's mean ± std); the issue's bar is |AMI via
bags − AMI via dataset| ≤ 0.03. Each run starts from empty run folders (the
worlds under OUT/worlds are kept), so its seconds are a fresh mission's.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from data.config_dicts import add_set_argument, overridden
from data.dataset import read_info
from data.export_bag import ExportConfig, export_bag, topics
from data.import_bag import BagImportConfig, import_robot_bags
from data.make_world import make_dataset
from data.world import WorldConfig
from eval.groundtruth import ground_truth_from_dataset
from eval.metrics import score_map
from eval.mission import MissionConfig, run_mission
from eval.runcache import RunConfig
from eval.tasks import log


@dataclass
class Row:
    world: str
    via: str              # "dataset" or the bag storage
    ami: float
    frames: int           # frames the mission could use (imported, for bags)
    skipped: int          # frames exported but not imported
    seconds: dict
    seed: int = 0         # the robots' training seed


def world(env: int, root: Path, robots: int, frames: int) -> Path:
    """The labelled `small` world, seed 0 (built once under OUT/worlds)."""
    out = root / f"env{env}-small-seed0-{robots}x{frames}"
    if not (out / "dataset.json").is_file():
        shutil.rmtree(out, ignore_errors=True)
        log(f"building env {env}: {robots} robots × {frames} frames")
        make_dataset(WorldConfig(env=env, preset="small", seed=0), out, robots, frames, quiet=True)
    return out


def fresh(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    return path


def score(mission, gt) -> float:
    return float(score_map(mission.fused.cell_ids, mission.fused.labels, gt).ami)


def phases(mission) -> dict:
    """Seconds of the mission's two long phases, apart: on a shared machine a slow spell shows in one of them."""
    return {k: mission.report["seconds"][k] for k in ("vocabulary", "robots")}


def frames_used(mission) -> int:
    return sum(r["frames_used"] for r in mission.report["robots"].values())


def _via_dataset(dataset: Path, out: Path, cfg: MissionConfig, gt) -> Row:
    t = time.perf_counter()
    m = run_mission([dataset], fresh(out), cfg)
    return Row(dataset.name, "dataset", score(m, gt), frames_used(m), 0,
               {"mission": time.perf_counter() - t, **phases(m)})


def _via_bags(dataset: Path, out: Path, cfg: MissionConfig, gt, export: ExportConfig) -> Row:
    """Every stream → a bag → an imported one-stream dataset → the mission on all of them."""
    fresh(out)
    t = time.perf_counter()
    bags = [(s, out / "bags" / (s + ".bag" if export.storage == "ros1" else s)) for s in read_info(dataset).streams]
    (out / "bags").mkdir(parents=True)
    exported = sum(export_bag(dataset, s, bag, export, cfg.runs.max_frames) for s, bag in bags)
    t_export, t = time.perf_counter() - t, time.perf_counter()
    names = topics(export)
    base = BagImportConfig(names["rgb"], names["depth"], names["pose"], names["camera_info"])
    datasets = import_robot_bags(bags, out / "imported", base, log)
    imported = sum(len(list((d / r / "rgb").glob("*.png"))) for d, (r, _) in zip(datasets, bags))
    t_import, t = time.perf_counter() - t, time.perf_counter()
    m = run_mission(datasets, out / "mission", cfg)
    return Row(dataset.name, export.storage, score(m, gt), frames_used(m), exported - imported,
               {"export": t_export, "import": t_import, "mission": time.perf_counter() - t, **phases(m)})


def table(rows: list[Row]) -> str:
    lines = ["| world | robots' seed | via | AMI | AMI − via dataset | frames used | frames skipped | seconds |",
             "|---|---|---|---|---|---|---|---|"]
    ref = {(r.world, r.seed): r.ami for r in rows if r.via == "dataset"}
    for r in rows:
        diff = "" if r.via == "dataset" else f"{r.ami - ref[r.world, r.seed]:+.4f}"
        secs = ", ".join(f"{k} {v:.1f}" for k, v in r.seconds.items())
        lines.append(f"| {r.world} | {r.seed} | {r.via} | {r.ami:.4f} | {diff} | {r.frames} | {r.skipped} | {secs} |")
    lines += _seed_means(rows)
    return "\n".join(lines)


def _seed_means(rows: list[Row]) -> list[str]:
    """Mean ± std over the robots' training seeds per world and path: one seed moves a mission by about as much as
    jpeg does, so the bar is judged on means where several seeds ran."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r.world, r.via), []).append(r.ami)
    if max(map(len, groups.values()), default=0) < 2:
        return []
    out = ["", "| world | via | seeds | mean AMI ± std | mean − via dataset |", "|---|---|---|---|---|"]
    for (w, via), v in groups.items():
        diff = "" if via == "dataset" else f"{np.mean(v) - np.mean(groups[w, 'dataset']):+.4f}"
        out.append(f"| {w} | {via} | {len(v)} | {np.mean(v):.4f} ± {np.std(v):.4f} | {diff} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", choices=(1, 2), default=[1, 2])
    ap.add_argument("--dataset", type=Path, nargs="+", help="labelled worlds to use instead of building them")
    ap.add_argument("--robots", type=int, default=12, help="robots of a built world (a multiple of 4)")
    ap.add_argument("--frames", type=int, default=70, help="frames per robot of a built world")
    ap.add_argument("--max-frames", type=int, default=None, help="use (and export) only the first N frames")
    ap.add_argument("--storage", nargs="+", choices=("mcap", "sqlite3", "ros1"), default=["mcap"])
    ap.add_argument("--colour", choices=("jpeg", "png", "raw"), default="jpeg")
    ap.add_argument("--depth", choices=("raw", "compressed"), default="compressed")
    ap.add_argument("--jpeg-quality", type=int, default=95)
    ap.add_argument("--workers", type=int, default=0, help="robots trained side by side (0 = one per core)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="the robots' training seeds, each a mission")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-bags"))
    add_set_argument(ap, "MissionConfig", "runs.robot.model.num_topics=8")
    a = ap.parse_args(argv)
    cfg = overridden(ap, MissionConfig(runs=RunConfig(max_frames=a.max_frames, workers=a.workers)), a.set)
    rows = []
    try:
        worlds = a.dataset or [world(env, a.out / "worlds", a.robots, a.frames) for env in a.envs]
        for ds in worlds:
            info = read_info(ds)
            if not info.classes:
                raise ValueError(f"{ds}: not a labelled dataset (no classes): nothing to score against")
            gt = ground_truth_from_dataset(ds, info.streams, cfg.runs.robot.cells.cell_size, a.max_frames,
                                           cfg.runs.gt_stride)
            for seed in a.seeds:
                run = replace(cfg, runs=replace(cfg.runs, robot=replace(
                    cfg.runs.robot, train=replace(cfg.runs.robot.train, seed=seed))))
                out = a.out / ds.name / f"seed{seed}"
                rows.append(replace(_via_dataset(ds, out / "dataset", run, gt), seed=seed))
                for storage in a.storage:
                    export = ExportConfig(storage, a.colour, a.depth, a.jpeg_quality)
                    rows.append(replace(_via_bags(ds, out / storage, run, gt, export), seed=seed))
            log(f"{ds.name} done\n" + table(rows))
    except ValueError as e:
        print(f"bench_bags: {e}", file=sys.stderr)
        return 2
    quality = f" (quality {a.jpeg_quality})" if a.colour == "jpeg" else ""
    print(f"\nbags: {a.colour} colour{quality}, {a.depth} depth; max frames {a.max_frames or 'all'}\n" + table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
