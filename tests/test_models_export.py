import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from models.backbone import load_backbone
from models.export import SCHEMA, export_onboard, frame_topics_eager, load_onboard
from models.topic_model import TopicModel, TopicModelConfig
from models.vocabulary import VocabConfig, build_vocabulary
from train.config import RobotConfig
from synthetic_frames import synthetic_frames

# Runs with -I (isolated: no PYTHONPATH, no cwd on sys.path) and checks no project package got imported.
LOADER = """
import sys, json, numpy as np, torch
m = torch.jit.load(sys.argv[1])
z = np.load(sys.argv[2])
ids, theta = m(torch.from_numpy(z["rgb"]), torch.from_numpy(z["depth"]), torch.from_numpy(z["pose"]),
               torch.from_numpy(z["camera"]))
np.savez(sys.argv[3], ids=ids.numpy(), theta=theta.numpy())
print(json.dumps(sorted(k for k in ("data", "models", "train", "eval", "clear") if k in sys.modules)))
"""


def test_torchscript_export_equals_eager_in_a_fresh_process(tmp_path):
    bb = load_backbone()
    voc = build_vocabulary(synthetic_frames(6, x0=-40), bb, VocabConfig(num_visual_words=16, max_samples=2000))
    torch.manual_seed(0)
    model = TopicModel(voc.size, TopicModelConfig(num_topics=5, hidden=16))
    model.train()
    for _ in range(3):    # give BatchNorm non-trivial running statistics
        model.loss(torch.poisson(torch.rand(16, voc.size) * 2), torch.poisson(torch.rand(16, voc.size) * 6))
    cfg = RobotConfig()
    path = export_onboard(model, voc, cfg, tmp_path / "onboard.pt")
    assert model.training   # exporting must not flip the caller's model into eval mode
    fr = list(synthetic_frames(3))[2]
    cam = fr.camera
    np.savez(tmp_path / "in.npz", rgb=fr.rgb, depth=fr.depth, pose=fr.pose,
             camera=np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float64))
    r = subprocess.run([sys.executable, "-I", "-c", LOADER, str(path), str(tmp_path / "in.npz"),
                        str(tmp_path / "out.npz")], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []
    out = np.load(tmp_path / "out.npz")
    ids, theta = frame_topics_eager(model, voc, cfg.cells, fr, bb)
    order = np.argsort(ids)
    assert np.array_equal(out["ids"], ids[order])
    assert np.allclose(out["theta"], theta[order], atol=1e-5)
    assert np.allclose(out["theta"].sum(axis=1), 1.0, atol=1e-5)
    _, meta = load_onboard(path, expect_vocab_hash=voc.hash)   # what a user of the file must match travels in it
    assert meta["schema"] == SCHEMA and meta["num_topics"] == 5 and meta["vocab_size"] == voc.size
    assert meta["cell_size"] == cfg.cells.cell_size and meta["backbone"]["cut"] == voc.cfg.backbone_cut
    assert np.allclose(meta["backbone"]["mean"], [0.485, 0.456, 0.406])
    with pytest.raises(ValueError, match="vocabulary"):
        load_onboard(path, expect_vocab_hash="0" * 16)
