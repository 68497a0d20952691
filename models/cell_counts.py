"""Words + depth + pose → per-cell word counts; a CellMap accumulates them as cells are revisited."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from data.geometry import backproject, pixel_index
from data.types import Frame
from models.cells import cell_centres, cell_keys, neighbour_ids, pack_cells
from models.words import Words


@dataclass(frozen=True)
class CellConfig:
    cell_size: float = 0.8      # metres (the paper's Sunshine setting)
    neighbour_radius: int = 1   # ROST 'cross' neighbourhood fed to the encoder
    min_depth: float = 0.05     # metres; nearer/farther returns are treated as no depth
    max_depth: float = 30.0


@dataclass
class CellCounts:
    """Cells touched by some words: packed ids (M,), centres (M, 3), counts (M, V) CSR."""
    cell_ids: np.ndarray
    coords: np.ndarray
    counts: sp.csr_matrix


def pixels_to_world(pixels: np.ndarray, frame: Frame, cfg: CellConfig) -> tuple[np.ndarray, np.ndarray]:
    """World points of pixel centres (N, 2) and the mask of those with usable depth (the cells' depth limits)."""
    xyz, valid = backproject(frame.depth, frame.camera, frame.pose, pixels)
    u, v = pixel_index(pixels, frame.camera)   # the pixel backproject read each one's depth from
    z = frame.depth[v, u]
    valid &= (z >= cfg.min_depth) & (z <= cfg.max_depth)
    return xyz, valid


def count_frame_words(words: Words, frame: Frame, vocab_size: int, cfg: CellConfig = CellConfig()) -> CellCounts:
    """Bin one frame's words into depth cells. Words without depth are dropped (an all-invalid frame → 0 cells)."""
    if frame.depth.shape != frame.rgb.shape[:2]:
        raise ValueError(f"frame {frame.stream}:{frame.index}: depth {frame.depth.shape} does not match rgb "
                         f"{frame.rgb.shape[:2]}")
    if frame.depth.shape != (frame.camera.height, frame.camera.width):
        raise ValueError(f"frame {frame.stream}:{frame.index}: depth {frame.depth.shape} does not match its camera "
                         f"{frame.camera.width}x{frame.camera.height}")
    if not np.isfinite(frame.pose).all():
        raise ValueError(f"frame {frame.stream}:{frame.index}: pose has non-finite values")
    if len(words.ids) and (words.ids.min() < 0 or words.ids.max() >= vocab_size):
        raise ValueError(f"frame {frame.stream}:{frame.index}: word ids outside [0, {vocab_size})")
    xyz, valid = pixels_to_world(words.pixels, frame, cfg)
    ids = pack_cells(cell_keys(xyz[valid], cfg.cell_size))
    uniq, inv = np.unique(ids, return_inverse=True)
    w = np.ones(len(inv), np.float32) if words.weights is None else words.weights[valid].astype(np.float32)
    counts = sp.csr_matrix((w, (inv, words.ids[valid])),
                           shape=(len(uniq), vocab_size))
    counts.sum_duplicates()
    return CellCounts(uniq, cell_centres(uniq, cfg.cell_size), counts)


def _slot_indices(starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat positions of the ranges [starts[i], starts[i] + lengths[i]) and, for each, its range number i."""
    lengths = np.asarray(lengths, np.int64)
    owner = np.repeat(np.arange(len(lengths)), lengths)
    first = np.cumsum(lengths) - lengths
    return np.asarray(starts, np.int64)[owner] + (np.arange(len(owner)) - first[owner]), owner


class CellMap:
    """All cells a robot has seen, with sparse accumulated counts.

    A cell's stored words live in one slot of a flat arena (word ids + counts); a slot that overflows moves to
    the arena's end with twice the room. Id → row is a dict, so a frame costs what its own cells cost, however
    large the map: no re-sorting, no copy of every cell, memory proportional to the stored words."""

    def __init__(self, vocab_size: int, cell_size: float, capacity: int = 1024, radius: int = 1):
        self.V, self.cell_size, self.radius = vocab_size, cell_size, radius
        self._n, self._used = 0, 0
        self._ids = np.zeros(capacity, np.int64)
        self._start = np.zeros(capacity, np.int64)
        self._len = np.zeros(capacity, np.int64)
        self._cap = np.zeros(capacity, np.int64)
        self._totals = np.zeros(capacity, np.float64)
        self._words = np.zeros(capacity * 8, np.int32)
        self._vals = np.zeros(capacity * 8, np.float32)
        self._freq = np.zeros(vocab_size, np.float64)      # every word's total over the map (decoder start)
        self._row: dict[int, int] = {}
        self._nb = np.full((capacity, 6 * radius), -1, np.int64)   # rows of each cell's cross neighbours (-1: none)
        self._sorted: tuple[np.ndarray, np.ndarray] | None = None   # for bulk look-ups (documents of every cell)

    def __len__(self) -> int:
        return self._n

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self._n]

    @property
    def nnz(self) -> int:
        return int(self._len[: self._n].sum())

    def rows_of(self, ids: np.ndarray) -> np.ndarray:
        """Row index of each id, -1 for cells not in the map."""
        ids = np.asarray(ids, np.int64)
        if ids.size > 4096 and self._n:   # bulk: one sort of the map serves many queries
            if self._sorted is None:
                order = np.argsort(self.ids, kind="stable")
                self._sorted = (self.ids[order], order)
            sids, order = self._sorted
            pos = np.clip(np.searchsorted(sids, ids), 0, len(sids) - 1)
            return np.where(sids[pos] == ids, order[pos], -1)
        get = self._row.get
        return np.fromiter((get(k, -1) for k in ids.ravel().tolist()), np.int64, ids.size).reshape(ids.shape)

    @staticmethod
    def _grown(a: np.ndarray, need: int) -> np.ndarray:
        if need <= len(a):
            return a
        out = np.zeros(max(2 * len(a), need), a.dtype)
        out[: len(a)] = a
        return out

    def _new_rows(self, ids: np.ndarray) -> np.ndarray:
        start, n = self._n, len(ids)
        for name in ("_ids", "_start", "_len", "_cap", "_totals"):
            setattr(self, name, self._grown(getattr(self, name), start + n))
        self._ids[start: start + n] = ids
        self._row.update(zip(ids.tolist(), range(start, start + n)))
        self._n += n
        self._sorted = None
        rows = np.arange(start, start + n)
        self.link_neighbours(rows)
        return rows

    def link_neighbours(self, rows: np.ndarray) -> None:
        """Fill the neighbour table for new cells, and point their neighbours back at them (offsets come in
        ± pairs, so direction j's opposite is j ^ 1): a frame costs its new cells, not the map."""
        if self.radius <= 0:
            return
        if len(self._nb) < self._n:
            grown = np.full((max(2 * len(self._nb), self._n), self._nb.shape[1]), -1, np.int64)
            grown[: len(self._nb)] = self._nb
            self._nb = grown
        nb = self.rows_of(neighbour_ids(self._ids[rows], self.radius))
        self._nb[rows] = nb
        r, j = np.nonzero(nb >= 0)
        self._nb[nb[r, j], j ^ 1] = rows[r]

    def _alloc(self, sizes: np.ndarray) -> np.ndarray:
        """Arena starts of new slots of these sizes, at the arena's end."""
        starts = self._used + np.cumsum(sizes) - sizes
        self._used += int(sizes.sum())
        self._words = self._grown(self._words, self._used)
        self._vals = self._grown(self._vals, self._used)
        return starts

    def add(self, cc: CellCounts) -> np.ndarray:
        """Accumulate a frame's counts; returns the map rows it touched (cc.cell_ids must be unique)."""
        rows = self.rows_of(cc.cell_ids)
        new = rows < 0
        if new.any():
            rows[new] = self._new_rows(cc.cell_ids[new])
        coo = cc.counts.tocoo()
        self.merge_into_slots(rows, coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data.astype(np.float32))
        return rows

    def merge_into_slots(self, rows: np.ndarray, owner: np.ndarray, words: np.ndarray, vals: np.ndarray) -> None:
        """Add (owner → rows[owner], word, count) entries to the slots of `rows` (unique), in place when they fit."""
        old_pos, old_owner = _slot_indices(self._start[rows], self._len[rows])
        key = np.concatenate([old_owner * self.V + self._words[old_pos], owner * self.V + words])
        uniq, inv = np.unique(key, return_inverse=True)
        summed = np.bincount(inv, weights=np.concatenate([self._vals[old_pos], vals])).astype(np.float32)
        u_owner = uniq // self.V
        new_len = np.bincount(u_owner, minlength=len(rows))
        move = new_len > self._cap[rows]
        if move.any():
            room = np.maximum(2 * new_len[move], 4)
            self._start[rows[move]] = self._alloc(room)
            self._cap[rows[move]] = room
        pos, _ = _slot_indices(self._start[rows], new_len)
        self._words[pos] = (uniq % self.V).astype(np.int32)
        self._vals[pos] = summed
        self._len[rows] = new_len
        np.add.at(self._totals, rows[owner], vals)
        np.add.at(self._freq, words, vals)

    def dense(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), V) float32 counts of these rows."""
        rows = np.asarray(rows, np.int64)
        out = np.zeros((len(rows), self.V), np.float32)
        pos, owner = _slot_indices(self._start[rows], self._len[rows])
        out[owner, self._words[pos]] = self._vals[pos]
        return out

    def csr(self, rows: np.ndarray | None = None) -> sp.csr_matrix:
        """(len(rows), V) float32 counts of these rows (default: every cell, in map order), a compact copy."""
        rows = np.arange(self._n) if rows is None else np.asarray(rows, np.int64)
        lengths = self._len[rows]
        pos, _ = _slot_indices(self._start[rows], lengths)
        indptr = np.concatenate([[0], np.cumsum(lengths)])
        return sp.csr_matrix((self._vals[pos], self._words[pos], indptr), shape=(len(rows), self.V))

    def word_totals(self) -> np.ndarray:
        return self._totals[: self._n].astype(np.float32)

    def word_frequency(self) -> np.ndarray:
        """(V,) every word's count summed over the map."""
        return self._freq.astype(np.float32)

    def neighbour_counts(self, rows: np.ndarray, radius: int) -> np.ndarray:
        """Summed counts (len(rows), V) of each cell's cross neighbours that are in the map."""
        if radius <= 0 or len(rows) == 0:
            return np.zeros((len(rows), self.V), np.float32)
        nb = self._nb[rows] if radius == self.radius else self.rows_of(neighbour_ids(self.ids[rows], radius))
        hit_row, hit_col = np.nonzero(nb >= 0)
        src = nb[hit_row, hit_col]
        pos, owner = _slot_indices(self._start[src], self._len[src])
        flat = hit_row[owner] * self.V + self._words[pos]
        n = len(rows) * self.V
        return np.bincount(flat, weights=self._vals[pos], minlength=n).astype(np.float32).reshape(len(rows), self.V)

    def documents(self, radius: int, neighbour_weight: float) -> sp.csr_matrix:
        """(M, V) CSR: every cell's words plus `neighbour_weight` × its cross neighbours' (the topic model's
        document)."""
        x = self.csr()
        if not neighbour_weight or radius <= 0 or self._n == 0:
            return x
        nb = self._nb[: self._n] if radius == self.radius else self.rows_of(neighbour_ids(self.ids, radius))
        r, c = np.nonzero(nb >= 0)
        adj = sp.csr_matrix((np.full(len(r), neighbour_weight, np.float32), (r, nb[r, c])), shape=(self._n, self._n))
        return (x + adj @ x).tocsr()

    def coords(self) -> np.ndarray:
        return cell_centres(self.ids, self.cell_size)

    # --- checkpoint state: ids in row order + the counts as CSR arrays -----------------------------------------
    def state(self) -> dict:
        x = self.csr()
        return {"ids": self.ids.copy(), "indptr": x.indptr.astype(np.int64), "indices": x.indices.astype(np.int32),
                "data": x.data.astype(np.float32), "V": self.V, "cell_size": self.cell_size, "radius": self.radius}

    @classmethod
    def from_state(cls, st: dict) -> "CellMap":
        ids = np.asarray(st["ids"], np.int64)
        m = cls(int(st["V"]), float(st["cell_size"]), capacity=max(1024, len(ids)), radius=int(st.get("radius", 1)))
        if "counts" in st:   # an older checkpoint's dense counts
            x = sp.csr_matrix(np.asarray(st["counts"], np.float32))
        else:
            x = sp.csr_matrix((st["data"], st["indices"], st["indptr"]), shape=(len(ids), m.V))
        m.extend(ids, x)
        return m

    def extend(self, ids: np.ndarray, counts: sp.csr_matrix) -> np.ndarray:
        """Add counts (len(ids), V) for these ids, which may repeat (summed; new cells in first-seen order)."""
        ids = np.asarray(ids, np.int64)
        uniq, first, inv = np.unique(ids, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")            # first-seen order, as frame by frame
        rank = np.empty(len(uniq), np.int64)
        rank[order] = np.arange(len(uniq))
        coo = sp.csr_matrix(counts).tocoo()
        merged = sp.csr_matrix((coo.data, (rank[inv[coo.row]], coo.col)), shape=(len(uniq), self.V))
        merged.sum_duplicates()
        return self.add(CellCounts(uniq[order], cell_centres(uniq[order], self.cell_size), merged))
