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


def words_to_world(words: Words, frame: Frame, cfg: CellConfig) -> tuple[np.ndarray, np.ndarray]:
    """World points of each word's pixel and the mask of words with usable depth."""
    xyz, valid = backproject(frame.depth, frame.camera, frame.pose, words.pixels)
    u, v = pixel_index(words.pixels, frame.camera)   # the pixel backproject read each word's depth from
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
    xyz, valid = words_to_world(words, frame, cfg)
    ids = pack_cells(cell_keys(xyz[valid], cfg.cell_size))
    uniq, inv = np.unique(ids, return_inverse=True)
    counts = sp.csr_matrix((np.ones(len(inv), np.float32), (inv, words.ids[valid])),
                           shape=(len(uniq), vocab_size))
    counts.sum_duplicates()
    return CellCounts(uniq, cell_centres(uniq, cfg.cell_size), counts)


class CellMap:
    """All cells a robot has seen: dense accumulated counts (rows grow by doubling), lookup by packed id."""

    def __init__(self, vocab_size: int, cell_size: float, capacity: int = 1024):
        self.V, self.cell_size = vocab_size, cell_size
        self.ids = np.zeros(0, np.int64)
        self._counts = np.zeros((capacity, vocab_size), np.float32)
        self._sorted: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def counts(self) -> np.ndarray:
        return self._counts[: len(self.ids)]

    def rows_of(self, ids: np.ndarray) -> np.ndarray:
        """Row index of each id, -1 for cells not in the map."""
        if self._sorted is None:
            order = np.argsort(self.ids, kind="stable")
            self._sorted = (self.ids[order], order)
        sids, order = self._sorted
        ids = np.asarray(ids, np.int64)
        if len(sids) == 0:
            return np.full(ids.shape, -1, np.int64)
        pos = np.clip(np.searchsorted(sids, ids), 0, len(sids) - 1)
        return np.where(sids[pos] == ids, order[pos], -1)

    def add(self, cc: CellCounts) -> np.ndarray:
        """Accumulate a frame's counts; returns the map rows it touched."""
        rows = self.rows_of(cc.cell_ids)
        new = rows < 0
        n_new = int(new.sum())
        if n_new:
            start = len(self.ids)
            if start + n_new > len(self._counts):
                grown = np.zeros((max(2 * len(self._counts), start + n_new), self.V), np.float32)
                grown[:start] = self._counts[:start]
                self._counts = grown
            rows[new] = np.arange(start, start + n_new)
            self.ids = np.concatenate([self.ids, cc.cell_ids[new]])
            self._sorted = None
        coo = cc.counts.tocoo()
        np.add.at(self._counts, (rows[coo.row], coo.col), coo.data)
        return rows

    def neighbour_counts(self, rows: np.ndarray, radius: int) -> np.ndarray:
        """Summed counts (len(rows), V) of each cell's cross neighbours that are in the map."""
        out = np.zeros((len(rows), self.V), np.float32)
        if radius <= 0 or len(rows) == 0:
            return out
        nb = self.rows_of(neighbour_ids(self.ids[rows], radius).reshape(-1)).reshape(len(rows), -1)
        for j in range(nb.shape[1]):
            hit = nb[:, j] >= 0
            out[hit] += self._counts[nb[hit, j]]
        return out

    def documents(self, radius: int, neighbour_weight: float, chunk: int = 4096) -> np.ndarray:
        """(M, V) every cell's words plus `neighbour_weight` × its cross neighbours' (the topic model's document)."""
        out = self.counts.copy()
        if neighbour_weight and radius > 0:
            for s in range(0, len(self), chunk):
                rows = np.arange(s, min(s + chunk, len(self)))
                out[rows] += neighbour_weight * self.neighbour_counts(rows, radius)
        return out

    def coords(self) -> np.ndarray:
        return cell_centres(self.ids, self.cell_size)

    # --- checkpoint state --------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"ids": self.ids.copy(), "counts": self.counts.copy(), "V": self.V, "cell_size": self.cell_size}

    @classmethod
    def from_state(cls, st: dict) -> "CellMap":
        m = cls(int(st["V"]), float(st["cell_size"]), capacity=max(1024, len(st["ids"])))
        m.ids = np.asarray(st["ids"], np.int64)
        m._counts[: len(m.ids)] = st["counts"]
        return m
