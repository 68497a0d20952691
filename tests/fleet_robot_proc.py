"""A tiny robot process for the fleet fault tests (not a test itself):

    python tests/fleet_robot_proc.py FLEET.json OUT_DIR VOCAB.npz FRAMES [SECONDS_PER_FRAME]

Runs train.online.run_robot on synthetic frames, publishing every snapshot through train.fleet.fleet_hook;
re-running on the same OUT_DIR resumes from its checkpoint (the model engineer's resume path).
"""
import sys
import time
from dataclasses import replace

from models.vocabulary import Vocabulary
from train.config import RobotConfig
from train.fleet.publisher import fleet_hook
from train.online import run_robot
from synthetic_frames import synthetic_frames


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
