import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

import models.onboard
from models.backbone import load_backbone
from models.export import SCHEMA, export_onboard, frame_topics_eager, load_onboard, program_path
from models.topic_model import TopicModel, TopicModelConfig
from models.vocabulary import VocabConfig, build_vocabulary
from train.config import RobotConfig
from synthetic_frames import synthetic_frames

# Runs with -I (isolated: no PYTHONPATH, no cwd on sys.path): loads models/onboard.py by its path, as a robot with a
# copy of that file would, runs both exports on every input and checks no project package got imported.
LOADER = """
import importlib.util, sys, json, numpy as np, torch
spec = importlib.util.spec_from_file_location("onboard_loader", sys.argv[1])
loader = importlib.util.module_from_spec(spec)
spec.loader.exec_module(loader)
z = np.load(sys.argv[4])
metas, out = [], {}
for tag, path in (("ts", sys.argv[2]), ("pt2", sys.argv[3])):
    m, meta = loader.load_onboard(path)
    metas.append(meta)
    for k in ("", "_crop", "_empty"):
        ids, theta = m(*(torch.from_numpy(z[n + k]) for n in ("rgb", "depth", "pose", "camera")))
        out[f"{tag}_ids{k}"], out[f"{tag}_theta{k}"] = ids.numpy(), theta.numpy()
np.savez(sys.argv[5], **out)
print(json.dumps({"meta": metas, "imported": sorted(k for k in ("data", "models", "train", "eval", "clear")
                                                     if k in sys.modules)}))
"""


def test_torchscript_and_export_program_equal_eager_in_a_fresh_process(tmp_path):
    bb = load_backbone()
    voc = build_vocabulary(synthetic_frames(6, x0=-40), bb, VocabConfig(num_visual_words=16, max_samples=2000))
    torch.manual_seed(0)
    model = TopicModel(voc.size, TopicModelConfig(num_topics=5, hidden=16))
    model.train()
    for _ in range(3):    # give BatchNorm non-trivial running statistics
        model.loss(torch.poisson(torch.rand(16, voc.size) * 2), torch.poisson(torch.rand(16, voc.size) * 6))
    cfg = RobotConfig()
    cfg = replace(cfg, words=replace(cfg.words, kind_weights=(1.0, 0.5, 0.25)))   # each kind its own weight
    path = export_onboard(model, voc, cfg, tmp_path / "onboard.pt")
    assert model.training   # exporting must not flip the caller's model into eval mode
    fr = list(synthetic_frames(3))[2]
    cam = fr.camera
    pose, camera = fr.pose, np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float64)
    crop = (slice(0, 61), slice(0, 75))   # sides that are no multiple of the stride: the program's H, W are symbolic
    np.savez(tmp_path / "in.npz", rgb=fr.rgb, depth=fr.depth, pose=pose, camera=camera,
             rgb_crop=fr.rgb[crop], depth_crop=fr.depth[crop], pose_crop=pose, camera_crop=camera,
             rgb_empty=fr.rgb, depth_empty=np.zeros_like(fr.depth), pose_empty=pose, camera_empty=camera)
    r = subprocess.run([sys.executable, "-I", "-c", LOADER, models.onboard.__file__, str(path),
                        str(program_path(path)), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["imported"] == []
    assert got["meta"][0] == got["meta"][1]   # the same shoal.json in both files
    out = np.load(tmp_path / "out.npz")
    ids, theta = frame_topics_eager(model, voc, cfg.cells, fr, bb, kind_weights=cfg.words.kind_weights)
    order = np.argsort(ids)
    for tag in ("ts", "pt2"):
        assert np.array_equal(out[f"{tag}_ids"], ids[order]), tag
        assert np.allclose(out[f"{tag}_theta"], theta[order], atol=1e-5), tag
        assert np.allclose(out[f"{tag}_theta"].sum(axis=1), 1.0, atol=1e-5), tag
    assert 0 < len(out["pt2_ids_crop"]) and np.array_equal(out["pt2_ids_crop"], out["ts_ids_crop"])
    assert np.allclose(out["pt2_theta_crop"], out["ts_theta_crop"], atol=1e-6)
    for tag in ("ts", "pt2"):   # no valid depth: no cell (the program's cell count is symbolic, 0 included)
        assert out[f"{tag}_ids_empty"].shape == (0,) and out[f"{tag}_theta_empty"].shape == (0, 5), tag
    _, meta = load_onboard(path, expect_vocab_hash=voc.hash)   # what a user of the file must match travels in it
    assert meta == got["meta"][0]
    assert meta["schema"] == SCHEMA and meta["num_topics"] == 5 and meta["vocab_size"] == voc.size
    assert meta["kind_weights"] == [1.0, 0.5, 0.25]
    assert meta["cell_size"] == cfg.cells.cell_size and meta["backbone"]["cut"] == voc.cfg.backbone_cut
    assert np.allclose(meta["backbone"]["mean"], [0.485, 0.456, 0.406])
    with pytest.raises(ValueError, match="vocabulary"):
        load_onboard(path, expect_vocab_hash="0" * 16)
