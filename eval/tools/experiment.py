"""The paper's evaluation protocol on shoal-rgbd/1 datasets: the command (eval/experiment.py is the library).

    shoal-experiment --dataset DIR [DIR ...] --trials 10 --out REPORT

Trains each robot once (runs and words cached, so a rerun resumes), runs the single-robot baseline, then fuses random
robot subsets with every method per trial, and writes results.json, table1.md and figures 4–6.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from data.config_dicts import add_device_argument, add_set_argument, overridden
from eval.experiment import DEVICES, ExperimentConfig, run_experiment
from eval.methods import MEDOID, PROTOCOL_METHODS, get
from eval.protocol import ProtocolConfig
from eval.runcache import RunConfig
from eval.tasks import TaskFailed, add_scheduler_argument
from models.device import resolve_devices


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", required=True, type=Path)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--methods", nargs="+", default=list(PROTOCOL_METHODS))
    ap.add_argument("--add-methods", nargs="+", default=[], help="added to --methods: the opt-in rows, e.g. "
                    f"{MEDOID} (a flow-back per τ of its grid)")
    ap.add_argument("--max-robots", type=int, default=None)
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of each stream")
    ap.add_argument("--runs", type=Path, default=Path("runs"), help="where trained robot runs are cached")
    add_scheduler_argument(ap)
    add_set_argument(ap, "ExperimentConfig", "runs.robot.model.num_topics=8, protocol.fusion.merge_own=false; "
                     "the full config is written to OUT/config.json")
    add_device_argument(ap, DEVICES)
    a = ap.parse_args(argv)
    a.methods += [m for m in a.add_methods if m not in a.methods]
    for m in a.methods:  # refuse a typo before hours of training, not after
        try:
            if not get(m).in_trials:
                ap.error(f"{m!r} is a single-robot row, always scored; --methods takes fused methods")
        except ValueError as e:
            ap.error(str(e))
    cfg = ExperimentConfig(ProtocolConfig(trials=a.trials, methods=tuple(a.methods), max_robots=a.max_robots),
                           RunConfig(run_root=a.runs, max_frames=a.max_frames, scheduler=a.scheduler))
    cfg = overridden(ap, cfg, a.set)
    try:
        resolve_devices(cfg, DEVICES)   # a GPU this machine lacks: refused before hours of training
    except ValueError as e:
        ap.error(str(e))
    for d in a.dataset:
        if not (d / "dataset.json").is_file():
            print(f"error: {d} is not a shoal-rgbd dataset (no dataset.json)", file=sys.stderr)
            return 2
    try:
        run_experiment(a.dataset, a.out, cfg, "shoal-experiment " + shlex.join(sys.argv[1:] if argv is None else argv))
    except TaskFailed as e:   # its message names the task and the error; finished runs stay cached for a rerun
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((a.out / "table1.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
