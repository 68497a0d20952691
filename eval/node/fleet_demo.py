"""`make fleet-demo`: 12 robot processes of a `small` world + the fusion node, over Zenoh on loopback.

    python eval/node/fleet_demo.py [--frames 70] [--max-seconds 900] [--out runs/fleet-demo]

Builds (once) the dataset, the mission vocabulary and the per-cell ground truth, writes a fleet config with a
free loopback port, starts the fusion node (`eval/node/serve.py`) and 12 × `train/online.py --fleet`, and prints each fusion's robots,
cells and AMI as they arrive, so the fused map can be seen improving. Everything is killed at --max-seconds.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from eval.node.localfleet import (ROOT, demo_config, ensure_dataset, ensure_ground_truth, ensure_vocabulary, free_port,
                                  mission_params)
from train.fleet.keyfiles import write_keys


def _print_timeline(path: Path, seen: int, t0: float) -> int:
    if not path.exists():
        return seen
    lines = path.read_text().splitlines()
    for line in lines[seen:]:
        r = json.loads(line)
        ami = f"AMI {r['ami']:.3f}" if "ami" in r else "no ground truth"
        print(f"[{time.monotonic() - t0:6.1f}s] fusion #{r['fusion']}: {r['robots']:2d} robots, {r['cells']:5d} cells, "
              f"{r['labels']:2d} labels, {ami}", flush=True)
    return len(lines)


def _stop_all(procs: dict[str, subprocess.Popen]) -> None:
    """Kill the robots, SIGTERM the node (it writes a final fusion and report), and reap every process."""
    for name, p in procs.items():
        if name != "node" and p.poll() is None:
            p.kill()
    for name, p in procs.items():
        if name != "node":
            p.wait()
    node = procs.get("node")
    if node is None:
        return
    if node.poll() is None:
        node.send_signal(signal.SIGTERM)
    try:
        node.wait(timeout=60)
    except subprocess.TimeoutExpired:
        node.kill()
        node.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=70, help="frames per robot (the small world has 70)")
    ap.add_argument("--robots", type=int, default=12, help="run the first N of the world's 12 streams")
    ap.add_argument("--snapshot-every", type=int, default=5)
    ap.add_argument("--max-seconds", type=float, default=900)
    ap.add_argument("--out", type=Path, default=Path("runs/fleet-demo"))
    ap.add_argument("--unsigned", action="store_true", help="no message authentication (trusted network only)")
    ap.add_argument("--budget", type=float, default=20_000, help="bytes/s per robot (125 = a 1 kbit/s acoustic modem)")
    ap.add_argument("--burst", type=int, default=64_000, help="token-bucket depth in bytes")
    ap.add_argument("--policy", choices=("drop", "delay", "latest"), default="drop",
                    help="what a robot does with a snapshot the budget cannot send now (latest: send the newest later)")
    ap.add_argument("--downlink-budget", type=float, default=None,
                    help="bytes/s of the node's team-topics broadcast (default unlimited; 125 = 1 kbit/s)")
    ap.add_argument("--downlink-burst", type=int, default=64_000, help="the downlink's token-bucket depth in bytes")
    a = ap.parse_args(argv)
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    print("preparing dataset, vocabulary and ground truth (cached after the first run)...", flush=True)
    dataset = ensure_dataset(Path("datasets") / f"fleet-demo-env1-small-f{a.frames}", a.frames, 12)
    streams = [f"r{i:02d}" for i in range(a.robots)]
    vocab = ensure_vocabulary(dataset, out / f"vocab-{dataset.name}.npz")
    gt = ensure_ground_truth(dataset, [f"r{i:02d}" for i in range(12)], out / "ground_truth.npz")
    if not a.unsigned:   # step 1: demo keys, one per robot and the node's, beside the config (kept between runs)
        write_keys(out / "keys", [f"r{i:02d}" for i in range(12)])
    cfg = demo_config(free_port(), None if a.unsigned else "keys", **mission_params(vocab))
    cfg = replace(cfg, budget_bytes_per_s=a.budget, burst_bytes=a.burst, budget_policy=a.policy,
                  downlink_bytes_per_s=a.downlink_budget, downlink_burst_bytes=a.downlink_burst,
                  max_delay_s=max(cfg.max_delay_s, 4 * a.burst / a.budget) if a.policy == "latest" else cfg.max_delay_s,
                  compression=replace(cfg.compression, keyframe_every=1) if a.policy == "latest" else cfg.compression)
    cfg_path = cfg.save(out / "fleet.json")
    node_out = out / "node"
    if node_out.exists():  # a fresh mission each demo run (the cache would otherwise resume the last one)
        import shutil
        shutil.rmtree(node_out)
    ready = out / "node.ready"
    ready.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    procs: dict[str, subprocess.Popen] = {}
    logs = []  # log files handed to the children; closed here once they are gone
    seen = 0

    def start(name: str, args: list[str]) -> None:
        logs.append(open(out / f"{name}.log", "w"))
        procs[name] = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=logs[-1],
                                       stderr=subprocess.STDOUT)

    deadline = t0 + a.max_seconds
    try:
        start("node", ["eval/node/serve.py", "--fleet", str(cfg_path), "--out", str(node_out), "--gt", str(gt),
                       "--ready-file", str(ready)])
        while not ready.exists() and time.monotonic() < deadline and procs["node"].poll() is None:
            time.sleep(0.2)
        if not ready.exists():
            rc = procs["node"].poll()
            why = f"exited with code {rc}" if rc is not None else f"not ready within {a.max_seconds:.0f} s"
            print(f"fusion node {why}; not starting robots (see {out}/node.log)", file=sys.stderr, flush=True)
            return 1
        print(f"fusion node up; starting {a.robots} robots (logs in {out}/rXX.log)", flush=True)
        for s in streams:
            start(s, ["train/online.py", "--dataset", str(dataset), "--stream", s, "--out", str(out / s),
                      "--vocab", str(vocab), "--fleet", str(cfg_path), "--snapshot-every", str(a.snapshot_every),
                      "--no-resume"])
        while time.monotonic() < deadline and any(procs[s].poll() is None for s in streams):
            seen = _print_timeline(node_out / "timeline.jsonl", seen, t0)
            time.sleep(1.0)
        failed = [s for s in streams if procs[s].poll() not in (0, None)]
        if failed:
            print(f"robots that failed: {failed} (see their logs)", flush=True)
        time.sleep(min(6.0, max(0.0, deadline - time.monotonic())))  # let the last messages land and fuse
    except KeyboardInterrupt:
        print("interrupted: stopping robots and node", flush=True)
    finally:
        _stop_all(procs)
        for f in logs:
            f.close()
    _print_timeline(node_out / "timeline.jsonl", seen, t0)
    rep = json.loads((node_out / "report.json").read_text()) if (node_out / "report.json").exists() else {}
    per = rep.get("bytes_per_robot", {})
    if per:
        mean = sum(v["bytes_per_exchange"] for v in per.values()) / len(per)
        print(f"bytes per robot per exchange: mean {mean:.0f} over {len(per)} robots; counters {rep.get('counters')}")
    team = rep.get("team_topics", {})
    if team.get("rounds_sent"):
        budget = (f"; under the downlink budget {team['delivered']} delivered, {team['dropped']} replaced or dropped"
                  if "delivered" in team else "")
        print(f"team topics sent back: {team['rounds_sent']} rounds, {team['bytes_per_round']:.0f} bytes each "
              f"(downlink, per robot){budget}; robots labelling with team topics at the end: "
              f"{team['robots_on_team_labels']} ({team.get('robots_on_known_rounds', 0)} on a round the node still holds)")
    print(f"fused map: {node_out / 'fused.png'}; report: {node_out / 'report.json'}; "
          f"took {time.monotonic() - t0:.0f} s")
    return 0 if rep.get("last_fusion") else 1


if __name__ == "__main__":
    sys.exit(main())
