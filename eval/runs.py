"""Trained robot runs for an experiment: each robot (and the single-robot baseline) trained once, cached on disk.

A run folder is keyed by a hash of the dataset, the robot configuration, the vocabulary and the frame limit, so a
rerun reuses it and two configurations never collide; a run killed half-way resumes from its checkpoint.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import scipy.sparse as sp

from data.dataset import iter_frames, read_info
from data.types import Frame
from eval.fusion import parse_method
from eval.metrics import CellGroundTruth, cell_ground_truth
from models.cell_counts import CellMap
from models.lda import LdaConfig, fit_lda
from train.config import RobotConfig, TrainConfig
from train.messages import CompressionConfig, encode_snapshot
from train.module import load_robot_map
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
    workers: int = 0                  # robot runs (and LDA fits) side by side in spawned processes; 0 = one per
                                      # CPU core (a script calling train_dataset needs the __main__ guard)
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
    return load_robot_map(checkpoint_path(run_dir))


def robot_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(documents, counts) of a finished robot's cells in its final snapshot's cell order (what the robot itself
    holds: the flow-back re-inference and the LDA peer run on them)."""
    cmap = robot_cell_map(run_dir)
    if not np.array_equal(cmap.ids, snap.local_map.cell_ids):
        raise ValueError(f"{run_dir}: checkpoint cells differ from the final snapshot's")
    return cmap.documents(cfg.robot.cells.neighbour_radius, cfg.robot.model.document_weight), cmap.csr()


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


def lda_snapshots(runs: DatasetRuns, cfg: RunConfig, progress: Callable[[str], None] = print) -> dict[str, Snapshot]:
    """The LDA peer of every robot and of the single robot ('single'), `workers` at a time, longest first."""
    names = ([SINGLE] if runs.single is not None else []) + sorted(runs.final)
    snaps = dict(runs.final, **({SINGLE: runs.single} if runs.single is not None else {}))
    out = run_jobs(lda_snapshot, [(runs.run_dir(n), snaps[n], cfg) for n in names], worker_count(cfg), progress,
                   f"{runs.name}: LDA peer")
    return dict(zip(names, out))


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


def worker_count(cfg: RunConfig) -> int:
    return max(1, cfg.workers or os.cpu_count() or 1)


def _train_job(dataset: Path, streams: list[str], name: str, out: Path, cfg: RunConfig, vocab) -> None:
    """One robot run in a worker process (frames are re-opened there: generators do not pickle). Its snapshots
    stay on disk, where train_dataset reads them: nothing is sent back."""
    frames = (lambda: all_frames(dataset, streams, cfg.max_frames)) if name == SINGLE else \
        (lambda: stream_frames(dataset, streams[0], cfg.max_frames))
    train_one(frames, name, out, cfg, vocab)


def run_jobs(fn, jobs: list[tuple], workers: int, progress: Callable[[str], None], what: str,
             on_done: Callable[[int, object], None] | None = None) -> list:
    """fn(*job) for every job, `workers` processes at a time (in-process when 1); results in job order, and
    on_done(i, result) as each finishes (e.g. to save it). Each robot uses one torch thread, so two workers use a
    2-core machine fully."""
    out = [None] * len(jobs)

    def finished(i: int, result, n: int) -> None:
        out[i] = result
        if on_done is not None:
            on_done(i, result)
        progress(f"{what} {n}/{len(jobs)} done")
    if workers <= 1 or len(jobs) <= 1:
        for i, j in enumerate(jobs):
            finished(i, fn(*j), i + 1)
        return out
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(fn, *j): i for i, j in enumerate(jobs)}
        for n, f in enumerate(as_completed(futures), start=1):
            finished(futures[f], f.result(), n)
    return out


def train_dataset(dataset: Path, cfg: RunConfig, progress: Callable[[str], None] = print,
                  with_single: bool = True) -> DatasetRuns:
    """Every robot of the dataset (and the single-robot baseline) trained once, `workers` at a time."""
    info = read_info(dataset)
    vocab = vocabulary_for_dataset(str(dataset))
    root = run_folder(dataset, cfg, vocab.hash)
    # the single robot last: it then reads the words the team's runs cached instead of computing them in step
    jobs = [(dataset, [s], s, root / s, cfg, vocab) for s in info.streams] + \
        ([(dataset, list(info.streams), SINGLE, root / SINGLE, cfg, vocab)] if with_single else [])
    todo = [j for j in jobs if not (j[3] / "DONE").is_file()]
    progress(f"{info.name}: {len(jobs) - len(todo)} of {len(jobs)} runs cached; training {len(todo)} "
             f"({worker_count(cfg)} at a time) under {root}")
    run_jobs(_train_job, todo, worker_count(cfg), progress, f"{info.name}: robot run")
    final = {s: Snapshot.load(root / s / "final_snapshot.npz") for s in info.streams}
    series = {s: load_series(root / s) for s in info.streams}
    single = Snapshot.load(root / SINGLE / "final_snapshot.npz") if with_single else None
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
