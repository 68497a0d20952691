"""A mission from its recordings to a fused map, with no label anywhere: what the team does in the field.

The mission's vocabulary from the first frames of every robot's stream; every robot online (side by side, each run
cached and resumable); the recommended fusion with the team topics flowing back (each robot re-infers its cells
with them). Labels are optional: where a dataset has them, the fused map is also scored (AMI).

    OUT/fused.npz        cell_ids (int64, models.cells packing), labels (global label per world cell), centres (m)
    OUT/fused.png        top view, one colour per global label, a legend with each label's share of the cells
    OUT/robots/<name>/   the robot's run: final_snapshot.npz, map.npz (cell_ids, own labels, team labels, centres)
    OUT/report.json      robots, frames used and skipped by reason, cells, topics, team topics, bytes, seconds
    OUT/mission.rrd      a Rerun recording of the mission (eval/recording.py's entity paths)
"""
from __future__ import annotations

import hashlib
import itertools
import json
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from data.atomic_files import atomic_write
from data.dataset import StreamDataset, read_info, read_poses
from eval.bandwidth import exchange_bytes
from eval.cameracal import calibration_passes, team_offsets
from eval.codehash import code_version
from eval.figures import plot_fused_map
from eval.fusion import FusedMap, team_topics
from eval.groundtruth import ground_truth_from_dataset
from eval.matching import FusionConfig, matching
from eval.methods import FLOWBACK, TeamInputs, get
from eval.metrics import score_map
from eval.runcache import RunConfig, team_documents, train_one, with_camera_offsets
from eval.tasks import Task, log, run_tasks, worker_count
from models.cells import cell_centres
from models.device import resolve_devices
from train.fleet.downlink import encode_team
from train.snapshot import Snapshot
from train.vocab import MissionVocabConfig, mission_vocabulary


@dataclass(frozen=True)
class MissionConfig:
    runs: RunConfig = field(default_factory=RunConfig)      # the robots' settings (runs.robot), workers, max_frames
    vocab: MissionVocabConfig = field(default_factory=MissionVocabConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    method: str = FLOWBACK                                  # any registered method; its needs are met from the runs
    progress_every_s: float = 30.0                          # a robot's progress line at most this often


DEVICES = ("runs.robot.device", "fusion.device")   # the mission's device settings (shoal-map --device sets both)


@dataclass(frozen=True)
class _RobotSource:
    name: str
    dataset: Path
    stream: str


def _mission_robots(datasets: list[Path]) -> list[_RobotSource]:
    """Every stream of every dataset is a robot, named by its stream (prefixed by its dataset where names repeat)."""
    pairs = [(Path(d), s) for d in datasets for s in read_info(d).streams]
    repeated = len({s for _, s in pairs}) < len(pairs)
    return [_RobotSource(f"{d.name}-{s}" if repeated else s, d, s) for d, s in pairs]


def is_labelled(dataset: Path) -> bool:
    """Whether every stream of the dataset carries per-pixel labels (then the map can be scored)."""
    info = read_info(dataset)
    return all((info.root / s / "labels").is_dir() for s in info.streams)


class _ProgressFrames:
    """A robot's frames with a progress line (frames, frames/s) at most every `every_s` seconds; re-iterable, and
    keeps the reader's skip counts visible (`skipped`) as the robot's run expects."""

    def __init__(self, reader: StreamDataset, name: str, every_s: float, max_frames: int | None = None):
        self.reader, self.name, self.every_s, self.max_frames = reader, name, every_s, max_frames

    @property
    def skipped(self):
        return self.reader.skipped

    def __iter__(self) -> Iterator:
        t0 = last = time.perf_counter()
        n = 0
        for n, frame in enumerate(itertools.islice(self.reader, self.max_frames), 1):
            yield frame
            now = time.perf_counter()
            if now - last >= self.every_s:
                log(f"{self.name}: {n} frames, {n / (now - t0):.1f} frames/s")
                last = now
        log(f"{self.name}: stream read, {n} frames in {time.perf_counter() - t0:.0f} s")


def _run_key(robot: _RobotSource, cfg: MissionConfig, vocab_hash: str) -> str:
    """What a robot's run is: its stream, settings, vocabulary and code; a changed one trains afresh."""
    meta = json.dumps({"code": code_version(), "dataset": str(robot.dataset.resolve()), "stream": robot.stream,
                       "info": (robot.dataset / "dataset.json").read_text(),
                       "robot": cfg.runs.robot.result_settings("runs.robot.device"), "vocab": vocab_hash,
                       "max_frames": cfg.runs.max_frames}, sort_keys=True, default=str)
    return hashlib.sha256(meta.encode()).hexdigest()[:16]


def _robot_task(robot: _RobotSource, out: Path, cfg: MissionConfig, vocab) -> None:
    """One robot online over its stream (a task: its snapshot stays in its folder)."""
    key = _run_key(robot, cfg, vocab.hash)
    stamp = out / "RUN_KEY"
    if stamp.is_file() and stamp.read_text() != key:   # other data, settings or code: not this run's cache
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp.write_text(key)
    # a robot reads no labels (a bad label file would skip a frame it can use)
    frames = _ProgressFrames(StreamDataset(robot.dataset, robot.stream, load_labels=False), robot.name,
                            cfg.progress_every_s, cfg.runs.max_frames)
    train_one(frames, robot.name, out, cfg.runs, vocab)


@dataclass
class Mission:
    robots: list[_RobotSource]
    snapshots: dict[str, Snapshot]
    fused: FusedMap                 # one label per world cell (deduplicated)
    team_labels: dict[str, np.ndarray]
    report: dict
    every_cell: FusedMap | None = None   # every robot's cells with their global label (before deduplication)


def run_mission(datasets: list[Path], out: Path, cfg: MissionConfig = MissionConfig(),
                progress: Callable[[str], None] = log) -> Mission:
    """Vocabulary → every robot online → the recommended fusion with the team topics flowing back → OUT files;
    with the team calibration on (runs.calibration.passes), the robots again on corrected cameras while a pass
    finds one to correct (later passes' runs in OUT/robots-pass<k>/)."""
    resolve_devices(cfg, DEVICES)   # a GPU this machine lacks: an error now, not after the robots' runs
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {"vocabulary": 0.0, "robots": 0.0}
    robots = _mission_robots(datasets)
    passes = cfg.runs.calibration.passes
    if passes and len({r.stream for r in robots}) < len(robots):   # it corrects each camera by its stream's name
        progress("team calibration skipped: two datasets have a stream of the same name (import each robot with "
                 "its own --stream to have their cameras calibrated)")
        passes = 0
    stream = {r.name: r.stream for r in robots}
    frames = {r.name: (lambda r=r: itertools.islice(StreamDataset(r.dataset, r.stream, load_labels=False),
                                                    cfg.runs.max_frames)) for r in robots}

    def run_pass(offsets: dict, p: int):
        pcfg = replace(cfg, runs=with_camera_offsets(cfg.runs, offsets))
        rdir = out / ("robots" if p == 0 else f"robots-pass{p}")
        return _robots_pass(datasets, robots, rdir, pcfg, progress, seconds), rdir, pcfg

    last_fit: list = []

    def fit(result, offsets: dict) -> dict:
        t = time.perf_counter()
        step = team_offsets(frames, result[0], result[2].runs.robot, cfg.runs.calibration)
        seconds["calibration"] = seconds.get("calibration", 0.0) + time.perf_counter() - t
        last_fit[:] = [step]
        return {stream[n]: d for n, d in step.offsets.items()}

    (snaps, rdir, pcfg), offsets = calibration_passes(run_pass, fit, passes, progress)
    t = time.perf_counter()
    every_cell, team_labels, team = _fuse_mission(snaps, rdir, pcfg)
    seconds["fusion"] = time.perf_counter() - t
    t = time.perf_counter()
    mission = Mission(robots, snaps, every_cell.deduplicated(), team_labels, {}, every_cell)
    mission.report = _mission_report(mission, datasets, team, pcfg, seconds)
    mission.report["camera_offsets"] = {r.name: [round(float(x), 4) for x in offsets.get(r.stream, np.zeros(3))]
                                        for r in robots}
    mission.report["calibration_passes"] = passes   # 0 where it was off or skipped
    # which robots the last fit could compare (−1: none, so that camera was kept) and over how many shared cells
    mission.report["calibration_groups"] = last_fit[0].groups if last_fit else {}
    mission.report["calibration_shared_cells"] = last_fit[0].shared_cells if last_fit else 0
    _write_outputs(mission, out)
    mission.report["seconds"]["outputs"] = round(time.perf_counter() - t, 2)
    atomic_write(out / "report.json", lambda p: p.write_text(json.dumps(mission.report, indent=1)))
    return mission


def _robots_pass(datasets: list[Path], robots: list[_RobotSource], rdir: Path, cfg: MissionConfig,
                 progress: Callable[[str], None], seconds: dict) -> dict[str, Snapshot]:
    """The mission's vocabulary and every robot's run under `rdir` (each cached by its run key): final snapshots."""
    t = time.perf_counter()
    vocab = mission_vocabulary(datasets, cfg.vocab, cache_dir=str(rdir.parent / "cache"),
                               photometric=cfg.runs.robot.photometric)
    seconds["vocabulary"] += time.perf_counter() - t
    progress(f"vocabulary: {vocab.size} words from the first {cfg.vocab.frames_per_stream} frames of "
             f"{len(robots)} streams")
    t = time.perf_counter()
    todo = [r for r in robots if not (rdir / r.name / "DONE").is_file()
            or (rdir / r.name / "RUN_KEY").read_text() != _run_key(r, cfg, vocab.hash)]
    run_tasks([Task(f"robot {r.name}", _robot_task, (r, rdir / r.name, cfg, vocab)) for r in todo],
              worker_count(cfg.runs.workers), progress, cfg.runs.scheduler)
    seconds["robots"] += time.perf_counter() - t
    return {r.name: Snapshot.load(rdir / r.name / "final_snapshot.npz") for r in robots}


def _fuse_mission(snaps: dict[str, Snapshot], rdir: Path, cfg: MissionConfig):
    """(fused map, one label per world cell; each robot's team labels; the team topics) by the mission's method,
    from the robots' runs under `rdir`."""
    method = get(cfg.method)
    names = sorted(snaps)
    docs = {n: team_documents(rdir / n, snaps[n], cfg.runs) for n in names} \
        if "docs" in method.needs else None
    team_in = TeamInputs(snaps, docs, smoothing=cfg.runs.robot.model.team_label_smoothing)
    fused = method.map(team_in, names, cfg.fusion)
    team = team_topics([snaps[n] for n in names], method.matching, cfg.fusion)
    return fused, {n: _robot_labels(fused, i, snaps[n]) for i, n in enumerate(fused.robots)}, team


def _robot_labels(fused: FusedMap, i: int, snap: Snapshot) -> np.ndarray:
    """Robot i's global label of each of its own cells, in its map's order (−1 where the fusion left one out)."""
    ids = snap.local_map.cell_ids
    rows = fused.robot == i
    order = np.argsort(ids)
    out = np.full(len(ids), -1, np.int64)
    out[order[np.searchsorted(ids[order], fused.cell_ids[rows])]] = fused.labels[rows]
    return out


def _median_words(s: Snapshot) -> float:
    """How much evidence a robot's cells hold (a sparse survey's sign: docs/decisions/neighbour-radius.md)."""
    w = s.local_map.word_totals
    return round(float(np.median(w)), 1) if len(w) else 0.0


def _mission_report(m: Mission, datasets: list[Path], team, cfg: MissionConfig, seconds: dict) -> dict:
    """report.json: per robot frames used and skipped by reason, cells and topics; the team; bytes; seconds."""
    method = get(cfg.method)
    robots = {}
    for r in m.robots:
        s = m.snapshots[r.name]
        robots[r.name] = {"dataset": str(r.dataset), "stream": r.stream,
                          "frames_used": int(s.extra.get("frames_seen", s.frame_index + 1)),
                          "frames_skipped": dict(s.extra.get("reader_skipped", {})),
                          "cells": int(len(s.local_map.cell_ids)),
                          "median_words_per_cell": _median_words(s),
                          "topics": int(len(s.descriptor.used_topics(s.local_map)))}
    snaps = list(m.snapshots.values())
    report = {"method": cfg.method, "robots": robots, "cells": int(len(m.fused.cell_ids)),
              "global_labels": int(m.fused.num_labels), "team_topics": int(team.num_topics),
              "bytes_per_exchange": {"up_per_robot": exchange_bytes(snaps, matching(method.matching).uses_descriptors),
                                     "down_per_robot": len(encode_team(team, "shoal")) if method.downlink else 0},
              "seconds": {k: round(v, 2) for k, v in seconds.items()}}
    labelled = [d for d in datasets if is_labelled(d)]
    if labelled and len(labelled) == len(datasets):
        report["ami"] = _mission_ami(m, datasets, cfg)
    return report


def _mission_ami(m: Mission, datasets: list[Path], cfg: MissionConfig) -> float:
    """AMI of the fused map against the majority labelled class per cell over every stream."""
    from eval.metrics import CellGroundTruth
    cell = cfg.runs.robot.cells.cell_size
    parts = [ground_truth_from_dataset(d, read_info(d).streams, cell, cfg.runs.max_frames, cfg.runs.gt_stride)
             for d in datasets]
    gt = parts[0] if len(parts) == 1 else CellGroundTruth(np.concatenate([p.cell_ids for p in parts]),
                                                          np.concatenate([p.classes for p in parts]))
    return float(score_map(m.fused.cell_ids, m.fused.labels, gt).ami)


def _write_outputs(m: Mission, out: Path) -> None:
    f = m.fused
    cell = float(next(iter(m.snapshots.values())).cell_size)

    def save_fused(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, cell_ids=f.cell_ids, labels=f.labels, centres=cell_centres(f.cell_ids, cell))
    atomic_write(out / "fused.npz", save_fused)
    for name, s in m.snapshots.items():
        lm = s.local_map
        with open(out / "robots" / name / "map.npz", "wb") as fh:
            np.savez_compressed(fh, cell_ids=lm.cell_ids, own_labels=lm.labels(), centres=lm.coords,
                                team_labels=m.team_labels.get(name, np.full(len(lm.cell_ids), -1)))
    ami = m.report.get("ami")
    record(m, out / "mission.rrd", cell)
    plot_fused_map(f, cell, out / "fused.png", f"fused map: {len(m.snapshots)} robots, {len(f.cell_ids)} cells, "
                   f"{f.num_labels} labels" + ("" if ami is None else f", AMI {ami:.3f}"))


def _robot_track(r: _RobotSource, snap: Snapshot, team_labels: np.ndarray, every: int = 10, width: int = 160):
    """A robot's path (camera positions), every `every`-th colour image shrunk to `width` px, and its cells."""
    from eval.recording import RobotTrack
    poses, _ = read_poses(r.dataset / r.stream / "poses.csv")
    frames = sorted(poses)
    images = []
    for i in frames[::every]:
        bgr = cv2.imread(str(r.dataset / r.stream / "rgb" / f"{i:06d}.png"), cv2.IMREAD_COLOR)
        if bgr is not None:
            h = max(1, round(bgr.shape[0] * width / bgr.shape[1]))
            images.append((poses[i][0], cv2.cvtColor(cv2.resize(bgr, (width, h)), cv2.COLOR_BGR2RGB)))
    return RobotTrack(r.name, np.array([poses[i][0] for i in frames]),
                      np.array([poses[i][1][:3, 3] for i in frames]).reshape(-1, 3), images, snap, team_labels)


def record(m: Mission, path: Path, cell: float) -> None:
    """OUT/mission.rrd (a Rerun recording); without rerun-sdk installed, a logged skip, not a failed mission."""
    try:
        from eval.recording import record_mission
    except ImportError as e:
        log(f"no mission.rrd: rerun-sdk is not installed ({e})")
        return
    tracks = [_robot_track(r, m.snapshots[r.name], m.team_labels[r.name]) for r in m.robots]
    end = max((float(t.times[-1]) for t in tracks if len(t.times)), default=0.0)
    r = m.report
    series = {"cells_mapped": [(end, r["cells"])], "team_topics": [(end, r["team_topics"])],
              "bytes_up": [(end, r["bytes_per_exchange"]["up_per_robot"])],
              "bytes_down": [(end, r["bytes_per_exchange"]["down_per_robot"])]}
    if "ami" in r:
        series["ami"] = [(end, r["ami"])]
    record_mission(path, tracks, m.every_cell, cell, series)
