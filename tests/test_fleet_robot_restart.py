"""Fault: a robot process killed mid-stream and restarted resumes from its checkpoint; no mapped cell is lost.

Real processes and real Zenoh on loopback: the fusion node runs in this process, the robot in a subprocess
(tests/fleet_robot_proc.py → train.online.run_robot with a fleet hook)."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from eval.node.node import run_node
from fleet_helpers import UNSIGNED, free_port, simple_fuse
from models.backbone import BackboneConfig
from models.vocabulary import VocabConfig, Vocabulary
from train.fleet.config import FleetConfig
from train.snapshot import Snapshot
from train.fleet.transport import TransportConfig

pytestmark = pytest.mark.slow   # a real robot process killed mid-stream: `pytest -m 'not slow'` skips it

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 24


def tiny_vocabulary(path: Path) -> Path:
    """A random codebook over the backbone's channels: valid words, no k-means fit (keeps the test fast)."""
    rng = np.random.default_rng(0)
    C = BackboneConfig().channels
    voc = Vocabulary(np.zeros(C, np.float32), np.eye(8, C, dtype=np.float32), rng.normal(size=(8, 8)).astype(np.float32),
                     VocabConfig(num_visual_words=8, pca_dim=8))
    return voc.save(path)


def wait_for(cond, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.1)
    return False


def held(cache: Path) -> Snapshot | None:
    try:
        return Snapshot.load(cache / "r00.npz")
    except ValueError:
        return None


def test_robot_killed_and_restarted_loses_no_cell(tmp_path):
    cfg = FleetConfig(mission="t", transport=TransportConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]),
                      fuse_every_s=0.5, takeover_after_s=0.5, auth=UNSIGNED)
    cfg_path = cfg.save(tmp_path / "fleet.json")
    vocab = tiny_vocabulary(tmp_path / "vocab.npz")
    out, robot_out = tmp_path / "node", tmp_path / "r00"
    stop = threading.Event()
    node_thread = threading.Thread(target=run_node, kwargs=dict(cfg=cfg, out=out, duration_s=600, fuse_fn=simple_fuse,
                                                                stop=stop, ready_file=tmp_path / "ready"))
    node_thread.start()
    args = [sys.executable, str(ROOT / "tests" / "fleet_robot_proc.py"), str(cfg_path), str(robot_out), str(vocab),
            str(FRAMES)]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    procs = []
    try:
        assert wait_for(lambda: (tmp_path / "ready").exists(), 20)
        procs.append(subprocess.Popen(args + ["0.25"], cwd=ROOT, env=env, stdout=subprocess.PIPE,   # slow: killed
                                      stderr=subprocess.STDOUT))                                   # mid-stream
        # kill it once the node holds a snapshot from mid-stream and a checkpoint exists
        def mid_stream():
            s = held(out / "cache")
            return s is not None and s.frame_index >= 7 and (robot_out / "checkpoints" / "last.ckpt").exists()
        assert wait_for(mid_stream, 240), "robot never got mid-stream"
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(timeout=10)
        before = held(out / "cache")
        first_instance = json.loads((out / "cache" / "state.json").read_text())["robots"]["r00"]["instance"]
        assert before.frame_index < FRAMES - 1, "robot finished before it could be killed"
        procs.append(subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        log, _ = procs[1].communicate(timeout=240)
        assert procs[1].returncode == 0, log.decode()[-2000:]
        final = Snapshot.load(robot_out / "final_snapshot.npz")
        assert final.extra["frames_seen"] == FRAMES  # resumed: frames were neither skipped nor counted twice
        assert wait_for(lambda: held(out / "cache").frame_index == final.frame_index, 20)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        stop.set()
        node_thread.join(timeout=20)
    after = held(out / "cache")
    assert set(before.local_map.cell_ids) <= set(after.local_map.cell_ids)  # no mapped cell lost
    assert len(after.local_map.cell_ids) > len(before.local_map.cell_ids)
    # the restarted process (a new instance id) took over robot r00 once the killed one fell silent
    assert json.loads((out / "cache" / "state.json").read_text())["robots"]["r00"]["instance"] != first_instance
