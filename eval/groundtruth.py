"""Ground truth per cell: the majority labelled class over every stream, cached beside the runs; the robots' tracks."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from data.atomic_files import atomic_write
from data.dataset import read_info, read_poses
from eval.metrics import CellGroundTruth, cell_ground_truth, load_ground_truth
from eval.runcache import DatasetRuns, RunConfig, all_frames


def ground_truth_from_dataset(dataset: Path, streams: list[str], cell_size: float, max_frames: int | None = None,
                              stride: int = 4) -> CellGroundTruth:
    """Majority labelled class per cell over these streams pooled, from depth, poses and labels (no colour image is
    read): what the experiment, the fleet demo and the bandwidth bench score maps against. Cells are placed by the
    true poses (poses_true.csv) where a stream records its robot's drifting estimate apart: a robot's map is scored
    where it believes each cell is, against the truth there."""
    return cell_ground_truth(all_frames(dataset, streams, max_frames, rgb=False, true_poses=True), cell_size, stride)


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


def robot_tracks(dataset: Path, streams: list[str], max_frames: int | None = None) -> list[np.ndarray]:
    """Each stream's camera positions in x–y, (F, 2) in frame order (its first `max_frames`, as the robots ran):
    where the speckle's along / across split reads the direction of travel."""
    tracks = []
    for s in streams:
        poses, _ = read_poses(Path(dataset) / s / "poses.csv")
        rows = [poses[f][1][:2, 3] for f in sorted(poses)][:max_frames]
        tracks.append(np.asarray(rows, np.float64).reshape(-1, 2))
    return tracks
