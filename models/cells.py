"""Depth cells: world points binned into cubes; a cell is a topic-model document.

Cell ids pack the three integer cube indices into one int64 (21 bits each, offset so negatives fit),
so maps from different robots share ids for the same piece of world.
"""
from __future__ import annotations

import numpy as np

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def cell_keys(xyz: np.ndarray, cell_size: float) -> np.ndarray:
    """Integer cube indices (N, 3) of world points (floor, so cells never straddle 0)."""
    if cell_size <= 0:
        raise ValueError(f"cell_size must be positive, got {cell_size}")
    return np.floor(np.asarray(xyz, dtype=np.float64) / cell_size).astype(np.int64)


def pack_cells(keys: np.ndarray) -> np.ndarray:
    keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    if keys.size and (np.abs(keys).max() >= _OFF):
        raise ValueError(f"cell index out of range ±{_OFF} (world too large for this cell size)")
    k = keys + _OFF
    return (k[:, 0] << (2 * _BITS)) | (k[:, 1] << _BITS) | k[:, 2]


def unpack_cells(ids: np.ndarray) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    return np.stack([(ids >> (2 * _BITS)) & _MASK, (ids >> _BITS) & _MASK, ids & _MASK], axis=1) - _OFF


def cell_centres(ids: np.ndarray, cell_size: float) -> np.ndarray:
    return (unpack_cells(ids).astype(np.float64) + 0.5) * cell_size


def neighbour_ids(ids: np.ndarray, radius: int = 1) -> np.ndarray:
    """(M, 6·radius) ids of the axis-aligned 'cross' neighbours (±1..radius along each axis), as ROST uses."""
    keys = unpack_cells(ids)
    return np.stack([pack_cells(keys + o) for o in _cross_offsets(radius)], axis=1)


def _cross_offsets(radius: int = 1) -> np.ndarray:
    """(6·radius, 3) offsets ±1..radius along each axis, in ± pairs (direction j's opposite is j ^ 1)."""
    offs = []
    for axis in range(3):
        for d in range(1, radius + 1):
            for s in (-1, 1):
                o = np.zeros(3, dtype=np.int64)
                o[axis] = s * d
                offs.append(o)
    return np.stack(offs)


def grid_neighbours(ids: np.ndarray, radius: int = 1) -> np.ndarray:
    """(M, 6·radius) row in `ids` of each cell's cross neighbours (neighbour_ids' order), -1 where that cell is
    not in `ids`: a map's neighbour table from its cell ids alone (what a snapshot carries)."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    if len(ids) == 0:
        return np.zeros((0, 6 * radius), np.int64)
    order = np.argsort(ids, kind="stable")
    nb = offset_ids(ids, _cross_offsets(radius))   # -1 past the packable range, never a neighbour
    pos = np.clip(np.searchsorted(ids[order], nb), 0, len(ids) - 1)
    return np.where((ids[order][pos] == nb) & (nb >= 0), order[pos], -1)


def offset_ids(ids: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(M, len(offsets)) ids of the cells at each offset (rows of 3 ints) from each cell; -1 where that cell lies
    outside the packable range. Packing is linear in the indices, so a shift is one addition."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    offsets = np.asarray(offsets, np.int64).reshape(-1, 3)
    delta = (offsets[:, 0] << (2 * _BITS)) + (offsets[:, 1] << _BITS) + offsets[:, 2]
    out = ids[:, None] + delta[None, :]
    keys, reach = unpack_cells(ids), np.abs(offsets).max(initial=0)
    edge = np.flatnonzero(np.abs(keys).max(axis=1, initial=0) >= _OFF - reach)  # only near the range's end
    if len(edge):
        shifted = keys[edge, None, :] + offsets[None, :, :]
        out[edge] = np.where((np.abs(shifted) < _OFF).all(axis=2), out[edge], -1)
    return out
