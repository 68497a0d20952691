"""A fleet on this machine: a small world, its vocabulary and ground truth, a loopback fleet config (the fleet
demo and the fleet benchmark).
"""
from __future__ import annotations

import socket
from pathlib import Path

from train.fleet.auth import AuthConfig
from train.fleet.compression import CompressionConfig
from train.fleet.config import FleetConfig
from train.fleet.transport import TransportConfig

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_dataset(path: Path, frames: int, robots: int) -> Path:
    if not (path / "dataset.json").exists():
        from data.make_world import make_dataset
        from data.world import WorldConfig
        make_dataset(WorldConfig(env=1, preset="small", seed=0), path, robots, frames)
    return path


def ensure_vocabulary(dataset: Path, path: Path) -> Path:
    """The mission vocabulary (the first frames of every stream), built once before the robots start (12
    processes must not each build it); what `python train/vocab.py --dataset DIR --out V.npz` writes."""
    if not path.exists():
        from train.vocab import mission_vocabulary
        mission_vocabulary([dataset]).save(path)
    return path


def ensure_ground_truth(dataset: Path, streams: list[str], path: Path) -> Path:
    """Majority class per cell over the label votes of every stream pooled, as the experiment scores maps."""
    if not path.exists():
        import numpy as np

        from eval.groundtruth import ground_truth_from_dataset
        from models.cell_counts import CellConfig
        gt = ground_truth_from_dataset(dataset, streams, CellConfig().cell_size)
        np.savez(path, cell_ids=gt.cell_ids, classes=gt.classes)
    return path


def mission_params(vocab: Path) -> dict:
    """The mission's parameters a fleet config states: the vocabulary's hash and size, the robots' cell size
    (their default cells.cell_size)."""
    from models.cell_counts import CellConfig
    from models.vocabulary import Vocabulary
    voc = Vocabulary.load(vocab)
    return {"vocab_hash": voc.hash, "vocab_size": voc.size, "cell_size": CellConfig().cell_size}


def demo_config(port: int, key_dir: str | None = "keys", **mission) -> FleetConfig:
    """The compressed setting the bandwidth study recommends, under a per-robot budget, signed with the keys in
    `key_dir` (relative to the config file; None: unsigned, auth mode none); `mission`: vocab_hash, vocab_size,
    cell_size (mission_params)."""
    return FleetConfig(mission="demo", transport=TransportConfig(listen=[f"tcp/127.0.0.1:{port}"]),
                       budget_bytes_per_s=20_000, burst_bytes=64_000, fuse_every_s=5.0,
                       compression=CompressionConfig(theta_top=1, map_coding="sorted", descriptor_coding="log8",
                                                     deflate=True, codec="lzma", keyframe_every=5,
                                                     send_extra=False),
                       auth=AuthConfig(key_dir) if key_dir else AuthConfig(mode="none"), **mission)
