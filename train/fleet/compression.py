"""What a snapshot message keeps: the compression settings shared by the descriptor and map codecs."""
from __future__ import annotations

from dataclasses import dataclass

from data.config_dicts import config_from_dict


@dataclass(frozen=True)
class CompressionConfig:
    """Defaults = uncompressed (float32 everything, dense descriptor, full θ, every message a keyframe)."""
    dtype: str = "float32"            # float32 | float16 for descriptor / θ / word totals
    top_words: int = 0                # keep at most N words per topic (0 = all)
    word_mass: float = 1.0            # keep the fewest words covering this fraction of each topic's mass
    theta_top: int = 0                # keep the k most probable topics per cell (0 = all K)
    theta_bits: int = 32              # 8 = θ quantised to uint8 (with theta_top), 16 = float16, 32 = float32
    compact_ids: bool = False         # cell ids as int16 offsets from the smallest key (6 instead of 8 bytes)
    send_coords: bool = True          # False: receiver derives coords from cell ids (cell centres)
    keyframe_every: int = 1           # 1 = no deltas; N = a keyframe every N messages, deltas in between
    delta_tol: float = 0.02           # a topic row / cell is resent when its L1 change exceeds this
    # "changed": a delta resends new cells and cells whose label changed; "new": only cells the keyframe lacks
    # (the receiver keeps the keyframe's labels for the rest until the next keyframe)
    delta_cells: str = "changed"
    deflate: bool = False             # zlib the body
    codec: str = "zlib"               # with deflate: "zlib" (the body as one stream) or "lzma" (header zlib'd,
                                      # each array its own LZMA2 stream: ~15 % smaller on a compact map)
    # "sorted": the map as what the fused map uses, coded so deflate finds its spatial runs: cells in id order
    # with keys as per-axis steps (int16 planes), only each cell's most likely topic (needs theta_top = 1), word
    # totals as base-4 log bins, coords never sent. "cells": each array as above.
    map_coding: str = "cells"
    # sorted map only: one label per s × s column block of cells (word-weighted majority) and an s²-bit mask of
    # the block's cells, so the receiver still gets every cell; 1 = a label per cell
    map_stride: int = 1
    descriptor_coding: str = "linear"  # "log8": ln(value / row scale) in 8 bits over LOG8_RANGE (dense rows);
                                       # "log4": 4 bits over LOG4_RANGE, packed two per byte
    send_extra: bool = True           # the robot's counters ride in the header (~300 bytes)

    def __post_init__(self):
        if self.dtype not in ("float32", "float16"):
            raise ValueError(f"compression dtype must be float32 or float16, got {self.dtype!r}")
        if self.theta_bits not in (8, 16, 32):
            raise ValueError(f"theta_bits must be 8, 16 or 32, got {self.theta_bits}")
        if self.theta_bits == 8 and self.theta_top == 0:
            raise ValueError("theta_bits=8 needs theta_top > 0 (quantised top-k topics)")
        if not 0 < self.word_mass <= 1 or self.top_words < 0 or self.keyframe_every < 1:
            raise ValueError(f"bad compression settings {self}")
        if self.map_coding not in ("cells", "sorted") or (self.map_coding == "sorted" and self.theta_top != 1):
            raise ValueError(f"map_coding must be cells or sorted (sorted needs theta_top = 1), got "
                             f"{self.map_coding!r} with theta_top={self.theta_top}")
        if not 1 <= self.map_stride <= 4 or (self.map_stride > 1 and self.map_coding != "sorted"):
            raise ValueError(f"map_stride must be 1..4 (above 1 only with map_coding sorted), got {self.map_stride}")
        if self.codec not in ("zlib", "lzma"):
            raise ValueError(f"codec must be zlib or lzma, got {self.codec!r}")
        if self.descriptor_coding not in ("linear", "log8", "log4"):
            raise ValueError(f"descriptor_coding must be linear, log8 or log4, got {self.descriptor_coding!r}")
        if self.descriptor_coding == "log4" and (self.top_words or self.word_mass < 1.0):
            raise ValueError("descriptor_coding log4 codes dense rows only (top_words 0, word_mass 1)")
        if self.delta_cells not in ("changed", "new"):
            raise ValueError(f"delta_cells must be changed or new, got {self.delta_cells!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "CompressionConfig":
        return config_from_dict(cls, d, "compression")
