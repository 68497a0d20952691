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
import scipy.sparse as sp

from data.dataset import iter_frames, read_info
from data.types import Frame
from eval.cameracal import CalibrationConfig, calibration_passes, team_offsets, with_offsets
from eval.codehash import code_version
from eval.tasks import Task, run_tasks, worker_count
from models.cell_counts import CellMap
from models.lda import LdaConfig
from train.config import RobotConfig, TrainConfig
from train.module import load_robot_map
from train.online import checkpoint_path, run_robot
from train.snapshot import Snapshot
from train.vocab import MissionVocabConfig, vocabulary_for_dataset

SINGLE = "single"


@dataclass(frozen=True)
class RunConfig:
    run_root: Path = Path("runs")
    max_frames: int | None = None     # first N frames of each stream (quick runs); None = all
    robot: RobotConfig = field(default_factory=lambda: RobotConfig(train=TrainConfig(progress=False)))
    gt_stride: int = 4                # label pixels sampled every `gt_stride` pixels for per-cell ground truth
    workers: int = 0                  # tasks (robot runs, LDA fits, trials) side by side on a LocalCluster of this
                                      # many single-threaded Dask worker processes; 0 = one per CPU core, 1 = in
                                      # this process (a script calling these needs the __main__ guard)
    scheduler: str | None = None      # tcp://HOST:PORT: the tasks go to that Dask cluster instead (its workers
                                      # see these paths); not in any cache key: any worker reuses any result
    lda: LdaConfig = field(default_factory=LdaConfig)   # the scikit-learn peer, on the same cells
    vocab: MissionVocabConfig = field(default_factory=MissionVocabConfig)   # the mission codebook and its colour
                                      # words (e.g. vocab.codebook.colour_reference=frame); keyed by its hash
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)   # the team camera calibration's
                                      # passes (eval/cameracal.py; docs/decisions/team-calibration.md)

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
    camera_offsets: dict = field(default_factory=dict)   # stream → (dR, dG, dB) the team calibration subtracted

    def run_dir(self, stream: str) -> Path:
        return self.root / stream


def _robot_cell_map(run_dir: Path, snap: Snapshot) -> CellMap:
    """A finished robot's cell map (counts per cell) from its last checkpoint, checked to hold its final snapshot's
    cells in the same order (what the robot itself holds)."""
    cmap = load_robot_map(checkpoint_path(run_dir))
    if not np.array_equal(cmap.ids, snap.local_map.cell_ids):
        raise ValueError(f"{run_dir}: checkpoint cells differ from the final snapshot's")
    return cmap


def robot_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(documents with the model's neighbour weight, counts) of a finished robot's cells: the LDA peer's input."""
    cmap = _robot_cell_map(run_dir, snap)
    return cmap.documents(cfg.robot.cells.neighbour_radius, cfg.robot.model.document_weight), cmap.csr()


def team_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig, neighbour_weight: float | None = None
                   ) -> sp.csr_matrix:
    """A finished robot's cell documents as it re-infers them under the team topics (the flow-back row); the
    model's team neighbour weight unless one is given (the tuning sweeps)."""
    w = cfg.robot.model.team_document_weight if neighbour_weight is None else neighbour_weight
    return _robot_cell_map(run_dir, snap).documents(cfg.robot.cells.neighbour_radius, w)


def _stream_frames(dataset: Path, stream: str, max_frames: int | None, labels: bool = True, rgb: bool = True,
                  true_poses: bool = False) -> Iterator[Frame]:
    return itertools.islice(iter_frames(dataset, stream, labels, rgb, true_poses), max_frames)


def all_frames(dataset: Path, streams: list[str], max_frames: int | None, labels: bool = True, rgb: bool = True,
               true_poses: bool = False) -> Iterator[Frame]:
    """The single robot's stream: every part in sequence, as the paper's single-robot baseline. rgb=False: depth,
    pose and labels only (the ground truth; a frame with a bad colour image still counts there); true_poses: the
    true poses where a stream records them beside its own estimate (the ground truth's)."""
    return itertools.chain.from_iterable(_stream_frames(dataset, s, max_frames, labels, rgb, true_poses)
                                         for s in streams)


def at_a_time(cfg: RunConfig) -> str:
    """How the tasks run, for the log."""
    return f"on the Dask cluster at {cfg.scheduler}" if cfg.scheduler else f"{worker_count(cfg.workers)} at a time"


def run_folder(dataset: Path, cfg: RunConfig, vocab_hash: str) -> Path:
    info = read_info(dataset)
    meta = json.dumps({"code": code_version(), "dataset": str(Path(dataset).resolve()), "info": (Path(dataset) / "dataset.json").read_text(),
                       "robot": replace(cfg.robot, robot="").result_settings("runs.robot.device"), "vocab": vocab_hash,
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


def _train_job(dataset: Path, streams: list[str], name: str, out: Path, cfg: RunConfig, vocab) -> None:
    """One robot run as a task (frames are re-opened in the worker: generators do not pickle). Its snapshots stay
    on disk, where load_runs reads them: nothing is sent back."""
    # a robot reads no labels (a bad label file would skip a frame it can use; reading them costs ~1.5 ms a frame)
    frames = (lambda: all_frames(dataset, streams, cfg.max_frames, labels=False)) if name == SINGLE else \
        (lambda: _stream_frames(dataset, streams[0], cfg.max_frames, labels=False))
    train_one(frames, name, out, cfg, vocab)


def robot_tasks(dataset: Path, cfg: RunConfig, with_single: bool = True) -> tuple[Path, list[Task]]:
    """(run folder, a task per robot run not yet finished): every stream, then the single robot over all of them
    (last: it then reads the words the team's runs cached instead of computing them again)."""
    info = read_info(dataset)
    vocab = vocabulary_for_dataset(str(dataset), cfg=cfg.vocab, photometric=cfg.robot.photometric)
    root = run_folder(dataset, cfg, vocab.hash)
    name = info.name or Path(dataset).name
    runs = [([s], s) for s in info.streams] + ([(list(info.streams), SINGLE)] if with_single else [])
    return root, [Task(f"{name}: robot run {n}", _train_job, (dataset, streams, n, root / n, cfg, vocab))
                  for streams, n in runs if not (root / n / "DONE").is_file()]


def load_runs(dataset: Path, root: Path, with_single: bool = True) -> DatasetRuns:
    """The finished runs under `root` (robot_tasks' folder)."""
    info = read_info(dataset)
    final = {s: Snapshot.load(root / s / "final_snapshot.npz") for s in info.streams}
    series = {s: load_series(root / s) for s in info.streams}
    single = Snapshot.load(root / SINGLE / "final_snapshot.npz") if with_single else None
    cell_size = float(next(iter(final.values())).cell_size)
    return DatasetRuns(info.name or Path(dataset).name, root, cell_size, final, series, single,
                       load_series(root / SINGLE) if with_single else [])


def train_dataset(dataset: Path, cfg: RunConfig, progress: Callable[[str], None] = print,
                  with_single: bool = True) -> DatasetRuns:
    """Every robot of the dataset (and the single-robot baseline) trained once, `workers` at a time; with the team
    calibration on, again with each robot's camera corrected while a pass finds a robot to correct."""
    passes = cfg.calibration.passes
    runs, offsets = calibration_passes(
        lambda offs, p: _train_pass(dataset, with_camera_offsets(cfg, offs), progress, with_single and p == passes),
        lambda runs, offs: team_camera_offsets(dataset, runs, with_camera_offsets(cfg, offs)), passes, progress,
        f"{Path(dataset).name}: ")
    if with_single and runs.single is None:   # the last pass found nothing to correct: its single robot too
        runs = _train_pass(dataset, with_camera_offsets(cfg, offsets), progress, True)
    runs.camera_offsets = {s: tuple(round(float(x), 4) for x in d) for s, d in offsets.items()}
    return runs


def _train_pass(dataset: Path, cfg: RunConfig, progress: Callable[[str], None], with_single: bool) -> DatasetRuns:
    root, tasks = robot_tasks(dataset, cfg, with_single)
    progress(f"{root.name}: training {len(tasks)} runs not cached ({at_a_time(cfg)}) under {root}")
    run_tasks(tasks, worker_count(cfg.workers), progress, cfg.scheduler)
    return load_runs(dataset, root, with_single)


def with_camera_offsets(cfg: RunConfig, offsets: dict[str, np.ndarray]) -> RunConfig:
    """The runs with these streams' log colour offsets subtracted before everything (none: cfg itself)."""
    return cfg if not offsets else \
        replace(cfg, robot=replace(cfg.robot, photometric=with_offsets(cfg.robot.photometric, offsets)))


def team_camera_offsets(dataset: Path, runs: DatasetRuns, cfg: RunConfig) -> dict[str, np.ndarray]:
    """Each stream's log colour offset left after this pass (eval/cameracal.py)."""
    frames = {s: (lambda s=s: _stream_frames(dataset, s, cfg.max_frames, labels=False)) for s in runs.final}
    return team_offsets(frames, runs.final, cfg.robot, cfg.calibration).offsets
