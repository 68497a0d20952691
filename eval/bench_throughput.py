"""Per-robot throughput on this CPU at 320×240: words + cells + online model updates (target ≥ 10 frames/s,
word cache off) and the TorchScript onboard inference path (target ≥ 30 frames/s). Prints numbers only.

    python eval/bench_throughput.py [--frames 60]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1001, help="world seed (a training world)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (2 helps only on a quiet machine)")
    a = ap.parse_args(argv)
    from data.simulate import simulate_streams
    from data.world import WorldConfig
    from models.words import WordsConfig
    from train.config import RobotConfig, TrainConfig
    from train.online import run_robot
    from train.vocab import training_vocabulary
    voc = training_vocabulary()
    stream = simulate_streams(WorldConfig(env=1, preset="small", seed=a.seed), n_robots=4, frames=a.frames)["r00"]
    frames = list(stream)                      # render first: rendering is the simulator's cost, not the robot's
    cfg = RobotConfig(words=WordsConfig(cache_dir="", threads=a.threads),
                      train=TrainConfig(progress=False, snapshot_every=10 ** 9, checkpoint_every=10 ** 9))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_robot(frames, cfg, Path(tmp) / "run", vocab=voc, export=Path(tmp) / "onboard.pt")
        online_s = time.perf_counter() - t0   # includes Trainer start-up, the final snapshot, checkpoint, export
        mod = torch.jit.load(str(Path(tmp) / "onboard.pt"))
    torch.set_num_threads(a.threads)
    cam = frames[0].camera
    camt = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    ins = [(torch.from_numpy(f.rgb), torch.from_numpy(f.depth), torch.from_numpy(f.pose), camt) for f in frames]
    with torch.inference_mode():
        for x in ins[:3]:
            mod(*x)
        t0 = time.perf_counter()
        for x in ins:
            mod(*x)
        ts_s = time.perf_counter() - t0
    print(f"frames {len(frames)} at {cam.width}x{cam.height}, torch threads: CNN {a.threads}, model {cfg.train.threads}")
    print(f"online (words + cells + {cfg.train.steps_per_frame} steps/frame, no word cache): "
          f"{len(frames) / online_s:.1f} frames/s  (target >= 10)")
    print(f"TorchScript onboard inference: {len(frames) / ts_s:.1f} frames/s  (target >= 30)")


if __name__ == "__main__":
    main()
