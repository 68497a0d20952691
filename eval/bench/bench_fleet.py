"""Fleet scale: one fusion node against many robots.

python eval/bench/bench_fleet.py --run runs/env1-paper-seed0-<hash> [--robots 12 50 100 200] [--publishers 100]
python eval/bench/bench_fleet.py --synthetic 1000 [--set sparse_graph_from=100000]   # the large fusion alone
python eval/bench/bench_fleet.py --synthetic 1000 --clear-reference REF/CLEAR_Python    # and CLEAR against the port

1. Fusion latency against robots: the run's final snapshots, copied with shifted cells and new ids up to N robots,
   sent through the wire format (the fleet demo's compression, signed) into the node's receive path, then one
   fusion with the node's own function (CLEAR + team topics); each N in a fresh process, so its peak RSS is its own.
2. 1,000 robots × 20 topics (synthetic: 8 terrains, each robot's topics noisy copies) through the same path, with
   the fusion's settings (`--set`, FusionConfig fields; e.g. sparse_graph_from=100000 for the dense graph).
3. Loopback load test: `--publishers` robot publishers (light processes replaying the snapshots, no CNN, 10 robots
   each, one Zenoh session per robot) into a node process; accepted/rejected counters, its peak RSS, and whether
   every robot's last snapshot arrived.
4. With `--clear-reference`: CLEAR against the reference's Python port on the large-universe problems (n ≈ 2,000,
   ~200 objects), both warmed up, side by side (eval/bench/bench_clear.py's table; REF as its docstring says).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

import numpy as np

from data.config_dicts import add_set_argument, overridden
from eval.matching import FusionConfig
from eval.node.node import FusionNode, run_node
from eval.node.localfleet import demo_config, free_port
from models.cells import pack_cells, unpack_cells
from train.fleet.auth import AuthConfig, Keyring, sign
from train.fleet.config import FleetConfig
from train.fleet.keyfiles import write_keys
from train.fleet.messages import Encoder
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.fleet.transport import TransportConfig, open_session, snapshot_key


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _robot_copies(run: Path, n: int) -> list[Snapshot]:
    """n robots: the run's final snapshots in turn, copy c shifted by c map widths along x (distinct cells)."""
    base = [Snapshot.load(p / "final_snapshot.npz") for p in sorted(run.glob("r[0-9]*"))]
    if not base:
        raise ValueError(f"{run}: no robot folders with a final snapshot")
    keys = np.concatenate([unpack_cells(s.local_map.cell_ids) for s in base])
    width = int(keys[:, 0].max() - keys[:, 0].min() + 1)
    out = []
    for i in range(n):
        s, c = base[i % len(base)], i // len(base)
        k = unpack_cells(s.local_map.cell_ids)
        k[:, 0] += c * width
        m = s.local_map
        lm = LocalMap(pack_cells(k), m.coords + np.float32(c * width * s.cell_size) * np.array([1, 0, 0], np.float32),
                      m.word_totals, m.theta)
        out.append(replace(s, robot=f"b{i:04d}", local_map=lm))
    return out


def _snapshot_params(s: Snapshot) -> dict:
    """The mission parameters a signed node's config states, here those of the robots' snapshots."""
    return {"vocab_hash": s.vocab_hash, "vocab_size": int(s.descriptor.topic_word.shape[1]), "cell_size": s.cell_size}


def _synthetic_robots(n: int, k: int = 20, v: int = 277, cells: int = 200, terrains: int = 8, seed: int = 0):
    """n robots with k topics each over v words: noisy copies of `terrains` shared word distributions."""
    rng = np.random.default_rng(seed)
    protos = rng.dirichlet(np.full(v, 0.05), terrains)
    out = []
    for i in range(n):
        which = rng.integers(0, terrains, k)
        tw = (protos[which] * 2000 + rng.gamma(0.5, 0.5, (k, v))).astype(np.float32)
        keys = np.stack([np.arange(cells) + i * cells, np.zeros(cells, int), np.zeros(cells, int)], 1)
        theta = rng.dirichlet(np.full(k, 0.1), cells).astype(np.float32)
        lm = LocalMap(pack_cells(keys), np.zeros((cells, 3), np.float32), rng.uniform(5, 50, cells).astype(np.float32),
                      theta)
        out.append(Snapshot(f"s{i:04d}", 100, 100.0, "vocab", 0.8, TopicDescriptor(tw, tw.sum(1)), lm))
    return out


def _fusion_latency(snaps: list[Snapshot], tmp: Path, fusion: FusionConfig = FusionConfig()) -> dict:
    """Every snapshot signed and received by a node, then one fusion with the node's own function."""
    import matplotlib.pyplot  # noqa: F401 — a running node imported it at its first fusion; not this one's cost
    cfg = replace(demo_config(0, str(tmp / "keys"), **_snapshot_params(snaps[0])), fuse_every_s=0.0,
                  fusion=asdict(fusion))
    write_keys(tmp / "keys", [s.robot for s in snaps])
    keys = Keyring(cfg.auth)
    msgs = [sign(Encoder(cfg.mission, cfg.compression).encode(s), keys.require_robot(s.robot)) for s in snaps]
    node = FusionNode(cfg, tmp / "node")
    t0 = time.perf_counter()
    verdicts = [node.receive(snapshot_key(cfg.mission, s.robot), m) for s, m in zip(snaps, msgs)]
    t_recv = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = node.fuse()
    return {"robots": len(snaps), "topics": int(sum(s.descriptor.num_topics for s in snaps)),
            "cells": res["cells"] if res else 0, "accepted": sum(v.accepted for v in verdicts),
            "bytes_per_message": float(np.mean([len(m) for m in msgs])),
            "receive_ms_per_message": 1000 * t_recv / len(snaps), "fusion_s": time.perf_counter() - t0,
            "labels": res["labels"] if res else 0, "peak_rss_mb": peak_rss_mb()}


def _publisher(cfg_path: str, robots: list[str], run: str, n_total: int, messages: int, gap_s: float) -> None:
    """One light process: `robots` publishers, each sending `messages` snapshots (its copy, frame index rising)."""
    cfg = FleetConfig.load(cfg_path)
    snaps = {s.robot: s for s in _robot_copies(Path(run), n_total) if s.robot in robots}
    keys = Keyring(cfg.auth)
    sessions = {r: open_session(cfg.transport, "robot") for r in robots}
    pubs = {r: sessions[r].declare_publisher(snapshot_key(cfg.mission, r)) for r in robots}
    enc = {r: Encoder(cfg.mission, cfg.compression) for r in robots}
    time.sleep(1.0)   # let every session connect before the first put
    for i in range(messages):
        for r in robots:
            pubs[r].put(sign(enc[r].encode(replace(snaps[r], frame_index=100 + i)), keys.require_robot(r)))
        time.sleep(gap_s)
    time.sleep(1.0)
    for s in sessions.values():
        s.close()


def load_test(run: Path, n: int, messages: int, tmp: Path, per_process: int = 10) -> dict:
    port = free_port()
    cfg = FleetConfig(mission="load", transport=TransportConfig(listen=[f"tcp/127.0.0.1:{port}"]), fuse_every_s=5.0,
                      team_topics=False, auth=AuthConfig(str(tmp / "keys")), compression=demo_config(0).compression,
                      **_snapshot_params(_robot_copies(run, 1)[0]))
    robots = [f"b{i:04d}" for i in range(n)]
    write_keys(tmp / "keys", robots)
    cfg_path = cfg.save(tmp / "fleet.json")
    ready = tmp / "node.ready"
    node = subprocess.Popen([sys.executable, "-c", "from eval.bench.bench_fleet import _node_main; _node_main(%r, %r, %r)"
                             % (str(cfg_path), str(tmp / "node"), str(ready))], cwd=ROOT)
    t_end = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < t_end:
        time.sleep(0.2)
    ctx = multiprocessing.get_context("spawn")
    t0 = time.perf_counter()
    procs = [ctx.Process(target=_publisher, args=(str(cfg_path), robots[i:i + per_process], str(run), n, messages, 1.0))
             for i in range(0, n, per_process)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    (tmp / "node.stop").write_text("stop")
    node.wait(timeout=300)
    rep = json.loads((tmp / "node" / "load_report.json").read_text())
    latest = rep.pop("latest_frames")
    return dict(rep, robots=n, messages_sent=n * messages, seconds=time.perf_counter() - t0,
                every_last_snapshot_arrived=all(latest.get(r) == 100 + messages - 1 for r in robots))


def _node_main(cfg_path: str, out: str, ready: str) -> None:
    import threading
    stop = threading.Event()

    def watch():
        while not Path(ready).with_name("node.stop").exists():
            time.sleep(0.2)
        time.sleep(3.0)   # the last messages land
        stop.set()
    threading.Thread(target=watch, daemon=True).start()
    node = run_node(FleetConfig.load(cfg_path), out, ready_file=ready, stop=stop)
    rep = {"counters": dict(node.counters), "fusions": node.fusions, "node_peak_rss_mb": peak_rss_mb(),
           "latest_frames": {r: int(s.frame_index) for r, s in node.latest.items()}}
    (Path(out) / "load_report.json").write_text(json.dumps(rep))


def _clear_against_reference(ref: str) -> str:
    """CLEAR against the reference's port on the large-universe problems: bench_clear.py's own table, run as a
    script (its problems, warm-ups and subprocess timing), printed here beside the fusion rows."""
    cmd = [sys.executable, str(ROOT / "eval" / "bench" / "bench_clear.py"), "--reference", str(Path(ref).resolve()),
           "--problems", "large", "--threads", "1", "--skip-timing", "--skip-quality"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"bench_clear.py failed:\n{r.stderr[-2000:]}")
    print("\nCLEAR against the reference's port (large universes, one thread):\n" + r.stdout, flush=True)
    return r.stdout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="a run folder (robots' final snapshots); without it, the synthetic row only")
    ap.add_argument("--robots", nargs="+", type=int, default=[12, 50, 100, 200])
    ap.add_argument("--synthetic", type=int, default=1000, help="robots × 20 topics for the large fusion (0: skip)")
    ap.add_argument("--publishers", type=int, default=100, help="robots in the loopback load test (0: skip)")
    ap.add_argument("--messages", type=int, default=3, help="snapshots each publisher sends")
    ap.add_argument("--one", nargs=2, metavar=("KIND", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--clear-reference", metavar="REF", help="also time CLEAR against the reference's port in REF "
                    "on the large-universe problems (bench_clear.py's table, one thread)")
    ap.add_argument("--out", type=Path, default=Path("reports/fleet-scale.json"))
    add_set_argument(ap, "fusion (FusionConfig)", "sparse_graph_k=64")
    a = ap.parse_args(argv)
    fusion = overridden(ap, FusionConfig(), a.set)
    if a.run is None and a.one is None:
        a.robots, a.publishers = [], 0
    if a.one:   # one measurement in this (fresh) process, printed as JSON
        with tempfile.TemporaryDirectory() as d:
            n = int(a.one[1])
            snaps = _robot_copies(a.run, n) if a.one[0] == "copies" else _synthetic_robots(n)
            print(json.dumps(_fusion_latency(snaps, Path(d), fusion)))
        return 0
    rows = []
    print(f"fusion settings: {a.set or 'defaults'}\n\n| kind | robots | topics | cells | receive, ms per message "
          f"| fusion, s | labels | peak RSS, MB |\n|---|---|---|---|---|---|---|---|", flush=True)
    for kind, n in [("copies", n) for n in a.robots] + ([("synthetic", a.synthetic)] if a.synthetic else []):
        r = subprocess.run([sys.executable, __file__, "--one", kind, str(n)] + (["--run", str(a.run)] if a.run else [])
                           + [x for kv in a.set for x in ("--set", kv)], capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            print(r.stderr[-3000:], file=sys.stderr)
            return 1
        row = dict(json.loads(r.stdout.strip().splitlines()[-1]), kind=kind)
        rows.append(row)
        print(f"| {kind} | {row['robots']:,} | {row['topics']:,} | {row['cells']:,} | "
              f"{row['receive_ms_per_message']:.1f} | {row['fusion_s']:.2f} | {row['labels']} | "
              f"{row['peak_rss_mb']:,.0f} |", flush=True)
    load = None
    if a.publishers:
        with tempfile.TemporaryDirectory() as d:
            load = load_test(a.run, a.publishers, a.messages, Path(d))
        print(f"load test: {load['robots']} robot publishers × {a.messages} snapshots in {load['seconds']:.0f} s: "
              f"counters {load['counters']}, {load['fusions']} fusions, node peak RSS {load['node_peak_rss_mb']:.0f} MB, "
              f"every robot's last snapshot arrived: {load['every_last_snapshot_arrived']}", flush=True)
    clear_table = _clear_against_reference(a.clear_reference) if a.clear_reference else None
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"fusion": rows, "load_test": load, "clear_vs_reference": clear_table}, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
