"""The robot's stream as an IterableDataset: frames → words → per-frame cell counts (never labels)."""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Optional, Union

from torch.utils.data import DataLoader, IterableDataset

from data.types import Frame
from models.cell_counts import CellConfig, CellCounts, count_frame_words
from models.words import WordExtractor

log = logging.getLogger(__name__)
FrameSource = Union[Iterable[Frame], Callable[[], Iterable[Frame]]]


@dataclass   # not frozen: Lightning's batch transfer rebuilds dataclasses and refuses frozen ones
class FramePayload:
    """What the stream hands the module for one frame: its position in the stream (resume), the frame's index and
    time, its cell counts (None when skipped, with the reason: "no_depth" or "bad_frame") and how many feature
    locations were dropped as non-finite."""
    position: int
    index: int
    t: float
    stream: str
    counts: Optional[CellCounts] = None
    skip: str = ""
    nan_skipped: int = 0


class RobotStream(IterableDataset):
    """Yields one FramePayload per frame, starting at stream position `start` (for resume)."""

    def __init__(self, frames: FrameSource, extractor: WordExtractor, cells: CellConfig, start: int = 0):
        super().__init__()
        self.frames, self.extractor, self.cells, self.start = frames, extractor, cells, start

    def _frames(self) -> Iterable[Frame]:
        src = self.frames() if callable(self.frames) else self.frames
        return itertools.islice(src, self.start, None)

    def __iter__(self) -> Iterator[FramePayload]:
        V = self.extractor.vocab.size
        for pos, (fr, words) in enumerate(self.extractor.iter_words(self._frames()), start=self.start):
            head = dict(position=pos, index=int(fr.index), t=float(fr.t), stream=fr.stream,
                        nan_skipped=int(words.nan_skipped))
            try:
                cc = count_frame_words(words, fr, V, self.cells)
            except ValueError as e:  # a bad frame is a counted, logged skip, not the end of the run
                log.warning("skipping %s", e)
                yield FramePayload(**head, skip="bad_frame")
                continue
            yield FramePayload(**head, skip="no_depth") if len(cc.cell_ids) == 0 else FramePayload(**head, counts=cc)


def _identity(batch):
    return batch


def stream_loader(stream: Iterable[FramePayload]) -> DataLoader:
    """A RobotStream (or precomputed payloads) as Lightning's loader: one frame per 'batch', no collation (payloads hold sparse matrices), no worker processes (2 cores)."""
    return DataLoader(stream, batch_size=None, collate_fn=_identity, num_workers=0)
