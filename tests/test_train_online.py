import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from models.backbone import load_backbone
from models.vocabulary import VocabConfig, build_vocabulary
from models.words import WordsConfig
from train.config import RobotConfig, TrainConfig
from train.module import OnlineTopicModule, load_robot_map
from train.online import run_robot, train_on_payloads
from train.snapshot import SCHEMA, Snapshot
from synthetic_frames import synthetic_frames

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def vocab(tmp_path_factory):
    v = build_vocabulary(synthetic_frames(8, x0=-40), load_backbone(),
                         VocabConfig(num_visual_words=16, max_samples=3000, max_frames=8))
    v.save(tmp_path_factory.mktemp("voc") / "vocab.npz")
    return v


def cfg_for(tmp_path, **train):
    t = replace(TrainConfig(snapshot_every=5, checkpoint_every=5, progress=False, batch_cells=32, min_cells=4), **train)
    return RobotConfig(robot="r07", words=WordsConfig(cache_dir=str(tmp_path / "words")), train=t)


def test_short_run_writes_valid_snapshots_and_calls_hooks(vocab, tmp_path):
    got = []

    def broken_publisher(snap):
        raise ConnectionError("no route")
    snap = run_robot(lambda: synthetic_frames(12), cfg_for(tmp_path), tmp_path / "run", vocab=vocab,
                     hooks=[got.append, broken_publisher])
    files = sorted((tmp_path / "run" / "snapshots").glob("*.npz"))
    assert [f.name for f in files] == ["000005.npz", "000010.npz"]
    for f in files + [tmp_path / "run" / "final_snapshot.npz"]:
        s = Snapshot.load(f)
        assert s.schema == SCHEMA and s.robot == "r07" and s.vocab_hash == vocab.hash
    assert len(got) == 3 and got[-1].frame_index == 11
    assert snap.descriptor.topic_word.shape == (RobotConfig().model.num_topics, vocab.size)
    assert np.allclose(snap.local_map.theta.sum(axis=1), 1.0, atol=1e-5)
    assert snap.extra["frames_seen"] == 12 and snap.extra["nan_steps"] == 0 and snap.extra["topics_used"] >= 1
    assert np.isclose(snap.descriptor.topic_word.sum(), snap.local_map.word_totals.sum(), rtol=1e-3)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["vocab_hash"] == vocab.hash
    # failing hooks are counted in the output, each file including the failure of its own hooks
    assert snap.extra["hook_errors"] == 3 and "reader_skipped" not in snap.extra   # a lambda keeps no skips
    assert Snapshot.load(tmp_path / "run" / "final_snapshot.npz").extra["hook_errors"] == 3
    assert Snapshot.load(files[0]).extra["hook_errors"] == 1


KILL_SCRIPT = """
import os, sys
sys.path.insert(0, "tests")   # cwd is the repo root
from dataclasses import replace
from models.vocabulary import Vocabulary
from models.words import WordsConfig
from train.config import RobotConfig, TrainConfig
from train.online import run_robot
from synthetic_frames import synthetic_frames
voc = Vocabulary.load(sys.argv[1])
t = TrainConfig(snapshot_every=5, checkpoint_every=5, progress=False, batch_cells=32, min_cells=4)
cfg = RobotConfig(robot="r07", words=WordsConfig(cache_dir=sys.argv[3]), train=t)
def frames():
    for f in synthetic_frames(16):
        if f.index == 12:
            os._exit(9)   # like a kill -9: no clean shutdown
        yield f
run_robot(frames, cfg, sys.argv[2], vocab=voc)
"""


def test_killed_robot_resumes_without_losing_cells(vocab, tmp_path):
    vpath = tmp_path / "v.npz"
    vocab.save(vpath)
    r = subprocess.run([sys.executable, "-c", KILL_SCRIPT, str(vpath), str(tmp_path / "run"), str(tmp_path / "w")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 9, r.stderr[-2000:]
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert ck["shoal"]["frames_seen"] == 10
    assert "map_ids" not in ck["shoal"] and ck["shoal"]["map_files"]   # the map lives in files beside it
    before = set(load_robot_map(tmp_path / "run" / "checkpoints" / "last.ckpt").ids.tolist())
    snap = run_robot(lambda: synthetic_frames(16), cfg_for(tmp_path), tmp_path / "run", vocab=vocab)
    assert snap.extra["frames_seen"] == 16
    assert before <= set(snap.local_map.cell_ids.tolist())
    ref = run_robot(lambda: synthetic_frames(16), cfg_for(tmp_path), tmp_path / "ref", vocab=vocab)
    assert np.array_equal(ref.local_map.cell_ids, snap.local_map.cell_ids)     # same cells, same order
    assert np.array_equal(ref.local_map.word_totals, snap.local_map.word_totals)
    a, b = (load_robot_map(p / "checkpoints" / "last.ckpt") for p in (tmp_path / "run", tmp_path / "ref"))
    assert np.array_equal(a.csr().toarray(), b.csr().toarray())
    # resuming with another vocabulary is refused
    other = build_vocabulary(synthetic_frames(8, x0=-40), load_backbone(),
                             VocabConfig(num_visual_words=16, max_samples=3000, max_frames=8, seed=5))
    with pytest.raises(ValueError, match="vocabulary"):
        run_robot(lambda: synthetic_frames(20), cfg_for(tmp_path), tmp_path / "run", vocab=other)


def test_empty_stream_and_depthless_stream_are_errors(vocab, tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        run_robot(lambda: iter(()), cfg_for(tmp_path), tmp_path / "e", vocab=vocab)

    def no_depth():
        for f in synthetic_frames(3):
            f.depth[:] = 0
            yield f
    with pytest.raises(ValueError, match="valid depth"):
        run_robot(no_depth, cfg_for(tmp_path), tmp_path / "d", vocab=vocab)
    with pytest.raises(ValueError, match="no vocabulary"):
        run_robot(lambda: synthetic_frames(3), cfg_for(tmp_path), tmp_path / "n")


def test_depthless_frames_and_non_finite_steps_are_counted(vocab, tmp_path):
    from models.cell_counts import CellConfig
    from models.words import WordExtractor
    from train.stream import RobotStream
    frames = list(synthetic_frames(10))
    frames[3].depth[:] = 0
    payloads = list(RobotStream(frames, WordExtractor(vocab, WordsConfig(cache_dir="")), CellConfig()))
    cc = payloads[7].counts
    cc.counts = cc.counts.astype(np.float32)
    cc.counts.data[:] = np.inf    # poisoned counts: the loss is non-finite, the step must be rolled back
    cfg = cfg_for(tmp_path)
    m = train_on_payloads(payloads, cfg, vocab.size, vocab.hash)
    assert m.stats["no_depth_frames"] == 1
    assert m.stats["nan_steps"] >= 1
    assert all(torch.isfinite(p).all() for p in m.model.parameters())


def test_reader_skips_and_hook_errors_reach_the_json_summary(vocab, tmp_path, monkeypatch, capsys):
    from data.dataset import write_dataset
    from train.online import main
    info = write_dataset(tmp_path / "ds", {"r00": synthetic_frames(8, stream="r00")})
    (info.root / "r00" / "rgb" / "000003.png").write_bytes(b"broken")
    vocab.save(tmp_path / "v.npz")
    monkeypatch.chdir(tmp_path)   # the default words cache is relative: keep it out of the repo
    rc = main(["--dataset", str(info.root), "--stream", "r00", "--out", str(tmp_path / "run"),
               "--vocab", str(tmp_path / "v.npz")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["reader_skipped"] == {"bad rgb": 1} and out["hook_errors"] == 0 and out["frames_seen"] == 7
    final = Snapshot.load(tmp_path / "run" / "final_snapshot.npz")
    assert final.extra["reader_skipped"] == {"bad rgb": 1} and final.extra["hook_errors"] == 0


def fresh_payloads(vocab, n=10):
    from models.cell_counts import CellConfig
    from models.words import WordExtractor
    from train.stream import RobotStream
    return list(RobotStream(list(synthetic_frames(n)), WordExtractor(vocab, WordsConfig(cache_dir="")), CellConfig()))


def test_mapping_only_run_with_zero_steps_per_frame(vocab, tmp_path):
    m = train_on_payloads(fresh_payloads(vocab, 6), cfg_for(tmp_path, steps_per_frame=0), vocab.size, vocab.hash)
    assert m.frames_seen == 6 and len(m.cell_map) > 0 and m.stats["steps"] == 0 and m.stats["nan_steps"] == 0


def test_non_finite_step_keeps_the_state_of_the_last_good_step(vocab, tmp_path, monkeypatch):
    import train.online as online
    after_good = []

    class Recording(OnlineTopicModule):
        def optimisation_step(self, rows):
            loss = super().optimisation_step(rows)
            if loss is not None:
                after_good[:] = [t.detach().clone() for t in self.model.state_dict().values()]
            return loss
    monkeypatch.setattr(online, "OnlineTopicModule", Recording)
    payloads = fresh_payloads(vocab)
    cc = payloads[-1].counts   # the last frame is poisoned: every one of its steps sees non-finite counts
    cc.counts = cc.counts.astype(np.float32)
    cc.counts.data[:] = np.inf
    m = train_on_payloads(payloads, cfg_for(tmp_path), vocab.size, vocab.hash)
    assert m.stats["steps"] > 0 and m.stats["nan_steps"] == cfg_for(tmp_path).train.steps_per_frame
    final = list(m.model.state_dict().values())
    assert len(final) == len(after_good) and all(torch.equal(a, b) for a, b in zip(final, after_good))


def test_export_from_a_trained_run_maps_a_seen_frame(vocab, tmp_path):
    """run_robot(export=...) scripts the trained model: one frame in, that frame's cells (all in the map) and a
    distribution over K topics per cell out."""
    frames = list(synthetic_frames(8))
    snap = run_robot(frames, cfg_for(tmp_path), tmp_path / "run", vocab=vocab, export=tmp_path / "onboard.pt")
    onboard = torch.jit.load(str(tmp_path / "onboard.pt"))
    assert (tmp_path / "onboard.pt2").is_file()   # the torch.export program, written beside it
    f = frames[-1]
    cam = torch.tensor([f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy], dtype=torch.float64)
    ids, theta = onboard(torch.from_numpy(f.rgb), torch.from_numpy(f.depth.astype(np.float32)),
                         torch.from_numpy(f.pose.astype(np.float64)), cam)
    assert len(ids) > 0 and theta.shape == (len(ids), snap.descriptor.num_topics)
    assert torch.allclose(theta.sum(dim=1), torch.ones(len(ids), dtype=theta.dtype), atol=1e-5)
    assert np.isin(ids.numpy(), snap.local_map.cell_ids).all()


def test_team_topics_sent_back_label_every_cell_of_the_next_snapshot(vocab, tmp_path):
    from train.teamtopics import TeamTopics
    rng = np.random.default_rng(0)
    bins = vocab.cfg.colour_bins
    shift = [np.eye(b)[np.minimum(np.arange(b) + 1, b - 1)] for b in bins]   # the node's colour translation of r07
    team = TeamTopics(41, vocab.hash, rng.dirichlet(np.ones(vocab.size), size=3).astype(np.float32), bins,
                      {"r07": tuple(shift), "r01": tuple(np.eye(b) for b in bins)})
    stale = TeamTopics(1, "another-vocabulary", team.topic_word)
    other_bins = TeamTopics(2, vocab.hash, team.topic_word, (5, 3), {"r07": (np.eye(5), np.eye(3))})
    got = []
    sources = iter([None, stale, other_bins] + [team] * 10)   # none yet, another vocabulary's, then the team's
    snap = run_robot(lambda: synthetic_frames(12), cfg_for(tmp_path, snapshot_every=4), tmp_path / "run",
                     vocab=vocab, hooks=[got.append], team_source=lambda: next(sources))
    assert len(got) == 4 and all(g.local_map.team_labels is None for g in got[:3])
    lm = snap.local_map
    assert lm.team_round == 41 and lm.team_labels.shape == lm.cell_ids.shape
    assert set(np.unique(lm.team_labels)) <= {0, 1, 2}
    back = Snapshot.load(tmp_path / "run" / "final_snapshot.npz")   # the file format keeps them
    assert back.local_map.team_round == 41 and np.array_equal(back.local_map.team_labels, lm.team_labels)
    # the experiment's flow-back row re-infers the same documents as the robot does
    # and smooths them over the same grid (the neighbours from the snapshot's cell ids alone)
    from eval.runcache import RunConfig, team_documents
    from train.teamtopics import team_cell_labels
    rc = RunConfig(robot=cfg_for(tmp_path))
    docs = team_documents(tmp_path / "run", back, rc)
    beta = rc.robot.model.team_label_smoothing
    assert beta > 0
    assert np.array_equal(team_cell_labels(team.documents_for("r07", docs), team, back.local_map.cell_ids, beta),
                          lm.team_labels)


def test_periodic_snapshots_bound_their_work_and_the_final_one_refreshes_every_cell(vocab, tmp_path):
    m = train_on_payloads(fresh_payloads(vocab, 8), cfg_for(tmp_path), vocab.size, vocab.hash)
    M = len(m.cell_map)
    exact = m.make_snapshot(full=True)
    budget = M // 4
    m.cfg = replace(m.cfg, train=replace(m.cfg.train, snapshot_cells=budget))
    m._theta[:M] = -1.0                                  # mark every cached θ stale
    m._inferred = M - 3                                  # and the last 3 cells new: those are always inferred
    asked = []
    real = m.cell_theta
    m.cell_theta = lambda rows=None: (asked.append(rows), real(rows))[1]
    snap = m.make_snapshot(full=False)
    assert len(asked[0]) <= budget and set(range(M - 3, M)) <= set(asked[0].tolist())
    stale = np.ones(M, bool)
    stale[asked[0]] = False
    assert np.all(snap.local_map.theta[stale] == -1.0) and np.allclose(snap.local_map.theta[~stale], exact.local_map.theta[~stale], atol=1e-6)
    # the sampled descriptor estimates the exact one, scaled to the map's word total
    assert np.isclose(snap.descriptor.topic_word.sum(), exact.descriptor.topic_word.sum(), rtol=1e-4)
    m.make_snapshot(full=False)                          # round-robin: the next snapshot refreshes other cells
    assert len(np.intersect1d(asked[0], asked[1])) < len(asked[1])
    again = m.make_snapshot(full=True)
    assert np.allclose(again.local_map.theta, exact.local_map.theta, atol=1e-6)


def test_a_checkpoint_of_the_dense_map_era_still_loads():
    from models.cells import pack_cells
    from train.module import checkpoint_cell_map
    ids = torch.from_numpy(pack_cells(np.array([[0, 0, 0], [1, 0, 0], [5, 5, 0]])))
    counts = torch.tensor([[0., 2.], [1., 0.], [0., 0.]])
    m = checkpoint_cell_map({"map_ids": ids, "map_counts": counts, "V": 2, "cell_size": 0.8}, None)
    assert np.array_equal(m.ids, ids.numpy()) and np.array_equal(m.csr().toarray(), counts.numpy())
    assert np.array_equal(m.neighbour_counts(np.arange(3), 1), [[1., 0.], [0., 2.], [0., 0.]])


def test_a_step_that_leaves_a_parameter_non_finite_is_rolled_back(vocab, tmp_path, monkeypatch):
    import train.online as online

    class Poisoning(OnlineTopicModule):   # the third step's update writes a NaN into one weight
        def parameters_finite(self):
            if self.stats["steps"] == 2 and not self.stats["nan_steps"]:
                next(self.model.parameters()).data.view(-1)[0] = float("nan")
            return super().parameters_finite()
    monkeypatch.setattr(online, "OnlineTopicModule", Poisoning)
    m = train_on_payloads(fresh_payloads(vocab), cfg_for(tmp_path), vocab.size, vocab.hash)
    assert m.stats["nan_steps"] == 1 and m.stats["steps"] > 2
    assert all(torch.isfinite(p).all() for p in m.model.parameters())


def test_robot_adam_skips_the_graph_capture_check_on_cpu_and_steps_as_adam(monkeypatch):
    from train.module import RobotAdam

    def no_probe(*a, **k):
        raise AssertionError("the CUDA-graph capture check ran for CPU parameters")
    w1, w2 = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(3))
    ref = torch.optim.Adam([w2], lr=0.1, betas=(0.99, 0.999))
    for _ in range(3):                 # the reference first: it does run the check
        w2.grad = torch.tensor([1.0, -2.0, 3.0])
        ref.step()
    monkeypatch.setattr(torch.accelerator, "current_accelerator", no_probe)
    opt = RobotAdam([w1], lr=0.1, betas=(0.99, 0.999), foreach=True)
    for _ in range(3):
        w1.grad = torch.tensor([1.0, -2.0, 3.0])
        opt.step()
    assert torch.equal(w1.detach(), w2.detach())
