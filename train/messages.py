"""Wire format of a snapshot message: versioned, checksummed, size-bounded, optionally compressed.

Layout (little endian):  MAGIC(4) | version u16 | flags u16 | header_len u32 | body_len u32 | crc32 u32
                         | header (UTF-8 JSON) | body (arrays back to back, zlib'd when flags & 1)
flags & 4 (codec "lzma"): the header is zlib'd and each array is an LZMA2 stream of its own (its compressed length
is the 4th entry of its header row), so every array is decoded to exactly the size its dtype and shape announce.
The crc32 covers header + body, so any flipped or missing byte is caught before anything is parsed.
The header lists each array as [name, dtype, shape]; arrays follow in that order.
Only the topics a robot uses (`TopicDescriptor.used_topics`) travel: `topic_rows` lists them, `topic_weights` and
the descriptor rows are theirs; the receiver rebuilds K × V with every other row and weight zero.

Compression (CompressionConfig) trades bytes for fidelity: float16 values with a per-row scale (no overflow),
sparse top words per topic (top-N and/or a mass fraction), cell ids as int16 offsets, θ as top-k topics quantised
to 8 bits, coords derived from cell ids, and deltas against the last *keyframe* (not the last message, so one lost
delta never breaks the next; a lost keyframe only costs deltas until the next one).
"""
from __future__ import annotations

import json
import lzma
import struct
import sys
import time
import uuid
import zlib
from dataclasses import dataclass, field

import numpy as np

from data.config_dicts import config_from_dict
from models.cells import cell_centres, pack_cells, unpack_cells
from train.snapshot import SCHEMA as SNAPSHOT_SCHEMA, LocalMap, Snapshot, TopicDescriptor

MAGIC = b"SHOL"
VERSION = 1
MSG_SCHEMA = "shoal-msg/2"  # 2: only used topics are sent (topic_rows)
PREFIX = struct.Struct("<4sHHIII")
FLAG_ZLIB = 1
FLAG_LZMA = 4              # zlib'd header, one LZMA2 stream per array
# a 1 MiB dictionary: messages are small, and preset 9's default 64 MiB one made each encode allocate ~0.7 GB
# (15× slower, the same bytes)
LZMA_FILTERS = [{"id": lzma.FILTER_LZMA2, "preset": 9 | lzma.PRESET_EXTREME, "dict_size": 1 << 20}]
MAX_HEADER = 1 << 20       # a compressed header inflates to at most this
FLAG_SIGNED = 2            # a tag follows the body: HMAC up, Ed25519 down (train/auth.py)
DEFAULT_MAX_BYTES = 4 << 20
INFLATE_RATIO = 8          # a zlib body may inflate to this many times the message bound, no more
LOG8_RANGE = np.log(1e7)   # log8 descriptors: values below 1e-7 × their row's largest are sent as 0
LOG4_RANGE = np.log(1e4)   # log4 (15 levels, within a factor 1.39): a coarser code over fewer decades, 2 a byte
MAX_CELLS = 1 << 22        # cells one decoded map may hold (what the default size bound allows a map of cells)
WT_LOG4_MAX = 60           # 4^60 still fits float32
BLOCK_ARRAYS = ("wt_log4", "theta_idx", "team_labels")   # a coarse map's arrays with one row per block


class MessageError(ValueError):
    """A message a node must reject; `reason` is the counter it is filed under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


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


# --- framing -----------------------------------------------------------------------------------------------
def pack_message(header: dict, arrays: dict[str, np.ndarray], deflate: bool = False, codec: str = "zlib") -> bytes:
    """Frame a header and named arrays (no validation: also used by tests to build bad messages)."""
    raw = [np.ascontiguousarray(a).tobytes() for a in arrays.values()]
    if deflate and codec == "lzma":
        parts = [lzma.compress(b, format=lzma.FORMAT_RAW, filters=LZMA_FILTERS) for b in raw]
        rows = [[k, a.dtype.str, list(a.shape), len(c)] for (k, a), c in zip(arrays.items(), parts)]
        hb = zlib.compress(json.dumps(dict(header, arrays=rows), separators=(",", ":")).encode(), 9)
        body, flags = b"".join(parts), FLAG_LZMA
    else:
        rows = [[k, a.dtype.str, list(a.shape)] for k, a in arrays.items()]
        hb = json.dumps(dict(header, arrays=rows), separators=(",", ":")).encode()
        body = zlib.compress(b"".join(raw), 6) if deflate else b"".join(raw)
        flags = FLAG_ZLIB if deflate else 0
    crc = zlib.crc32(hb + body)
    return PREFIX.pack(MAGIC, VERSION, flags, len(hb), len(body), crc) + hb + body


def unlzma(data: bytes, size: int) -> bytes:
    """One array's LZMA2 stream, which must decode to exactly `size` bytes (never more: no bomb)."""
    if size < 0:
        raise ValueError(f"negative array size {size}")
    d = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)
    out = d.decompress(data, max_length=size + 1)
    if len(out) != size or not d.eof or d.unused_data:
        raise ValueError(f"an LZMA array decodes to {len(out)} bytes, not the {size} its shape announces")
    return out


def inflate(body: bytes, limit: int) -> bytes:
    """zlib-decompress at most `limit` bytes: a tiny message must not inflate into gigabytes (zlib bomb)."""
    d = zlib.decompressobj()
    out = d.decompress(body, min(limit, sys.maxsize - 1) + 1)  # one byte past the bound tells it is too large
    if len(out) > limit or d.unconsumed_tail:
        raise MessageError("oversized", f"body inflates past the {limit}-byte bound")
    if not d.eof or d.unused_data:
        raise ValueError("incomplete zlib stream or trailing bytes after it")
    return out


def unpack_message(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, max_body: int | None = None,
                   schemas: tuple = (MSG_SCHEMA, SNAPSHOT_SCHEMA)) -> tuple[dict, dict[str, np.ndarray]]:
    """Check size, magic, version, lengths, checksum and schema; return (header, arrays).
    A zlib body may inflate to `max_body` bytes (default INFLATE_RATIO × max_bytes). `schemas`: the header's
    (schema, snapshot_schema) this reader takes (snapshot_schema None for messages that carry no snapshot)."""
    if len(data) > max_bytes:
        raise MessageError("oversized", f"{len(data)} bytes > limit {max_bytes}")
    if len(data) < PREFIX.size:
        raise MessageError("truncated", f"{len(data)} bytes, shorter than the {PREFIX.size}-byte prefix")
    magic, version, flags, hlen, blen, crc = PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise MessageError("wrong_schema", f"magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise MessageError("wrong_schema", f"wire version {version}, this node reads {VERSION}")
    if len(data) != PREFIX.size + hlen + blen:
        kind = "truncated" if len(data) < PREFIX.size + hlen + blen else "malformed"
        raise MessageError(kind, f"{len(data)} bytes but prefix announces {PREFIX.size + hlen + blen}")
    payload = data[PREFIX.size:]
    if zlib.crc32(payload) != crc:
        raise MessageError("checksum", "crc32 mismatch")
    try:
        per_array = bool(flags & FLAG_LZMA)
        header = json.loads((inflate(payload[:hlen], MAX_HEADER) if per_array else payload[:hlen]).decode())
        body = payload[hlen:]
        bound = INFLATE_RATIO * max_bytes if max_body is None else max_body
        if flags & FLAG_ZLIB:
            body = inflate(body, bound)
        if (header.get("schema"), header.get("snapshot_schema")) != tuple(schemas):
            raise MessageError("wrong_schema", f"schema {header.get('schema')!r}/{header.get('snapshot_schema')!r}")
        arrays, off, total = {}, 0, 0
        for row in header["arrays"]:
            name, dt, shape = row[:3]
            dt = np.dtype(dt)
            if any(int(x) < 0 for x in shape):   # a negative size would also lift the bounds below
                raise ValueError(f"array {name} has a negative dimension {shape}")
            n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            total += n
            if total > bound:
                raise MessageError("oversized", f"arrays announce more than the {bound}-byte bound")
            m = int(row[3]) if per_array else n   # bytes this array takes in the body
            if dt.hasobject or m < 0 or off + m > len(body):
                raise ValueError(f"array {name} runs past the body")
            raw = unlzma(body[off:off + m], n) if per_array else body
            arrays[name] = np.frombuffer(raw, dtype=dt, count=n // dt.itemsize,
                                         offset=0 if per_array else off).reshape(shape)
            off += m
        if off != len(body):
            raise ValueError(f"{len(body) - off} trailing body bytes")
    except MessageError:
        raise
    except Exception as e:  # json, zlib, dtype and shape errors all mean a malformed message
        raise MessageError("malformed", f"{type(e).__name__}: {e}") from None
    return header, arrays


# --- descriptor ----------------------------------------------------------------------------------------------
def keep_words(row: np.ndarray, cfg: CompressionConfig) -> np.ndarray:
    """Indices (sorted) of the words a topic row keeps: top-N and/or the fewest covering `word_mass`."""
    order = np.argsort(-row, kind="stable")
    n = len(row) if cfg.top_words == 0 else min(cfg.top_words, len(row))
    if cfg.word_mass < 1.0:
        total = row.sum()
        if total > 0:
            n = min(n, int(np.searchsorted(np.cumsum(row[order]), cfg.word_mass * total)) + 1)
    keep = order[:n]
    return np.sort(keep[row[keep] > 0])


def encode_rows(tw: np.ndarray, rows: np.ndarray, cfg: CompressionConfig) -> dict[str, np.ndarray]:
    """Topic rows `rows` of (K, V) counts: a float32 scale per row, values/scale in cfg.dtype, dense or sparse."""
    V = tw.shape[1]
    sub = tw[rows].astype(np.float64)
    scale = np.maximum(sub.max(axis=1, initial=0.0), 1e-30)
    out = {"tw_rows": rows.astype(np.uint16), "tw_scale": scale.astype(np.float32)}
    code = log8_encode if cfg.descriptor_coding == "log8" else (lambda v: v.astype(cfg.dtype))
    if cfg.descriptor_coding == "log4":   # word-major like log8, then two codes per byte
        out["tw_log4_t"] = log4_pack(log4_encode(sub / scale[:, None]).T)
        return out
    if cfg.top_words == 0 and cfg.word_mass >= 1.0:
        if cfg.descriptor_coding == "log8":   # word-major: one word's codes across topics sit together (~7 % smaller)
            out["tw_log8_t"] = np.ascontiguousarray(code(sub / scale[:, None]).T)
        else:
            out["tw_dense"] = code(sub / scale[:, None])
        return out
    kept = [keep_words(r, cfg) for r in sub]
    idx = np.concatenate(kept) if kept else np.zeros(0, np.int64)
    vals = np.concatenate([sub[i, k] / scale[i] for i, k in enumerate(kept)]) if kept else np.zeros(0)
    out["tw_nnz"] = np.array([len(k) for k in kept], dtype=np.uint32)
    out["tw_idx"] = idx.astype(np.uint16 if V <= 65536 else np.uint32)
    out["tw_val"] = code(vals)
    return out


def log_encode(v: np.ndarray, top: int, span: float) -> np.ndarray:
    """Values in [0, 1] → uint8 codes: 0 below e^-span, else 1..top evenly in ln v."""
    ln = np.log(np.maximum(v, 1e-300))
    q = np.round(1 + (top - 1) * (ln + span) / span)
    return np.where(ln < -span, 0, np.clip(q, 1, top)).astype(np.uint8)


def log_decode(q: np.ndarray, top: int, span: float) -> np.ndarray:
    q = q.astype(np.float64)
    return np.where(q > 0, np.exp((q - 1) / (top - 1) * span - span), 0.0)


def log8_encode(v: np.ndarray) -> np.ndarray:
    """8-bit codes over LOG8_RANGE (±3.2 % relative error)."""
    return log_encode(v, 255, LOG8_RANGE)


def log8_decode(q: np.ndarray) -> np.ndarray:
    return log_decode(q, 255, LOG8_RANGE)


def log4_encode(v: np.ndarray) -> np.ndarray:
    """4-bit codes (0..15) over LOG4_RANGE (rounding: within a factor exp(LOG4_RANGE / 28) = 1.39)."""
    return log_encode(v, 15, LOG4_RANGE)


def log4_decode(q: np.ndarray) -> np.ndarray:
    return log_decode(q, 15, LOG4_RANGE)


def log4_pack(codes: np.ndarray) -> np.ndarray:
    """(V, n) codes 0..15 → flat uint8, two per byte (high nibble first, a zero nibble pads an odd count)."""
    flat = codes.ravel()
    flat = np.concatenate([flat, np.zeros(len(flat) % 2, np.uint8)])
    return ((flat[0::2] << 4) | flat[1::2]).astype(np.uint8)


def log4_unpack(packed: np.ndarray, V: int, n: int) -> np.ndarray:
    """Inverse of log4_pack for a (V, n) code plane; a packed array of the wrong length is an error."""
    if packed.dtype != np.uint8 or packed.ndim != 1 or packed.size != (V * n + 1) // 2:
        raise ValueError(f"log4 descriptor holds {packed.size} bytes, {V}×{n} codes need {(V * n + 1) // 2}")
    flat = np.stack([packed >> 4, packed & 15], axis=1).ravel()[:V * n]
    return flat.reshape(V, n)


def row_values(a: np.ndarray) -> np.ndarray:
    """Descriptor values of a message array: log8 codes (uint8) or floats."""
    return log8_decode(a) if a.dtype == np.uint8 else a.astype(np.float64)


def decode_rows(a: dict[str, np.ndarray], tw: np.ndarray) -> None:
    """Write the rows a message carries into `tw` (K, V) in place."""
    rows, scale = a["tw_rows"].astype(np.int64), a["tw_scale"].astype(np.float64)
    if rows.size and rows.max() >= tw.shape[0]:
        raise ValueError(f"topic row {rows.max()} out of range K={tw.shape[0]}")
    if "tw_log4_t" in a:
        tw[rows] = log4_decode(log4_unpack(a["tw_log4_t"], tw.shape[1], len(rows))).T * scale[:, None]
        return
    if "tw_dense" in a or "tw_log8_t" in a:
        dense = row_values(a["tw_dense"]) if "tw_dense" in a else log8_decode(a["tw_log8_t"]).T
        tw[rows] = dense * scale[:, None]
        return
    nnz = a["tw_nnz"].astype(np.int64)
    if len(nnz) != len(rows) or nnz.sum() != len(a["tw_idx"]):
        raise ValueError("sparse descriptor counts do not add up")
    starts = np.concatenate([[0], np.cumsum(nnz)])
    tw[rows] = 0.0
    for i, r in enumerate(rows):
        sl = slice(starts[i], starts[i + 1])
        tw[r, a["tw_idx"][sl].astype(np.int64)] = row_values(a["tw_val"][sl]) * scale[i]


# --- local map -----------------------------------------------------------------------------------------------
def encode_cells(m: LocalMap, sel: np.ndarray, cfg: CompressionConfig) -> tuple[dict, dict[str, np.ndarray]]:
    """Cells `sel` of a local map: ids, word totals, θ (full or quantised top-k), coords if asked."""
    ids = m.cell_ids[sel].astype(np.int64)
    sorted_map = cfg.map_coding == "sorted"
    if sorted_map:
        order = np.argsort(ids, kind="stable")
        sel, ids = sel[order], ids[order]
    meta, out = {}, {}
    keys = unpack_cells(ids)
    if sorted_map and cfg.map_stride > 1:
        return encode_blocks(m, sel, cfg.map_stride)
    steps = np.diff(keys, axis=0)
    lo = keys.min(axis=0) if len(keys) else np.zeros(3, np.int64)
    if sorted_map and len(keys) and np.abs(steps).max(initial=0) < 32768:
        out["cell_steps"] = np.ascontiguousarray(steps.T).astype(np.int16)   # one plane per axis: long runs
        meta["key_first"] = [int(v) for v in keys[0]]
    elif cfg.compact_ids and len(keys) and (keys - lo).max() < 65536:
        out["cell_keys"] = (keys - lo).astype(np.uint16)
        meta["key_origin"] = [int(v) for v in lo]
    else:
        out["cell_ids"] = ids
    wt = m.word_totals[sel].astype(np.float64)
    if sorted_map:   # only the relative evidence of duplicate cells matters to the fused map
        out["wt_log4"] = wt_log4(wt)
    else:
        meta["wt_scale"] = float(max(wt.max(initial=0.0), 1e-30))
        out["word_totals"] = (wt / meta["wt_scale"]).astype(cfg.dtype)
    theta = m.theta[sel].astype(np.float64)
    if cfg.theta_top:
        k = min(cfg.theta_top, theta.shape[1])
        top = np.argsort(-theta, axis=1, kind="stable")[:, :k]
        val = np.take_along_axis(theta, top, axis=1)
        out["theta_idx"] = top.astype(np.uint8 if theta.shape[1] <= 256 else np.uint16)
        if k > 1:  # with k = 1 the value is implied (the cell's argmax, renormalised to 1)
            out["theta_val"] = (np.round(np.clip(val, 0, 1) * 255).astype(np.uint8) if cfg.theta_bits == 8
                                else val.astype(np.float16 if cfg.theta_bits == 16 else np.float32))
    else:
        out["theta"] = theta.astype(np.float32 if cfg.theta_bits == 32 else np.float16)
    if cfg.send_coords and not sorted_map:
        out["coords"] = m.coords[sel].astype(np.float32)
    if m.team_labels is not None:   # 65535 = a cell with no team topic
        out["team_labels"] = np.where(m.team_labels[sel] >= 0, m.team_labels[sel], 65535).astype(np.uint16)
        meta["team_round"] = int(m.team_round)
    return meta, out


@dataclass(frozen=True)
class Blocks:
    """A map's cells grouped into s × s column blocks, and what a coarse map sends for each block."""
    ids: np.ndarray      # (B,) packed block keys, sorted
    inv: np.ndarray      # (M,) each cell's block
    mask: np.ndarray     # (B,) bit (x mod s)·s + (y mod s) set for each cell the block holds
    label: np.ndarray    # (B,) word-weighted majority of its cells' labels
    total: np.ndarray    # (B,) mean word total of its cells (comparable with an uncoarsened robot's cells)
    team: np.ndarray | None  # (B,) team label of its cell with the most words (first such cell on ties)


def map_blocks(m: LocalMap, sel: np.ndarray, stride: int) -> Blocks:
    keys = unpack_cells(m.cell_ids[sel])
    block = np.stack([keys[:, 0] // stride, keys[:, 1] // stride, keys[:, 2]], axis=1)
    bit = (keys[:, 0] % stride) * stride + keys[:, 1] % stride
    bids, inv = np.unique(pack_cells(block), return_inverse=True)
    inv = inv.reshape(-1)
    wt = m.word_totals[sel].astype(np.float64)
    votes = np.zeros((len(bids), m.theta.shape[1]))
    np.add.at(votes, (inv, m.labels()[sel]), np.maximum(wt, 1e-6))
    mask = np.zeros(len(bids), np.int64)
    np.bitwise_or.at(mask, inv, 1 << bit)
    team = None
    if m.team_labels is not None and len(sel):
        order = np.lexsort((-np.arange(len(inv)), wt, inv))   # by block, then words, the first cell of a tie last
        last = order[np.r_[np.flatnonzero(np.diff(inv[order])), len(order) - 1]]
        team = m.team_labels[sel][last]
    elif m.team_labels is not None:
        team = np.zeros(0, np.int64)
    mean_total = np.bincount(inv, wt, len(bids)) / np.bincount(inv, minlength=len(bids))   # no block is empty
    return Blocks(bids, inv, mask, votes.argmax(axis=1), mean_total, team)


def encode_blocks(m: LocalMap, sel: np.ndarray, stride: int) -> tuple[dict, dict[str, np.ndarray]]:
    """A sorted map coarsened to s × s column blocks: block keys as steps, each block's label, word-total bin and
    team label (Blocks), and a mask of which of its s² cells exist."""
    b = map_blocks(m, sel, stride)
    bkeys = unpack_cells(b.ids)
    meta = {"map_stride": stride, "blocks": len(b.ids),
            "key_first": [int(v) for v in bkeys[0]] if len(bkeys) else [0, 0, 0]}
    steps = np.diff(bkeys, axis=0)
    out = {"cell_steps": np.ascontiguousarray(steps.T).astype(np.int16 if np.abs(steps).max(initial=0) < 32768
                                                               else np.int32),
           "block_masks": b.mask.astype(np.uint8 if stride * stride <= 8 else np.uint16),
           "wt_log4": wt_log4(b.total),
           "theta_idx": b.label[:, None].astype(np.uint8 if m.theta.shape[1] <= 256 else np.uint16)}
    if b.team is not None:
        out["team_labels"] = np.where(b.team >= 0, b.team, 65535).astype(np.uint16)
        meta["team_round"] = int(m.team_round)
    return meta, out


def expand_blocks(bkeys: np.ndarray, masks: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Block keys + cell masks → (cell keys, index of each cell's block). A message may not expand to more cells
    than MAX_CELLS (a few bytes of masks would otherwise stand for millions of cells)."""
    if masks.ndim != 1 or masks.dtype.kind != "u":
        raise ValueError(f"block masks must be a 1-D unsigned array, got {masks.dtype} of shape {masks.shape}")
    if masks.size and (masks.min() < 1 or masks.max() >= 1 << stride * stride):
        raise ValueError(f"block masks must be 1..{(1 << stride * stride) - 1}")
    bits = (masks[:, None].astype(np.int64) >> np.arange(stride * stride)) & 1
    if bits.sum() > MAX_CELLS:
        raise MessageError("oversized", f"{int(bits.sum())} cells in one map (at most {MAX_CELLS})")
    blk, b = np.nonzero(bits)
    keys = np.stack([bkeys[blk, 0] * stride + b // stride, bkeys[blk, 1] * stride + b % stride, bkeys[blk, 2]], axis=1)
    return keys, blk


def wt_log4(wt: np.ndarray) -> np.ndarray:
    """Word totals as base-4 log bins: all the fused map uses them for is which duplicate cell holds more words."""
    return np.clip(np.round(np.log2(np.maximum(wt, 1.0)) / 2), 0, 255).astype(np.uint8)


def decode_cells(h: dict, a: dict[str, np.ndarray], K: int, cell_size: float) -> LocalMap:
    if "cell_steps" in a:
        steps = a["cell_steps"].astype(np.int64)
        if steps.ndim != 2 or steps.shape[0] != 3:
            raise ValueError(f"cell_steps must be 3 planes, got shape {steps.shape}")
        first = np.asarray(h["key_first"], np.int64).reshape(1, 3)
        keys = np.concatenate([first, first + np.cumsum(steps.T, axis=0)])
        if "block_masks" in a:   # a coarsened map: every cell of a block takes the block's label and evidence
            stride = int(h["map_stride"])
            n = int(h["blocks"])
            if n == 0:   # an empty map: key_first is a placeholder and no step may follow
                keys = keys[:0] if steps.shape[1] == 0 else keys
            per_block = [a[k] for k in BLOCK_ARRAYS if k in a]
            if not 1 < stride <= 4 or not len(a["block_masks"]) == len(keys) == n \
                    or any(len(v) != n for v in per_block):
                raise ValueError(f"{len(a['block_masks'])} block masks and {len(keys)} block keys for {n} blocks "
                                 f"of stride {stride} (and {[len(v) for v in per_block]} block values)")
            keys, blk = expand_blocks(keys, a["block_masks"], stride)
            a = {k: (v[blk] if k in BLOCK_ARRAYS else v) for k, v in a.items()}
        ids = pack_cells(keys)
    elif "cell_keys" in a:
        ids = pack_cells(a["cell_keys"].astype(np.int64) + np.asarray(h["key_origin"], np.int64))
    else:
        ids = a["cell_ids"].astype(np.int64)
    M = len(ids)
    if "wt_log4" in a and (a["wt_log4"].dtype != np.uint8 or a["wt_log4"].max(initial=0) > WT_LOG4_MAX):
        raise ValueError(f"word-total bins must be uint8 ≤ {WT_LOG4_MAX}")
    wt = 4.0 ** a["wt_log4"].astype(np.float64) if "wt_log4" in a else \
        a["word_totals"].astype(np.float64) * float(h["wt_scale"])
    if "theta" in a:
        theta = a["theta"].astype(np.float32).reshape(M, K)
    else:
        idx = a["theta_idx"].astype(np.int64)
        if idx.size and idx.max() >= K:
            raise ValueError(f"θ topic index {idx.max()} out of range K={K}")
        val = (np.ones(idx.shape) if "theta_val" not in a else
               a["theta_val"].astype(np.float64) / (255.0 if a["theta_val"].dtype == np.uint8 else 1.0))
        # quantisation can tie the top values; a tiny rank bonus keeps the sender's argmax (the cell's label)
        val = val + 1e-6 * (idx.shape[1] - np.arange(idx.shape[1]))
        theta = np.zeros((M, K), np.float64)
        np.put_along_axis(theta, idx, val, axis=1)
        theta = (theta / np.maximum(theta.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)
    coords = a["coords"].astype(np.float32) if "coords" in a else cell_centres(ids, cell_size).astype(np.float32)
    team = None
    if "team_labels" in a:
        t = a["team_labels"].astype(np.int64)
        team = np.where(t == 65535, -1, t)
    return LocalMap(ids, coords, wt.astype(np.float32), theta, team, int(h.get("team_round", -1)) if team is not None else -1)


# --- whole messages ------------------------------------------------------------------------------------------
@dataclass
class Encoder:
    """One robot process's sender: numbers messages, keeps the keyframe its deltas refer to."""
    mission: str
    cfg: CompressionConfig = field(default_factory=CompressionConfig)
    instance: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    # process start (ms): a later instance of a robot has a larger epoch (the node's replay check)
    epoch: int = field(default_factory=lambda: time.time_ns() // 1_000_000)
    seq: int = 0
    base: Snapshot | None = None      # what a receiver reconstructed from our last keyframe
    base_seq: int = -1

    def encode(self, snap: Snapshot) -> bytes:
        snap.validate()
        delta = self.base is not None and self.seq % self.cfg.keyframe_every != 0 and _can_delta(self.base, snap)
        data = encode_snapshot(snap, self.mission, self.instance, self.seq, self.cfg,
                               base=self.base if delta else None, base_seq=self.base_seq, epoch=self.epoch)
        if not delta:  # the receiver's view of a keyframe is its decode, lossy parts included
            own = unpack_message(data, max(len(data), 1), max_body=sys.maxsize)
            self.base, self.base_seq = decode_snapshot(*own), self.seq
        self.seq += 1
        return data


def _can_delta(base: Snapshot, snap: Snapshot) -> bool:
    """Deltas only add/overwrite cells and rows, so the base must be a subset of the new snapshot."""
    return (base.descriptor.topic_word.shape == snap.descriptor.topic_word.shape
            and base.local_map.team_round == snap.local_map.team_round
            and np.isin(base.local_map.cell_ids, snap.local_map.cell_ids).all())


def changed_rows(base: Snapshot, snap: Snapshot, tol: float) -> np.ndarray:
    a, b = snap.descriptor.topic_word.astype(np.float64), base.descriptor.topic_word.astype(np.float64)
    na, nb = a.sum(1), b.sum(1)
    shape_change = np.abs(a / np.maximum(na, 1e-12)[:, None] - b / np.maximum(nb, 1e-12)[:, None]).sum(1)
    mass_change = np.abs(na - nb) / np.maximum(np.maximum(na, nb), 1e-12)
    return np.flatnonzero((shape_change > tol) | (mass_change > tol))


def changed_cells(base: Snapshot, snap: Snapshot, cfg: CompressionConfig) -> np.ndarray:
    """Indices into snap's cells that are new, or whose argmax or team label changed, or whose θ (L1) or word
    total moved by more than delta_tol (a sorted map: whose word-total bin changed — all it sends); with
    delta_cells "new", only the new ones."""
    m, b = snap.local_map, base.local_map
    if len(b.cell_ids) == 0:
        return np.arange(len(m.cell_ids))
    order = np.argsort(b.cell_ids)
    j = order[np.clip(np.searchsorted(b.cell_ids[order], m.cell_ids), 0, len(order) - 1)]
    known = b.cell_ids[j] == m.cell_ids
    if cfg.delta_cells == "new":
        return np.flatnonzero(~known)
    if cfg.map_stride > 1:   # compare what a keyframe would deliver now; resend whole blocks
        blk = map_blocks(m, np.arange(len(m.cell_ids)), cfg.map_stride)
        moved = (blk.label[blk.inv] != b.labels()[j]) | (wt_log4(blk.total)[blk.inv] != wt_log4(b.word_totals[j]))
        if blk.team is not None and b.team_labels is not None:
            moved |= blk.team[blk.inv] != b.team_labels[j]
        resend = np.zeros(len(blk.ids), bool)
        resend[blk.inv[~known | moved]] = True
        return np.flatnonzero(resend[blk.inv])
    moved = m.labels() != b.labels()[j]
    if cfg.map_coding == "sorted":
        moved |= wt_log4(m.word_totals) != wt_log4(b.word_totals[j])
    else:
        th_change = np.abs(m.theta - b.theta[j]).sum(1)
        wt_change = np.abs(m.word_totals - b.word_totals[j]) / np.maximum(m.word_totals, 1e-12)
        moved |= (th_change > cfg.delta_tol) | (wt_change > cfg.delta_tol)
    if m.team_labels is not None and b.team_labels is not None:
        moved |= m.team_labels != b.team_labels[j]
    return np.flatnonzero(~known | moved)


def encode_snapshot(snap: Snapshot, mission: str, instance: str, seq: int, cfg: CompressionConfig,
                    base: Snapshot | None = None, base_seq: int = -1, epoch: int = 0) -> bytes:
    K, V = snap.descriptor.topic_word.shape
    used = snap.descriptor.used_topics(snap.local_map)  # topics a robot never used are not sent
    if base is None:
        rows, cells = used, np.arange(len(snap.local_map.cell_ids))
    else:
        newly_used = np.flatnonzero(base.descriptor.topic_weights == 0)  # the keyframe holds a zero row there
        rows = np.intersect1d(np.union1d(changed_rows(base, snap, cfg.delta_tol), newly_used), used)
        cells = changed_cells(base, snap, cfg)
    arrays = {"topic_rows": used.astype(np.uint16 if K <= 65536 else np.uint32),
              "topic_weights": snap.descriptor.topic_weights[used].astype(np.float32)}
    arrays.update(encode_rows(snap.descriptor.topic_word, rows, cfg))
    meta, cell_arrays = encode_cells(snap.local_map, cells, cfg)
    arrays.update(cell_arrays)
    header = {"schema": MSG_SCHEMA, "snapshot_schema": snap.schema, "mission": mission, "robot": snap.robot,
              "instance": instance, "epoch": int(epoch), "seq": int(seq), "kind": "key" if base is None else "delta",
              "base_seq": int(base_seq) if base is not None else -1, "frame_index": int(snap.frame_index),
              "t": float(snap.t), "vocab_hash": snap.vocab_hash, "cell_size": float(snap.cell_size),
              "K": int(K), "V": int(V), **({"extra": snap.extra} if cfg.send_extra else {}), **meta}
    return pack_message(header, arrays, deflate=cfg.deflate, codec=cfg.codec)


def decode_snapshot(header: dict, arrays: dict[str, np.ndarray], base: Snapshot | None = None) -> Snapshot:
    """Rebuild a Snapshot; a delta needs the keyframe it names. Raises MessageError."""
    h = header
    try:
        K, V = int(h["K"]), int(h["V"])
        if h["kind"] == "delta":
            if base is None:
                raise MessageError("missing_base", f"delta {h['seq']} needs keyframe {h['base_seq']}")
            tw = base.descriptor.topic_word.astype(np.float64).copy()
        else:
            tw = np.zeros((K, V), np.float64)
        decode_rows(arrays, tw)
        weights = used_topic_weights(arrays, tw)
        cells = decode_cells(h, arrays, K, float(h["cell_size"]))
        if h["kind"] == "delta":
            cells = _overlay(base.local_map, cells)
        snap = Snapshot(robot=str(h["robot"]), frame_index=int(h["frame_index"]), t=float(h["t"]),
                        vocab_hash=str(h["vocab_hash"]), cell_size=float(h["cell_size"]),
                        descriptor=TopicDescriptor(tw.astype(np.float32), weights),
                        local_map=cells, schema=str(h["snapshot_schema"]), extra=dict(h.get("extra") or {}))
    except MessageError:
        raise
    except Exception as e:
        raise MessageError("malformed", f"{type(e).__name__}: {e}") from None
    try:
        return snap.validate()
    except ValueError as e:
        raise MessageError("non_finite" if "non-finite" in str(e) else "malformed", str(e)) from None


def used_topic_weights(a: dict[str, np.ndarray], tw: np.ndarray) -> np.ndarray:
    """(K,) weights from the used topics a message lists; every other topic gets weight 0 and a zero row
    (also one a delta's keyframe still held, since the robot stopped using it)."""
    used = a["topic_rows"].astype(np.int64)
    if used.size and (used.max() >= tw.shape[0] or used.min() < 0):
        raise ValueError(f"used topic {used.max()} out of range K={tw.shape[0]}")
    if len(a["topic_weights"]) != len(used):
        raise ValueError(f"{len(a['topic_weights'])} topic weights for {len(used)} used topics")
    if not np.isin(a["tw_rows"].astype(np.int64), used).all():
        raise ValueError("a topic row is sent for a topic not listed as used")
    weights = np.zeros(tw.shape[0], np.float32)
    weights[used] = a["topic_weights"].astype(np.float32)
    unused = np.ones(tw.shape[0], bool)
    unused[used] = False
    tw[unused] = 0.0
    return weights


def _overlay(base: LocalMap, new: LocalMap) -> LocalMap:
    """Base cells, overwritten/extended by the cells a delta carries."""
    keep = ~np.isin(base.cell_ids, new.cell_ids)
    cat = lambda f: np.concatenate([f(base)[keep], f(new)])  # noqa: E731
    team = None   # deltas never cross team rounds (_can_delta), so both carry team labels or neither
    if base.team_labels is not None and new.team_labels is not None:
        team = cat(lambda m: m.team_labels)
    return LocalMap(cat(lambda m: m.cell_ids), cat(lambda m: m.coords), cat(lambda m: m.word_totals),
                    cat(lambda m: m.theta), team, new.team_round if team is not None else -1)

