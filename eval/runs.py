"""Trained robot runs for an experiment: each robot (and the single-robot baseline) trained once, cached on disk.

A run folder is keyed by a hash of the dataset, the robot configuration, the vocabulary and the frame limit, so a
rerun reuses it and two configurations never collide; a run killed half-way resumes from its checkpoint.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from data.dataset import iter_frames, read_info
from data.types import Frame
from eval.fusion import parse_method
from eval.metrics import CellGroundTruth, cell_ground_truth
from models.cell_counts import CellMap
from models.lda import LdaConfig, fit_lda
from train.config import RobotConfig, TrainConfig
from train.messages import CompressionConfig, encode_snapshot
from train.online import checkpoint_path, run_robot
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.vocab import vocabulary_for_dataset

SINGLE = "single"


@dataclass
class RunConfig:
    run_root: Path = Path("runs")
    max_frames: int | None = None     # first N frames of each stream (quick runs); None = all
    robot: RobotConfig = field(default_factory=lambda: RobotConfig(train=TrainConfig(progress=False)))
    gt_stride: int = 4                # label pixels sampled every `gt_stride` pixels for per-cell ground truth
    lda: LdaConfig = field(default_factory=LdaConfig)   # the scikit-learn peer, on the same cells

    def with_topics(self, k: int | None) -> "RunConfig":
        """The same runs with k topics per robot (None: unchanged); used by the K sweeps."""
        if k is None:
            return self
        return replace(self, robot=replace(self.robot, model=replace(self.robot.model, num_topics=k)))


@dataclass
class DatasetRuns:
    name: str
    root: Path
    cell_size: float
    final: dict[str, Snapshot]                   # stream → last snapshot of that robot
    series: dict[str, list[Snapshot]]            # stream → periodic snapshots, in time order
    single: Snapshot | None                      # one robot over every stream in sequence (None: not run)
    single_series: list[Snapshot]

    def run_dir(self, stream: str) -> Path:
        return self.root / stream


def robot_cell_map(run_dir: Path) -> CellMap:
    """A finished robot's cell map (counts per cell), from its last checkpoint."""
    ck = torch.load(checkpoint_path(run_dir), map_location="cpu", weights_only=False)["shoal"]
    return CellMap.from_state({"ids": ck["map_ids"].numpy(), "counts": ck["map_counts"].numpy(), "V": ck["V"],
                               "cell_size": ck["cell_size"]})


def robot_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig) -> tuple[np.ndarray, np.ndarray]:
    """(documents, counts) of a finished robot's cells in its final snapshot's cell order (what the robot itself
    holds: the flow-back re-inference and the LDA peer run on them)."""
    cmap = robot_cell_map(run_dir)
    if not np.array_equal(cmap.ids, snap.local_map.cell_ids):
        raise ValueError(f"{run_dir}: checkpoint cells differ from the final snapshot's")
    return cmap.documents(cfg.robot.cells.neighbour_radius, cfg.robot.model.document_weight), cmap.counts.copy()


def lda_snapshot(run_dir: Path, snap: Snapshot, cfg: RunConfig) -> Snapshot:
    """The scikit-learn LDA peer on this robot's cells (cached beside the run)."""
    key = hashlib.sha256(repr(cfg.lda).encode()).hexdigest()[:8]
    path = run_dir / f"lda-{key}.npz"
    if path.is_file():
        return Snapshot.load(path)
    docs, counts = robot_documents(run_dir, snap, cfg)
    theta, tw = fit_lda(docs, counts, cfg.lda)
    out = replace(snap, descriptor=TopicDescriptor(tw, tw.sum(axis=1)),
                  local_map=LocalMap(snap.local_map.cell_ids, snap.local_map.coords, snap.local_map.word_totals, theta),
                  extra=dict(snap.extra, model="sklearn-lda"))
    out.save(path)
    return out


def stream_frames(dataset: Path, stream: str, max_frames: int | None) -> Iterator[Frame]:
    return itertools.islice(iter_frames(dataset, stream), max_frames)


def all_frames(dataset: Path, streams: list[str], max_frames: int | None) -> Iterator[Frame]:
    """The single robot's stream: every part in sequence, as the paper's single-robot baseline."""
    return itertools.chain.from_iterable(stream_frames(dataset, s, max_frames) for s in streams)


def code_version(packages: tuple[str, ...] = ("models", "train")) -> str:
    """Hash of the code in `packages` (default: what trains a robot), so a cached result never outlives the code
    that made it."""
    h = hashlib.sha256()
    for pkg in packages:
        for f in sorted((Path(__file__).resolve().parents[1] / pkg).glob("*.py")):
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:12]


def run_folder(dataset: Path, cfg: RunConfig, vocab_hash: str) -> Path:
    info = read_info(dataset)
    meta = json.dumps({"code": code_version(), "dataset": str(Path(dataset).resolve()), "info": (Path(dataset) / "dataset.json").read_text(),
                       "robot": replace(cfg.robot, robot="").to_dict(), "vocab": vocab_hash,
                       "max_frames": cfg.max_frames}, sort_keys=True, default=str)
    return cfg.run_root / f"{info.name or Path(dataset).name}-{hashlib.sha256(meta.encode()).hexdigest()[:10]}"


def train_one(frames: Callable[[], Iterator[Frame]], robot: str, out: Path, cfg: RunConfig, vocab,
              hooks=None) -> Snapshot:
    """A finished run is loaded, an unfinished one resumed, a missing one trained."""
    done = out / "DONE"
    if done.is_file():
        return Snapshot.load(out / "final_snapshot.npz")
    snap = run_robot(frames, replace(cfg.robot, robot=robot), out, vocab=vocab, hooks=hooks)
    done.write_text(json.dumps({"frames": int(snap.extra.get("frames_seen", snap.frame_index + 1))}))
    return snap


def load_series(out: Path) -> list[Snapshot]:
    return [Snapshot.load(p) for p in sorted((out / "snapshots").glob("*.npz"))]


def train_dataset(dataset: Path, cfg: RunConfig, progress: Callable[[str], None] = print,
                  with_single: bool = True) -> DatasetRuns:
    info = read_info(dataset)
    vocab = vocabulary_for_dataset(str(dataset))
    root = run_folder(dataset, cfg, vocab.hash)
    final, series = {}, {}
    for i, s in enumerate(info.streams):
        progress(f"{info.name}: robot {s} ({i + 1}/{len(info.streams)}) → {root / s}")
        final[s] = train_one(lambda s=s: stream_frames(dataset, s, cfg.max_frames), s, root / s, cfg, vocab)
        series[s] = load_series(root / s)
    single = None
    if with_single:
        progress(f"{info.name}: single robot over all {len(info.streams)} streams → {root / SINGLE}")
        said = set()

        def every_500(snap: Snapshot) -> None:  # the single robot is the longest silent stretch of a run
            n = snap.extra.get("frames_seen", 0)
            if n % 500 == 0 and n not in said:   # the final snapshot may repeat the last periodic one
                said.add(n)
                progress(f"{info.name}: single robot at {n} frames")
        single = train_one(lambda: all_frames(dataset, info.streams, cfg.max_frames), SINGLE, root / SINGLE, cfg,
                           vocab, hooks=[every_500])
    cell_size = float(next(iter(final.values())).cell_size)
    return DatasetRuns(info.name or Path(dataset).name, root, cell_size, final, series, single,
                       load_series(root / SINGLE) if with_single else [])


def ground_truth_for(dataset: Path, runs: DatasetRuns, cfg: RunConfig,
                     progress: Callable[[str], None] = print) -> CellGroundTruth:
    """Majority labelled class per cell over every stream (cached beside the runs)."""
    path = runs.root / "ground_truth.npz"
    if path.is_file():
        z = np.load(path)
        return CellGroundTruth(z["cell_ids"], z["classes"])
    progress(f"{runs.name}: ground truth per cell")
    info = read_info(dataset)
    gt = cell_ground_truth(all_frames(dataset, info.streams, cfg.max_frames), runs.cell_size, cfg.gt_stride)
    np.savez(path, cell_ids=gt.cell_ids, classes=gt.classes)
    return gt


def exchange_bytes(snaps: list[Snapshot], method: str) -> int:
    """Mean bytes of one robot's uncompressed snapshot message (train/messages.py) that `method` needs.

    Descriptor-based methods need the topic descriptor and the local map; ID matching needs only the map (its
    message is measured with a one-word placeholder descriptor)."""
    if parse_method(method)[0] == "id":
        snaps = [replace(s, descriptor=TopicDescriptor(np.zeros((s.descriptor.num_topics, 1), np.float32),
                                                       s.descriptor.topic_weights)) for s in snaps]
    sizes = [len(encode_snapshot(s, "eval", "eval", 0, CompressionConfig())) for s in snaps]
    return int(np.mean(sizes)) if sizes else 0
