"""The device setting: one resolver, refused forms, a clear error for a GPU the machine lacks (every command), the
CPU computing what it did before; and, where torch sees a GPU, the robot and CLEAR on it."""
import argparse
import json

import numpy as np
import pytest
import torch

import clear
from data.config_dicts import add_device_argument, add_set_argument
from eval.matching import FusionConfig, match_topics
from eval.mission import DEVICES, MissionConfig
from eval.node import serve
from eval.tools import experiment, shoal_map
from models.backbone import FEATURES_VERSION, load_backbone
from models.device import resolve_device, resolve_devices
from models.vocabulary import VocabConfig, build_vocabulary
from models.words import WordExtractor, WordsConfig
from train import online
from train.config import RobotConfig, TrainConfig
from synthetic_frames import synthetic_frames

CUDA = torch.cuda.is_available()


@pytest.fixture
def no_gpu(monkeypatch):
    """This machine as one without a GPU, whatever it has."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def two_gpus(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def test_auto_is_the_cpu_without_a_gpu_and_the_gpu_with_one(no_gpu):
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"runs\.robot\.device=cuda: torch sees no CUDA GPU.*set runs\.robot\.device=auto"):
        resolve_device("cuda", "runs.robot.device")


def test_a_gpu_is_named_by_its_number(two_gpus):
    assert resolve_device("auto").type == "cuda" and resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"fusion\.device=cuda:2: this machine has 2 CUDA GPU"):
        resolve_device("cuda:2", "fusion.device")
    assert online.trainer_devices(torch.device("cuda", 1)) == ("cuda", [1])
    assert online.trainer_devices(torch.device("cpu")) == ("cpu", 1)


@pytest.mark.parametrize("bad", ["gpu", "CUDA", "cuda:", "cuda:x", "", 0, None])
def test_configs_refuse_what_is_no_device(bad):
    with pytest.raises(ValueError, match="must be auto, cpu, cuda or cuda:N"):
        RobotConfig(device=bad)
    with pytest.raises(ValueError, match="fusion.device must be"):
        FusionConfig(device=bad)


def test_the_run_key_holds_the_kind_of_device_so_auto_and_cpu_share_a_cpu_run(no_gpu):
    assert RobotConfig(device="auto").result_settings() == RobotConfig(device="cpu").result_settings()
    assert RobotConfig().result_settings()["device"] == "cpu" and RobotConfig().to_dict()["device"] == "auto"


def test_device_flag_is_a_set_in_its_place():
    ap = argparse.ArgumentParser()
    add_set_argument(ap, "X", "a=1")
    add_device_argument(ap, ["runs.robot.device", "fusion.device"])
    assert ap.parse_args([]).set == []
    assert ap.parse_args(["--set", "a=1", "--device", "cpu"]).set == ["a=1", "runs.robot.device=cpu",
                                                                      "fusion.device=cpu"]
    assert ap.parse_args(["--device", "cpu", "--set", "fusion.device=auto"]).set[-1] == "fusion.device=auto"
    assert resolve_devices(MissionConfig(), DEVICES) == {
        "runs.robot.device": resolve_device("auto"), "fusion.device": resolve_device("auto")}


def test_every_command_refuses_a_gpu_the_machine_lacks_naming_the_setting(no_gpu, tmp_path, capsys):
    missing = str(tmp_path / "nowhere")   # the device is refused before any data is read
    assert online.main(["--dataset", missing, "--stream", "r00", "--set", "device=cuda"]) == 2
    assert "error: device=cuda: torch sees no CUDA GPU" in capsys.readouterr().err
    assert shoal_map.main(["--dataset", missing, "--out", str(tmp_path / "m"), "--device", "cuda"]) == 2
    assert "error: runs.robot.device=cuda" in capsys.readouterr().err
    assert shoal_map.main(["--dataset", missing, "--out", str(tmp_path / "m"), "--set", "fusion.device=cuda:0"]) == 2
    assert "error: fusion.device=cuda:0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        experiment.main(["--dataset", missing, "--out", str(tmp_path / "e"), "--device", "cuda"])
    assert e.value.code == 2 and "runs.robot.device=cuda: torch sees no CUDA GPU" in capsys.readouterr().err
    (tmp_path / "fleet.json").write_text("{}")
    assert serve.main(["--fleet", str(tmp_path / "fleet.json"), "--out", str(tmp_path / "f"), "--device", "cuda"]) == 2
    assert "fuse.py: fusion.device=cuda" in capsys.readouterr().err
    assert not (tmp_path / "m").exists() and not (tmp_path / "e").exists()


@pytest.fixture(scope="module")
def vocab():
    return build_vocabulary(synthetic_frames(8, x0=-40), load_backbone(),
                            VocabConfig(num_visual_words=16, max_samples=3000, max_frames=8))


def robot(tmp_path, vocab, device: str):
    t = TrainConfig(snapshot_every=5, checkpoint_every=5, progress=False, batch_cells=32, min_cells=4)
    cfg = RobotConfig(words=WordsConfig(cache_dir=str(tmp_path / device / "words")), train=t, device=device)
    return online.run_robot(lambda: synthetic_frames(10), cfg, tmp_path / device / "run", vocab=vocab)


def test_auto_computes_on_a_cpu_what_cpu_computes(no_gpu, vocab, tmp_path):
    a, c = robot(tmp_path, vocab, "auto"), robot(tmp_path, vocab, "cpu")
    assert np.array_equal(a.local_map.cell_ids, c.local_map.cell_ids)
    assert np.array_equal(a.local_map.theta, c.local_map.theta)
    assert np.array_equal(a.descriptor.topic_word, c.descriptor.topic_word)
    # the CPU's words keep the cache folder they always had; another device's arithmetic is cached apart
    assert WordExtractor(vocab).features_version == FEATURES_VERSION
    assert WordExtractor(vocab, device="meta").features_version == f"{FEATURES_VERSION}-meta"
    assert WordExtractor(vocab, device="meta")._centres.device.type == "meta"


def test_fusion_on_the_cpu_is_the_fusion_it_was():
    rng = np.random.default_rng(0)
    desc = [rng.gamma(0.3, size=(6, 40)) * 100 for _ in range(4)]
    for name in ("clear-corr-0.65", "clear-corr-auto", "clear-cos-0.75"):
        assert np.array_equal(match_topics(desc, name, FusionConfig(device="cpu")), match_topics(desc, name))


@pytest.mark.skipif(not CUDA, reason="torch sees no CUDA GPU")
def test_a_robot_runs_on_the_gpu(vocab, tmp_path):
    g, c = robot(tmp_path, vocab, "cuda"), robot(tmp_path, vocab, "cpu")
    assert g.validate() is g and g.extra["nan_steps"] == 0 and g.extra["frames_seen"] == 10
    assert len(g.local_map.cell_ids) == len(c.local_map.cell_ids)   # the same frames: the same cells
    assert np.allclose(g.local_map.theta.sum(axis=1), 1.0, atol=1e-5)
    assert json.loads((tmp_path / "cuda" / "run" / "config.json").read_text())["device"] == "cuda"


@pytest.mark.skipif(not CUDA, reason="torch sees no CUDA GPU")
def test_clear_and_the_fusion_run_on_the_gpu():
    a, sizes, truth = clear.permutation_problem(10, 20, obs_prob=0.7, flip=0.1, seed=0)
    got = clear.match(a, sizes, device="cuda")
    assert got.labels.device.type == "cuda"
    assert np.array_equal(got.labels.cpu().numpy(), clear.match(a, sizes).labels.numpy())
    rng = np.random.default_rng(0)
    desc = [rng.gamma(0.3, size=(6, 40)) * 100 for _ in range(4)]
    assert np.array_equal(match_topics(desc, "clear-corr-auto", FusionConfig(device="cuda")),
                          match_topics(desc, "clear-corr-auto", FusionConfig(device="cpu")))
