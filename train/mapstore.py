"""Incremental checkpoints of a robot's cell map: a base file plus the frames' counts since, one file per checkpoint.

Copying the whole map into every checkpoint costs what the map costs, so a long mission would spend more and
more of each frame saving. Here a checkpoint writes only the counts added since the previous one; when those
segments together hold more stored words than the base, a new base replaces them all, so the work per frame stays
constant on average (amortised) and the files stay within about twice the map's own size. The Lightning checkpoint
lists the files it needs; a file is deleted only once no durable checkpoint lists it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.sparse as sp

from data.atomic_files import atomic_write
from models.cell_counts import CellCounts, CellMap


def _write_npz(path: Path, arrays: dict) -> None:
    atomic_write(path, lambda p: np.savez(open(p, "wb"), **arrays))


def _read_map_file(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"cell map file {path} is unreadable: {type(e).__name__}: {e}") from None


class MapJournal:
    """The map's files under `folder`: `base-<frames>.npz` (CellMap.state) and `seg-<frames>.npz` (ids, CSR)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.files: list[str] = []          # what the newest checkpoint lists
        self._durable: list[str] = []       # what the checkpoint before it listed (may still be on disk as latest)
        self.base_nnz, self.segment_nnz = 0, 0
        self._ids: list[np.ndarray] = []
        self._counts: list[sp.csr_matrix] = []

    def record(self, cc: CellCounts) -> None:
        """A frame's counts, added to the map since the last checkpoint."""
        self._ids.append(cc.cell_ids)
        self._counts.append(cc.counts)

    def save(self, cmap: CellMap, frames: int) -> list[str]:
        """Write what the checkpoint at `frames` needs; returns the file list to store in it."""
        pending = sum(int(c.nnz) for c in self._counts)
        if not self.files or self.segment_nnz + pending > self.base_nnz:
            name = f"base-{frames:09d}.npz"
            _write_npz(self.folder / name, cmap.state())
            files, self.base_nnz, self.segment_nnz = [name], cmap.nnz, 0
        elif pending:
            name = f"seg-{frames:09d}.npz"
            x = sp.vstack(self._counts).tocsr()
            _write_npz(self.folder / name, {"ids": np.concatenate(self._ids), "indptr": x.indptr, "indices": x.indices,
                                           "data": x.data.astype(np.float32)})
            files, self.segment_nnz = self.files + [name], self.segment_nnz + pending
        else:
            files = list(self.files)
        self._ids, self._counts = [], []
        self._durable, self.files = self.files, files
        self.prune()
        return files

    def prune(self) -> None:
        """Delete files that neither the newest nor the previous checkpoint lists."""
        keep = set(self.files) | set(self._durable)
        for p in self.folder.glob("*.npz"):
            if p.name not in keep:
                p.unlink(missing_ok=True)

    def load(self, files: list[str], vocab_size: int, cell_size: float) -> CellMap:
        """The map a checkpoint's file list describes; the journal continues from it."""
        if not files or not files[0].startswith("base-"):
            raise ValueError(f"checkpoint map files {files} do not start with a base file")
        base = _read_map_file(self.folder / files[0])
        cmap = CellMap.from_state(dict(base, V=vocab_size, cell_size=cell_size))
        self.base_nnz, self.segment_nnz = cmap.nnz, 0
        for name in files[1:]:
            z = _read_map_file(self.folder / name)
            x = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=(len(z["ids"]), vocab_size))
            cmap.extend(z["ids"], x)
            self.segment_nnz += int(x.nnz)
        self.files, self._durable = list(files), list(files)
        return cmap
