"""A tiny robot process for the fleet fault tests (not a test itself):

    python tests/fleet_robot_proc.py FLEET.json OUT_DIR VOCAB.npz FRAMES [SECONDS_PER_FRAME]

Runs train.online.run_robot on synthetic frames, publishing every snapshot through train.fleet.fleet_hook;
re-running on the same OUT_DIR resumes from its checkpoint (the model engineer's resume path).
"""
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.vocabulary import Vocabulary  # noqa: E402
from train.config import RobotConfig  # noqa: E402
from train.fleet import fleet_hook  # noqa: E402
from train.online import run_robot  # noqa: E402
from synthetic_frames import synthetic_frames  # noqa: E402


def main():
    fleet_cfg, out, vocab, frames = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    pause = float(sys.argv[5]) if len(sys.argv) > 5 else 0.0   # a slow robot, so a test can kill it mid-stream

    def paced():
        for f in synthetic_frames(frames, stream="r00"):
            time.sleep(pause)
            yield f
    cfg = RobotConfig(robot="r00")
    cfg = replace(cfg, words=replace(cfg.words, cache_dir=""),
                  train=replace(cfg.train, snapshot_every=2, checkpoint_every=2, steps_per_frame=1, progress=False,
                                min_cells=4, batch_cells=16))
    pub = fleet_hook(fleet_cfg, "r00", state_dir=out)
    try:
        snap = run_robot(paced, cfg, out, vocab=Vocabulary.load(vocab),
                         hooks=[pub.on_snapshot])
    finally:
        pub.close()
    print(f"done frame={snap.frame_index} cells={len(snap.local_map.cell_ids)}", flush=True)


if __name__ == "__main__":
    main()
