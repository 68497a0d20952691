"""The robot's stream as an IterableDataset: frames → words → per-frame cell counts (never labels)."""
from __future__ import annotations

import itertools
import logging
from typing import Callable, Iterable, Iterator, Union

from torch.utils.data import DataLoader, IterableDataset

from data.types import Frame
from models.cell_counts import CellConfig, count_frame_words
from models.words import WordExtractor

log = logging.getLogger(__name__)
FrameSource = Union[Iterable[Frame], Callable[[], Iterable[Frame]]]


class RobotStream(IterableDataset):
    """Yields one payload dict per frame, starting at stream position `start` (for resume).

    payload: position, index, t, stream, counts (CellCounts or None), skip (reason or ""), nan_skipped.
    """

    def __init__(self, frames: FrameSource, extractor: WordExtractor, cells: CellConfig, start: int = 0):
        super().__init__()
        self.frames, self.extractor, self.cells, self.start = frames, extractor, cells, start

    def _frames(self) -> Iterable[Frame]:
        src = self.frames() if callable(self.frames) else self.frames
        return itertools.islice(src, self.start, None)

    def __iter__(self) -> Iterator[dict]:
        V = self.extractor.vocab.size
        for pos, (fr, words) in enumerate(self.extractor.iter_words(self._frames()), start=self.start):
            item = {"position": pos, "index": int(fr.index), "t": float(fr.t), "stream": fr.stream,
                    "counts": None, "skip": "", "nan_skipped": words.nan_skipped}
            try:
                cc = count_frame_words(words, fr, V, self.cells)
            except ValueError as e:  # a bad frame is a counted, logged skip, not the end of the run
                log.warning("skipping %s", e)
                item["skip"] = "bad_frame"
            else:
                if len(cc.cell_ids) == 0:
                    item["skip"] = "no_depth"
                else:
                    item["counts"] = cc
            yield item


def _identity(batch):
    return batch


def stream_loader(stream: RobotStream) -> DataLoader:
    """One frame per 'batch', no collation (payloads hold sparse matrices), no worker processes (2 cores)."""
    return DataLoader(stream, batch_size=None, collate_fn=_identity, num_workers=0)
