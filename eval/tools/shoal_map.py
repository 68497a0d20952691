"""Your robots' recordings → one fused map, with no label anywhere (eval/mission.py is the library).

    shoal-map --dataset DIR [DIR ...] --out OUT
    shoal-map --bag r00=BAG --bag r01=BAG ... --rgb TOPIC --depth TOPIC --pose TOPIC --camera-info TOPIC --out OUT

A BAG is a ROS 1 .bag, a ROS 2 bag folder (MCAP or sqlite3) or a folder of split bags, one per robot. Bags are
imported once into OUT/imported/<robot>/ (shoal-rgbd/1); the robots' runs are cached under OUT/robots/, so a
rerun resumes. Writes OUT/fused.npz, fused.png, report.json and robots/<name>/ (see eval/mission.py).
"""
from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path

from data.bag_tf import parse_body_to_camera
from data.config_dicts import add_device_argument, add_set_argument, config_json, overridden
from data.import_bag import BagImportConfig, import_robot_bags
from eval.mission import DEVICES, MissionConfig, run_mission
from eval.runcache import RunConfig
from eval.tasks import TaskFailed, add_scheduler_argument, log
from models.device import resolve_devices


def robot_bag(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or not path:
        raise argparse.ArgumentTypeError(f"--bag wants NAME=PATH (name: letters, digits, _ . -), got {text!r}")
    return name, Path(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", nargs="+", type=Path, help="shoal-rgbd/1 dataset(s): every stream is a robot")
    src.add_argument("--bag", action="append", type=robot_bag, metavar="NAME=PATH", help="one robot's bag, repeated")
    ap.add_argument("--out", type=Path, required=True)
    for topic in ("rgb", "depth", "pose", "camera-info"):
        ap.add_argument(f"--{topic}", help=f"with --bag: the {topic} topic")
    ap.add_argument("--tf-static", default="/tf_static", help="with --bag: static transforms topic")
    ap.add_argument("--body-to-camera", type=float, nargs="+", metavar="V",
                    help="with --bag: T_body_camera overriding /tf_static (x y z qx qy qz qw, or 16 numbers)")
    ap.add_argument("--max-dt", type=float, default=0.05, help="with --bag: s between paired colour/depth/pose")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of each robot")
    ap.add_argument("--workers", type=int, default=0, help="robots trained side by side (0 = one per core)")
    add_scheduler_argument(ap)
    add_set_argument(ap, "MissionConfig", "runs.robot.model.num_topics=8, method=clear-corr-0.65")
    add_device_argument(ap, DEVICES)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    runs = RunConfig(max_frames=a.max_frames, workers=a.workers, scheduler=a.scheduler)
    cfg = overridden(ap, MissionConfig(runs=runs), a.set)
    try:
        resolve_devices(cfg, DEVICES)   # before the bags' import
        if a.bag:
            missing = [t for t in ("rgb", "depth", "pose", "camera_info") if not getattr(a, t)]
            if missing:
                ap.error("--bag needs " + ", ".join(f"--{t.replace('_', '-')}" for t in missing))
            extr = None if a.body_to_camera is None else parse_body_to_camera(a.body_to_camera)
            base = BagImportConfig(a.rgb, a.depth, a.pose, a.camera_info, max_dt=a.max_dt, body_to_camera=extr,
                                   tf_static=a.tf_static)
            datasets = import_robot_bags(a.bag, a.out / "imported", base, log)
        else:
            datasets = a.dataset
            for d in datasets:
                if not (d / "dataset.json").is_file():
                    raise ValueError(f"{d} is not a shoal-rgbd dataset (no dataset.json)")
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "config.json").write_text(config_json(cfg))
        mission = run_mission(datasets, a.out, cfg)
    except (ValueError, TaskFailed) as e:   # a bad bag, dataset or stream (in a robot's task): a message naming it
        print(f"error: {e}", file=sys.stderr)
        return 2
    r = mission.report
    print(json.dumps({k: r[k] for k in ("cells", "global_labels", "team_topics", "bytes_per_exchange", "seconds")
                      } | ({"ami": r["ami"]} if "ami" in r else {}), indent=1))
    log(f"wrote {a.out}/fused.npz, fused.png, mission.rrd, report.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
