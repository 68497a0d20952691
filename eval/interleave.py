"""Merge labels that interleave in space: one terrain that the team split over two topics.

Two topics of one terrain are mixed cell by cell over the same ground (a texture with two looks); two terrains meet
along a boundary. So the share of a label's neighbour contacts that touch the other label is large for the first
(≈ its share of the area they cover together) and small for the second (a boundary against an area). Label-free:
it reads only the map's cells and labels. Defaults: docs/decisions/interleave.md.
"""
from __future__ import annotations

import hashlib
import numpy as np

from models.cells import offset_ids

# every neighbour of a cell in the 3×3×3 block around it
_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                     if (dx, dy, dz) != (0, 0, 0)], np.int64)


def _neighbour_pairs(cell_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): every ordered pair of neighbouring cells, as indices into `cell_ids` (unique). The methods of one
    trial fuse the same cells, so the last few answers are kept (keyed by the ids' bytes)."""
    ids = np.ascontiguousarray(cell_ids, np.int64)
    key = hashlib.blake2b(ids.tobytes(), digest_size=16).digest()
    if key not in _PAIRS:
        order = np.argsort(ids)
        sorted_ids = ids[order]
        nb = offset_ids(ids, _OFFSETS).ravel()
        pos = np.minimum(np.searchsorted(sorted_ids, nb), len(ids) - 1)
        hit = np.flatnonzero((sorted_ids[pos] == nb) & (nb >= 0))
        if len(_PAIRS) >= 8:
            _PAIRS.pop(next(iter(_PAIRS)))
        _PAIRS[key] = (hit // len(_OFFSETS), order[pos[hit]])
    return _PAIRS[key]


_PAIRS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def label_contacts(cell_ids: np.ndarray, labels: np.ndarray, num_labels: int) -> np.ndarray:
    """(L, L) counts of neighbouring cell pairs by label (each ordered pair once; one label per cell)."""
    if len(cell_ids) == 0:
        return np.zeros((num_labels, num_labels))
    i, j = _neighbour_pairs(cell_ids)
    flat = labels[i] * num_labels + labels[j]
    return np.bincount(flat, minlength=num_labels * num_labels).reshape(num_labels, num_labels).astype(np.float64)


def interleaving(contacts: np.ndarray) -> np.ndarray:
    """(L, L): the contacts between two labels over the contacts of the smaller one (diagonal 0)."""
    total = contacts.sum(axis=1)
    mix = contacts / np.maximum(np.minimum.outer(total, total), 1.0)
    np.fill_diagonal(mix, 0.0)
    return mix


def interleaved_groups(cell_ids: np.ndarray, labels: np.ndarray, threshold: float, min_share: float) -> np.ndarray:
    """Label → merged label (the smallest id of its group): labels that each hold ≥ `min_share` of the cells and
    interleave by ≥ `threshold` are joined, transitively (union-find). Cells must be unique."""
    labels = np.asarray(labels, np.int64)
    num = int(labels.max()) + 1 if len(labels) else 0
    parent = np.arange(num)
    if num < 2 or threshold <= 0:
        return parent
    big = np.bincount(labels, minlength=num) >= min_share * len(labels)
    mix = interleaving(label_contacts(cell_ids, labels, num))
    root = lambda a: a if parent[a] == a else root(parent[a])  # noqa: E731
    for a, b in zip(*np.nonzero(np.triu(mix >= threshold, 1) & big[:, None] & big[None, :])):
        ra, rb = root(a), root(b)
        parent[max(ra, rb)] = min(ra, rb)
    return np.array([root(a) for a in range(num)], np.int64)


def interleave_table(fused, threshold: float, min_share: float, num_labels: int) -> np.ndarray:
    """Label → merged label (0..num_labels-1) for a fused map (eval.fusion.FusedMap; several robots may hold one
    cell), judged on its one-label-per-cell view. Not compacted (eval.fusion.compact_tables does that)."""
    num = num_labels
    if threshold <= 0 or num < 2 or len(fused.labels) == 0:
        return np.arange(num)
    one = fused.deduplicated()
    table = interleaved_groups(one.cell_ids, one.labels, threshold, min_share)
    return np.concatenate([table, np.arange(len(table), num)])
