"""Trained robot runs for an experiment: each robot (and the single-robot baseline) trained once, cached on disk.

A run folder is keyed by a hash of the dataset, the robot configuration, the vocabulary and the frame limit, so a
rerun reuses it and two configurations never collide; a run killed half-way resumes from its checkpoint.
"""
from __future__ import annotations

import ast
import hashlib
import itertools
import json
import multiprocessing
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import scipy.sparse as sp
import torch
from threadpoolctl import threadpool_limits

from data.atomic_files import atomic_write
from data.dataset import iter_frames, read_info
from data.types import Frame
from eval.methods import get
from eval.metrics import CellGroundTruth, cell_ground_truth, load_ground_truth
from models.cell_counts import CellMap
from models.lda import LdaConfig, fit_lda
from train.config import RobotConfig, TrainConfig
from train.messages import CompressionConfig, encode_snapshot
from train.module import load_robot_map
from train.online import checkpoint_path, run_robot
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.vocab import vocabulary_for_dataset

SINGLE = "single"


@dataclass(frozen=True)
class RunConfig:
    run_root: Path = Path("runs")
    max_frames: int | None = None     # first N frames of each stream (quick runs); None = all
    robot: RobotConfig = field(default_factory=lambda: RobotConfig(train=TrainConfig(progress=False)))
    gt_stride: int = 4                # label pixels sampled every `gt_stride` pixels for per-cell ground truth
    workers: int = 0                  # tasks (robot runs, LDA fits, trials) side by side in spawned processes;
                                      # 0 = one per CPU core (a script calling these needs the __main__ guard)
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


def robot_cell_map(run_dir: Path, snap: Snapshot) -> CellMap:
    """A finished robot's cell map (counts per cell) from its last checkpoint, checked to hold its final snapshot's
    cells in the same order (what the robot itself holds)."""
    cmap = load_robot_map(checkpoint_path(run_dir))
    if not np.array_equal(cmap.ids, snap.local_map.cell_ids):
        raise ValueError(f"{run_dir}: checkpoint cells differ from the final snapshot's")
    return cmap


def robot_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(documents with the model's neighbour weight, counts) of a finished robot's cells: the LDA peer's input."""
    cmap = robot_cell_map(run_dir, snap)
    return cmap.documents(cfg.robot.cells.neighbour_radius, cfg.robot.model.document_weight), cmap.csr()


def team_documents(run_dir: Path, snap: Snapshot, cfg: RunConfig, neighbour_weight: float | None = None
                   ) -> sp.csr_matrix:
    """A finished robot's cell documents as it re-infers them under the team topics (the flow-back row); the
    model's team neighbour weight unless one is given (the tuning sweeps)."""
    w = cfg.robot.model.team_document_weight if neighbour_weight is None else neighbour_weight
    return robot_cell_map(run_dir, snap).documents(cfg.robot.cells.neighbour_radius, w)


def lda_version(cfg: RunConfig) -> str:
    """What an LDA peer fit is beyond its run, its settings and code: names the fit's cache file and keys the
    finished trials that score it."""
    return hashlib.sha256(repr((cfg.lda, code_version(LDA_CODE))).encode()).hexdigest()[:8]


def lda_path(run_dir: Path, cfg: RunConfig) -> Path:
    return run_dir / f"lda-{lda_version(cfg)}.npz"


def lda_snapshot(run_dir: Path, cfg: RunConfig) -> Snapshot:
    """The scikit-learn LDA peer on this finished robot's cells (cached beside the run)."""
    path = lda_path(run_dir, cfg)
    if path.is_file():
        return Snapshot.load(path)
    snap = Snapshot.load(run_dir / "final_snapshot.npz")
    docs, counts = robot_documents(run_dir, snap, cfg)
    theta, tw = fit_lda(docs, counts, cfg.lda)
    out = replace(snap, descriptor=TopicDescriptor(tw, tw.sum(axis=1)),
                  local_map=LocalMap(snap.local_map.cell_ids, snap.local_map.coords, snap.local_map.word_totals, theta),
                  extra=dict(snap.extra, model="sklearn-lda"))
    out.save(path)
    return out


def lda_task(run_dir: Path, cfg: RunConfig) -> None:
    """An LDA fit as a task: its snapshot stays on disk (lda_snapshot reads it), nothing is sent back."""
    lda_snapshot(run_dir, cfg)


def stream_frames(dataset: Path, stream: str, max_frames: int | None, labels: bool = True, rgb: bool = True
                  ) -> Iterator[Frame]:
    return itertools.islice(iter_frames(dataset, stream, load_labels=labels, load_rgb=rgb), max_frames)


def all_frames(dataset: Path, streams: list[str], max_frames: int | None, labels: bool = True, rgb: bool = True
               ) -> Iterator[Frame]:
    """The single robot's stream: every part in sequence, as the paper's single-robot baseline. rgb=False: depth,
    pose and labels only (the ground truth; a frame with a bad colour image still counts there)."""
    return itertools.chain.from_iterable(stream_frames(dataset, s, max_frames, labels, rgb) for s in streams)


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("data", "models", "train", "clear", "eval")
ROBOT_CODE = ("train.online", "train.vocab", "data.dataset")   # what a robot run's result depends on
TRIAL_CODE = ("eval.protocol",)                                 # what a trial's AMI depends on
LDA_CODE = ("models.lda",)                                      # what the LDA peer's fit depends on, beyond the run


def module_file(name: str) -> Path | None:
    """The source file of a project module ('clear' → clear/__init__.py), None if there is none."""
    base = ROOT.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def module_level_imports(tree: ast.Module):
    """Import statements run when the module loads (top level, inside top-level if/try); imports inside
    functions are the optional paths of CLIs (the fleet, exports) and are not followed."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, (ast.If, ast.Try)):
            todo.extend(node.body + node.orelse + getattr(node, "finalbody", []) +
                        [s for h in getattr(node, "handlers", []) for s in h.body])


def imported_modules(name: str, at_load: bool = True) -> set[str]:
    """Project modules that module `name` imports when it loads (at_load) or anywhere in its file."""
    f = module_file(name)
    if f is None:
        return set()
    pkg = name.split(".") if f.name == "__init__.py" else name.split(".")[:-1]
    tree = ast.parse(f.read_text())
    nodes = module_level_imports(tree) if at_load else (n for n in ast.walk(tree) if isinstance(n, (ast.Import,
                                                                                                  ast.ImportFrom)))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
            continue
        base = node.module or ""
        if node.level:  # relative: from .steps import x, from . import dense
            base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else []))
        out.add(base)
        out.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in out if m.split(".")[0] in PACKAGES and module_file(m) is not None}


def code_version(entries: tuple[str, ...] = ROBOT_CODE) -> str:
    """Hash of the project code that the `entries` modules run (their imports, followed through the project), so
    a cached result never outlives the code that made it and an edit elsewhere (the fleet, a benchmark) keeps it."""
    seen, todo = set(), list(entries)
    while todo:
        m = todo.pop()
        if m not in seen and module_file(m) is not None:
            seen.add(m)
            todo.extend(imported_modules(m))
    h = hashlib.sha256()
    for f in sorted({module_file(m) for m in seen}):
        h.update(str(f.relative_to(ROOT)).encode() + f.read_bytes())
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
    """One robot run as a task (frames are re-opened in the worker: generators do not pickle). Its snapshots stay
    on disk, where load_runs reads them: nothing is sent back."""
    # a robot reads no labels (a bad label file would skip a frame it can use; reading them costs ~1.5 ms a frame)
    frames = (lambda: all_frames(dataset, streams, cfg.max_frames, labels=False)) if name == SINGLE else \
        (lambda: stream_frames(dataset, streams[0], cfg.max_frames, labels=False))
    train_one(frames, name, out, cfg, vocab)


@dataclass(frozen=True)
class Task:
    """One unit of an experiment's work: fn(*args) once the tasks at the indices `after` have finished. `args` may
    be a callable returning them, called when the task starts (inputs that earlier tasks write to disk); `done`
    gets the result in the calling process (e.g. to save it)."""
    name: str
    fn: Callable
    args: tuple | Callable[[], tuple] = ()
    after: tuple[int, ...] = ()
    done: Callable[[object], None] | None = None


def one_thread(fn: Callable, *args):
    """fn(*args) on one torch and one BLAS thread. Tasks run side by side, one per core: two processes with a
    2-thread BLAS pool each spin against each other on 2 cores (an LDA fit took ~90 s beside another, 15 s alone).
    Every task runs so, in a worker or not, so a result never depends on how many ran at once (BLAS and eigh sum
    in an order set by their thread count)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            return fn(*args)
    finally:
        torch.set_num_threads(prev)


def run_tasks(tasks: list[Task], workers: int, progress: Callable[[str], None] = print) -> list:
    """Every task once those it comes after have finished, `workers` spawned processes at a time (in this process,
    in list order, when 1); ready tasks start in list order. Results in task order."""
    for i, t in enumerate(tasks):
        if any(not 0 <= j < i for j in t.after):
            raise ValueError(f"task {t.name!r} must come after tasks listed before it, got {t.after}")
    out: list = [None] * len(tasks)
    finished: set[int] = set()
    began: dict[int, float] = {}   # wall clock at hand-over: with at most `workers` in flight, when it starts

    def finish(i: int, result) -> None:
        out[i] = result
        finished.add(i)
        if tasks[i].done is not None:
            tasks[i].done(result)
        progress(f"{tasks[i].name} done in {time.perf_counter() - began[i]:.1f} s ({len(finished)}/{len(tasks)})")

    def call(t: Task) -> tuple:
        return (t.fn, *(t.args() if callable(t.args) else t.args))
    if workers <= 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            began[i] = time.perf_counter()
            finish(i, one_thread(*call(t)))
        return out
    waiting, running = list(range(len(tasks))), {}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        while waiting or running:
            # at most `workers` in flight: the pool runs what it is given first come first served, so a task
            # handed over early (the next dataset's robots) would go ahead of one listed before it that is
            # ready later (this dataset's LDA fits)
            for i in [i for i in waiting if finished.issuperset(tasks[i].after)][:workers - len(running)]:
                waiting.remove(i)
                began[i] = time.perf_counter()
                running[pool.submit(one_thread, *call(tasks[i]))] = i
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                finish(running.pop(f), f.result())
    return out


def robot_tasks(dataset: Path, cfg: RunConfig, with_single: bool = True) -> tuple[Path, list[Task]]:
    """(run folder, a task per robot run not yet finished): every stream, then the single robot over all of them
    (last: it then reads the words the team's runs cached instead of computing them again)."""
    info = read_info(dataset)
    vocab = vocabulary_for_dataset(str(dataset))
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
    """Every robot of the dataset (and the single-robot baseline) trained once, `workers` at a time."""
    root, tasks = robot_tasks(dataset, cfg, with_single)
    progress(f"{root.name}: training {len(tasks)} runs not cached ({worker_count(cfg)} at a time) under {root}")
    run_tasks(tasks, worker_count(cfg), progress)
    return load_runs(dataset, root, with_single)


def ground_truth_from_dataset(dataset: Path, streams: list[str], cell_size: float, max_frames: int | None = None,
                              stride: int = 4) -> CellGroundTruth:
    """Majority labelled class per cell over these streams pooled, from depth, poses and labels (no colour image is
    read): what the experiment, the fleet demo and the bandwidth bench score maps against."""
    return cell_ground_truth(all_frames(dataset, streams, max_frames, rgb=False), cell_size, stride)


def ground_truth_task(dataset: Path, root: Path, cfg: RunConfig, cell_size: float | None = None) -> None:
    """Majority labelled class per cell over every stream, written beside the runs (once); cells of `cell_size`
    (default: the robots' configured one)."""
    path = root / "ground_truth.npz"
    if path.is_file():
        return
    gt = ground_truth_from_dataset(dataset, read_info(dataset).streams, cell_size or cfg.robot.cells.cell_size,
                                   cfg.max_frames, cfg.gt_stride)

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:   # a file object: np.savez would add .npz to the temp name
            np.savez(f, cell_ids=gt.cell_ids, classes=gt.classes)
    atomic_write(path, save)


def run_ground_truth(root: Path) -> CellGroundTruth:
    return load_ground_truth(root / "ground_truth.npz")


def ground_truth_for(dataset: Path, runs: DatasetRuns, cfg: RunConfig,
                     progress: Callable[[str], None] = print) -> CellGroundTruth:
    """Majority labelled class per cell over every stream (cached beside the runs)."""
    if not (runs.root / "ground_truth.npz").is_file():
        progress(f"{runs.name}: ground truth per cell")
        ground_truth_task(dataset, runs.root, cfg, runs.cell_size)
    return run_ground_truth(runs.root)


def exchange_bytes(snaps: list[Snapshot], method: str) -> int:
    """Mean bytes of one robot's uncompressed snapshot message (train/messages.py) that `method` needs.

    Descriptor-based methods need the topic descriptor and the local map; ID matching needs only the map (its
    message is measured with a one-word placeholder descriptor)."""
    if get(method).kind == "id":
        snaps = [replace(s, descriptor=TopicDescriptor(np.zeros((s.descriptor.num_topics, 1), np.float32),
                                                       s.descriptor.topic_weights)) for s in snaps]
    sizes = [len(encode_snapshot(s, "eval", "eval", 0, CompressionConfig())) for s in snaps]
    return int(np.mean(sizes)) if sizes else 0
