"""Scoring: ground truth per cell (majority labelled class) and AMI/NMI of a map against it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from data.geometry import backproject, pixel_grid, pixel_index
from data.types import Frame
from eval.ami import adjusted_mutual_info, ami_nmi
from models.cells import cell_centres, cell_keys, offset_ids, pack_cells


@dataclass
class CellGroundTruth:
    """Sorted cell ids (M,) and the majority class (M,) of the labelled pixels that fall in each."""
    cell_ids: np.ndarray
    classes: np.ndarray

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Ground-truth class of each id, -1 where the cell has no labelled pixel."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(self.cell_ids) == 0:
            return np.full(len(ids), -1, dtype=np.int64)
        pos = np.clip(np.searchsorted(self.cell_ids, ids), 0, len(self.cell_ids) - 1)
        return np.where(self.cell_ids[pos] == ids, self.classes[pos], -1)


def load_ground_truth(path: str | Path) -> CellGroundTruth:
    """A ground-truth file (npz with cell_ids, classes), ids sorted; ValueError if it does not read."""
    try:
        z = np.load(path)
        ids, cls = z["cell_ids"].astype(np.int64), z["classes"].astype(np.int64)
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"cannot read ground truth {path}: {e}") from None
    order = np.argsort(ids)
    return CellGroundTruth(ids[order], cls[order])


def _frame_label_votes(frame: Frame, cell_size: float, stride: int = 4) -> np.ndarray:
    """(R, 3) rows (cell id, class, pixel count) for one frame's labelled pixels with depth."""
    if frame.labels is None:
        return np.zeros((0, 3), dtype=np.int64)
    uv = pixel_grid(frame.camera, stride)
    xyz, valid = backproject(frame.depth, frame.camera, frame.pose, uv)
    u, v = pixel_index(uv, frame.camera)  # the very pixel whose depth placed the point
    cls = frame.labels[v, u].astype(np.int64)
    keep = valid & (cls >= 0)
    if not keep.any():
        return np.zeros((0, 3), dtype=np.int64)
    ids = pack_cells(cell_keys(xyz[keep], cell_size))
    pairs, inv = unique_pairs(ids, cls[keep])
    return np.concatenate([pairs, np.bincount(inv, minlength=len(pairs))[:, None]], axis=1)


def unique_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.unique(np.stack([a, b], 1), axis=0, return_inverse=True), the same rows in the same order, by one
    lexsort instead of a sort of structured rows (which cost a trial of the protocol ~3 s and
    a paper world's ground truth ~7 s)."""
    order = np.lexsort((b, a))
    sa, sb = a[order], b[order]
    new = np.ones(len(a), bool)
    new[1:] = (sa[1:] != sa[:-1]) | (sb[1:] != sb[:-1])
    inv = np.empty(len(a), np.int64)
    inv[order] = np.cumsum(new) - 1
    return np.stack([sa[new], sb[new]], 1), inv


def majority_vote(votes: np.ndarray) -> CellGroundTruth:
    """Collapse (cell, class, count) rows into the majority class per cell (ties: lowest class id)."""
    if len(votes) == 0:
        return CellGroundTruth(np.zeros(0, np.int64), np.zeros(0, np.int64))
    pairs, inv = unique_pairs(votes[:, 0], votes[:, 1])
    counts = np.bincount(inv, weights=votes[:, 2])
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))  # by cell, most votes first, then class
    pairs = pairs[order]
    first = np.ones(len(pairs), dtype=bool)
    first[1:] = pairs[1:, 0] != pairs[:-1, 0]
    return CellGroundTruth(pairs[first, 0].copy(), pairs[first, 1].copy())


def cell_ground_truth(frames: Iterable[Frame], cell_size: float = 0.8, stride: int = 4) -> CellGroundTruth:
    """Ground truth per cell from labelled frames (frames without labels add nothing)."""
    chunks, pending = [], []
    for f in frames:
        pending.append(_frame_label_votes(f, cell_size, stride))
        if len(pending) >= 64:  # compact as we go so long streams stay small in memory
            chunks.append(_compact(np.concatenate(pending)))
            pending = []
    chunks.append(np.concatenate(pending) if pending else np.zeros((0, 3), np.int64))
    return majority_vote(_compact(np.concatenate(chunks)))


def _compact(votes: np.ndarray) -> np.ndarray:
    if len(votes) == 0:
        return votes
    pairs, inv = unique_pairs(votes[:, 0], votes[:, 1])
    return np.concatenate([pairs, np.bincount(inv, weights=votes[:, 2]).astype(np.int64)[:, None]], axis=1)


def _word_total_octiles(word_totals: np.ndarray) -> np.ndarray:
    """Each cell's octile (0..7) of the map's word totals: how often and how fully it was seen."""
    edges = np.quantile(word_totals, np.linspace(0, 1, 9)[1:-1])
    return np.searchsorted(edges, word_totals, side="right")


def viewing_leak(cell_ids: np.ndarray, labels: np.ndarray, word_totals: np.ndarray, gt: CellGroundTruth
                 ) -> tuple[float, float]:
    """(AMI(topic, word-total octile), AMI(class, word-total octile)) over the labelled cells of one map.

    Topics of terrain, not of viewing: the first should not exceed the second (labels explain, never choose)."""
    truth = gt.lookup(cell_ids)
    keep = truth >= 0
    if keep.sum() < 2:
        return 0.0, 0.0
    octile = _word_total_octiles(np.asarray(word_totals, np.float64)[keep])
    return adjusted_mutual_info(octile, np.asarray(labels)[keep]), adjusted_mutual_info(octile, truth[keep])


@dataclass
class _MapScore:
    ami: float
    nmi: float
    n_cells: int


def score_map(cell_ids: np.ndarray, labels: np.ndarray, gt: CellGroundTruth) -> _MapScore:
    """AMI (average_method='max', as Sunshine scores) and NMI of map labels against per-cell ground truth.

    Cells with no ground truth are left out; duplicate cells (several robots) are each scored, as the paper does.
    """
    labels = np.asarray(labels)
    if len(labels) != len(cell_ids):
        raise ValueError(f"{len(cell_ids)} cell ids but {len(labels)} labels")
    truth = gt.lookup(cell_ids)
    keep = truth >= 0
    if keep.sum() < 2:
        return _MapScore(0.0, 0.0, int(keep.sum()))
    t, p = truth[keep], labels[keep]
    ami, nmi = ami_nmi(t, p)   # scikit-learn's scores, 9× faster (eval/ami.py)
    return _MapScore(float(np.nan_to_num(ami)), float(np.nan_to_num(nmi)), int(keep.sum()))


def leak_summary(snaps, gt: CellGroundTruth, labels=None) -> dict:
    """Mean over robots of AMI(topic, word-total octile) and AMI(class, word-total octile); `labels` (one array per
    snapshot) replaces the robots' own topics."""
    snaps = list(snaps)
    labels = [s.local_map.labels() for s in snaps] if labels is None else labels
    pairs = [viewing_leak(s.local_map.cell_ids, lab, s.local_map.word_totals, gt) for s, lab in zip(snaps, labels)]
    return {"topic": float(np.mean([p[0] for p in pairs])), "class": float(np.mean([p[1] for p in pairs]))}


def error_ratio(team_ami: float, single_amis: Sequence[float]) -> float | None:
    """(1 − team AMI) ÷ (1 − the best single robot's AMI): below 1, the team maps better than its best member.
    None where it is undefined: no finite single score, a non-finite team score, or a perfect single robot."""
    singles = [float(a) for a in single_amis if a is not None and np.isfinite(a)]
    if not singles or team_ami is None or not np.isfinite(team_ami) or max(singles) >= 1.0:
        return None
    return float((1.0 - team_ami) / (1.0 - max(singles)))


def track_axes(cell_ids: np.ndarray, cell_size: float, tracks: Sequence[np.ndarray]) -> np.ndarray:
    """(M,) the axis the robots travelled along at each cell: 0 = x, 1 = y, -1 = no track. Each cell takes the
    direction of travel (central difference of positions) at the nearest moving pose, in x–y, over every track
    ((F, 2) positions in time order): the camera looks down, so the robot that passed nearest is the one that mapped
    the cell."""
    pos, axis = [], []
    for t in tracks:
        t = np.asarray(t, np.float64).reshape(-1, 2)
        if len(t) < 2:
            continue
        step = np.abs(np.gradient(t, axis=0))
        moving = step.max(axis=1) > 0   # a robot standing still has no direction
        pos.append(t[moving])
        axis.append(np.argmax(step[moving], axis=1))
    ids = np.asarray(cell_ids, np.int64).reshape(-1)
    if not pos or not sum(len(p) for p in pos) or len(ids) == 0:
        return np.full(len(ids), -1, np.int64)
    _, nearest = cKDTree(np.concatenate(pos)).query(cell_centres(ids, cell_size)[:, :2])
    return np.concatenate(axis)[nearest].astype(np.int64)


def speckle(cell_ids: np.ndarray, labels: np.ndarray, truth: np.ndarray, axes: np.ndarray | None = None) -> dict:
    """Of all pairs of neighbouring cells (±1 in x or y, same z) of the same true class, the share whose labels
    differ ("all"), and the same over the pairs whose step runs along ("along") or across ("across") the robots'
    track at the pair's lower cell (`axes`: track_axes, 0 = x, 1 = y, -1 = none). One label per cell (a fused
    map's `deduplicated()`); cells with truth < 0 are left out. "pairs": how many pairs each share counts; a
    share over no pair is None."""
    ids, labels, truth = (np.asarray(a, np.int64).reshape(-1) for a in (cell_ids, labels, truth))
    axes = np.full(len(ids), -1, np.int64) if axes is None else np.asarray(axes, np.int64).reshape(-1)
    if not len(ids) == len(labels) == len(truth) == len(axes):
        raise ValueError(f"speckle: {len(ids)} cell ids, {len(labels)} labels, {len(truth)} true classes, "
                         f"{len(axes)} track axes: one of each per cell")
    order = np.argsort(ids, kind="stable")
    if len(ids) and (np.diff(ids[order]) == 0).any():
        raise ValueError("speckle: duplicate cell ids; give one label per world cell (FusedMap.deduplicated())")
    differ, along, across = [], [], []
    for step in (0, 1):   # +1 in x, +1 in y: each neighbouring pair once
        nb = offset_ids(ids, np.eye(3, dtype=np.int64)[step][None])[:, 0]
        j = order[np.clip(np.searchsorted(ids[order], nb), 0, max(len(ids) - 1, 0))]
        i = np.flatnonzero((nb >= 0) & (ids[j] == nb) & (truth >= 0) & (truth == truth[j]))
        differ.append(labels[i] != labels[j[i]])
        along.append(axes[i] == step)
        across.append(axes[i] == 1 - step)
    differ, along, across = (np.concatenate(a) for a in (differ, along, across))

    def share(keep: np.ndarray) -> float | None:
        return float(differ[keep].mean()) if keep.any() else None
    return {"all": share(np.ones(len(differ), bool)), "along": share(along), "across": share(across),
            "pairs": {"all": int(len(differ)), "along": int(along.sum()), "across": int(across.sum())}}
