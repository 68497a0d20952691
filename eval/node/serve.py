"""The fusion node's command (eval/node/node.py is the node):

    shoal-fuse --fleet CONFIG --out DIR [--duration S] [--gt GT.npz] [--rerun PATH] [--device D]
    python eval/node/serve.py …
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace

from eval.metrics import load_ground_truth
from eval.node.node import run_node
from train.fleet.config import FleetConfig


def _open_recorder(args, scored: bool):
    """The Rerun recorder --rerun asks for (rerun loads only then), or None; an AMI plot only when scored."""
    if not args.rerun:
        return None
    from eval.recording import METRICS, MissionRecorder
    return MissionRecorder(args.rerun, live=args.rerun_live, metrics=[m for m in METRICS if scored or m != "ami"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", required=True, help="fleet config JSON")
    ap.add_argument("--out", required=True, help="output folder (fused map, report, cache)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--gt", default=None, help="ground truth npz (cell_ids, classes); overrides the config")
    ap.add_argument("--ready-file", default=None, help="touched once subscribed (for scripts and tests)")
    ap.add_argument("--rerun", default=None, metavar="PATH",
                    help="also log every fusion (map, metrics) to this Rerun recording (.rrd; open with `rerun PATH`)")
    ap.add_argument("--rerun-live", action="store_true",
                    help="with --rerun: also stream to a Rerun viewer on 127.0.0.1:9876 if one is running")
    ap.add_argument("--insecure", action="store_true",
                    help='run unsigned when the config names no keys (as "auth": {"mode": "none"}; a trusted '
                    'network only)')
    ap.add_argument("--device", default=None, help="where CLEAR runs: auto (the GPU where torch sees one, else the "
                    'CPU), cpu, cuda or cuda:N; overrides the config\'s "fusion": {"device": ...} (default auto)')
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s fuse %(levelname)s %(message)s")
    try:
        cfg = FleetConfig.load(args.fleet)
        cfg = cfg.allowing_insecure() if args.insecure else cfg
        cfg = cfg if args.device is None else replace(cfg, fusion=dict(cfg.fusion, device=args.device))
        gt = load_ground_truth(args.gt) if args.gt else None
    except ValueError as e:
        print(f"fuse.py: {e}", file=sys.stderr)
        return 2
    recorder = _open_recorder(args, scored=gt is not None or bool(cfg.ground_truth))
    try:
        node = run_node(cfg, args.out, args.duration, gt, args.ready_file, recorder=recorder)
    except ValueError as e:   # refused at start: no keys, no mission parameters
        if recorder is not None:
            recorder.close()
        print(f"fuse.py: {e}", file=sys.stderr)
        return 2
    print(json.dumps(node.report(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
