"""Where robots' maps disagree on one cell, a vote over the cell's neighbourhood (FusionConfig.shared_cell_vote).

With navigation drift, two robots that saw the same ground place it on different cells, so a cell several robots
hold can carry different labels: each robot's terrain, misregistered by its drift. The fused map keeps every
robot's row and each is scored, so a disagreement costs twice. This step relabels only those rows: every robot's row
of a cell whose robots disagree takes the label with the largest word weight over all rows in the cell's 3×3×3 block
(all robots). Label-free; a cell one robot holds, or several robots agree on, is left as it is, so with disjoint
parts nothing moves. Off by default: it lifts overlapping maps with or without drift alike (docs/robustness.md).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from models.cells import offset_ids

__all__ = ["vote_shared_cells"]

# the cell itself and every neighbour in the 3×3×3 block around it
_BLOCK = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], np.int64)


def _disagreeing_cells(inv: np.ndarray, labels: np.ndarray, n_cells: int) -> np.ndarray:
    """(n_cells,) bool: the cells whose rows carry more than one label."""
    first = np.full(n_cells, -1, np.int64)
    first[inv[::-1]] = labels[::-1]              # one label of each cell (its first row's)
    out = np.zeros(n_cells, bool)
    out[inv[labels != first[inv]]] = True
    return out


def vote_shared_cells(cell_ids: np.ndarray, labels: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """A fused map's labels (one per row: a robot's cell), those of every cell its robots label differently replaced
    by the block's vote (labels weighted by the rows' word totals)."""
    if len(labels) == 0:
        return labels
    cells, inv = np.unique(cell_ids, return_inverse=True)
    todo = np.flatnonzero(_disagreeing_cells(inv, labels, len(cells)))
    if len(todo) == 0:
        return labels
    names, lab = np.unique(labels, return_inverse=True)
    table = sp.csr_matrix((np.asarray(weights, np.float64) + 1e-9, (inv, lab)), shape=(len(cells), len(names)))
    nb = offset_ids(cells[todo], _BLOCK)
    pos = np.clip(np.searchsorted(cells, nb), 0, len(cells) - 1)
    hit = (cells[pos] == nb) & (nb >= 0)
    rows = np.repeat(np.arange(len(todo)), hit.sum(axis=1))
    block = sp.csr_matrix((np.ones(len(rows)), (rows, pos[hit])), shape=(len(todo), len(cells)))
    winner = np.zeros(len(cells), np.int64)
    winner[todo] = np.asarray((block @ table).argmax(axis=1)).ravel()
    change = np.isin(inv, todo)
    out = np.array(labels, copy=True)
    out[change] = names[winner[inv[change]]]
    return out
