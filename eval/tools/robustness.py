"""The robustness sweep: camera mismatch, navigation drift and the layout against the recommended method and the
single robot.

    shoal-robustness --env 1 2 --seed 0 --out reports/robustness [--imagery sim photo] [--photometric none gain]
    shoal-robustness --env 1 2 --seed 1 --variants none --photometric none --overlap 0 0.2 --drift 0 0.5 1 2

Renders each small world once per camera variant (none, mild, strong, a quarter of the team at half resolution,
both), trains every robot once per photometric mode (runs cached under --runs), scores the flow-back over all 12
robots and the single robot on the true ground truth, and writes OUT/results.json, OUT/table.md and
OUT/ami_vs_drift.png. --drift and --overlap take several values: a row for each (layouts: data/paths.py). The team
camera calibration runs the robots again where their cameras differ (--set runs.calibration.passes=0: off).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from data.config_dicts import add_set_argument, overridden
from eval.robustness import VARIANTS, SweepConfig, World, run_sweep
from eval.runcache import RunConfig
from models.photometric import MODES


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", type=int, nargs="+", choices=(1, 2), default=[1, 2])
    ap.add_argument("--seed", type=int, nargs="+", default=[0])
    ap.add_argument("--imagery", nargs="+", choices=("sim", "photo"), default=["sim"])
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(SweepConfig.variants))
    ap.add_argument("--photometric", nargs="+", choices=MODES, default=list(SweepConfig.photometric),
                    help="the robots' photometric modes compared (models/photometric.py)")
    ap.add_argument("--drift", type=float, nargs="+", default=[0.0], metavar="PCT",
                    help="navigation drift levels, %% of distance (a row each)")
    ap.add_argument("--overlap", type=float, nargs="+", default=[0.0], metavar="F",
                    help="layouts: each part reaches F × a part's height into its neighbours (0: disjoint)")
    ap.add_argument("--frames", type=int, default=70, help="frames per robot of each rendered world (small: 70)")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of each stream")
    ap.add_argument("--no-single", action="store_true", help="leave out the single-robot baseline (its run is the "
                    "longest)")
    ap.add_argument("--out", type=Path, default=Path("reports/robustness"))
    ap.add_argument("--datasets", type=Path, default=Path("datasets/robustness"))
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    add_set_argument(ap, "SweepConfig", "runs.robot.photometric.calibration_frames=30, working_width=0")
    a = ap.parse_args(argv)
    try:
        cfg = SweepConfig(tuple(a.variants), tuple(a.drift), tuple(a.overlap), tuple(a.photometric), a.frames,
                          single=not a.no_single, runs=RunConfig(run_root=a.runs, max_frames=a.max_frames))
    except ValueError as e:
        ap.error(str(e))
    cfg = overridden(ap, cfg, a.set)
    worlds = [World(e, s, i) for i in a.imagery for s in a.seed for e in a.env]
    run_sweep(worlds, cfg, a.datasets, a.out)
    print((a.out / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
