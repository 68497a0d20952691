"""Hostile snapshot messages for the adversarial tests (not a test itself): each is small on the wire and states
sizes, types or repeats an unbounded decoder would trust. `bombs(key)` → {name: (payload, expected reason)}."""
from __future__ import annotations

import itertools
import json
import zlib

import numpy as np

from fleet_helpers import make_snapshot
from train.fleet.auth import sign
from train.fleet.compression import CompressionConfig
from train.fleet.framing import MSG_SCHEMA, PREFIX, pack_message, unpack_message
from train.fleet.messages import encode_snapshot

SORTED = CompressionConfig(theta_top=1, map_coding="sorted", descriptor_coding="log8", deflate=True)
SPARSE = CompressionConfig(theta_top=1, map_coding="sorted", top_words=20, deflate=True)
_SEQ = itertools.count(1)   # each bomb a later message of r00: none is refused as a replay before decoding


def honest(cfg=SORTED, **kw) -> tuple[dict, dict]:
    """(header without its array rows, arrays) of an honest message of robot r00."""
    h, a = unpack_message(encode_snapshot(make_snapshot("r00", **kw), "m", "bomber", next(_SEQ), cfg, epoch=1))
    return {k: v for k, v in h.items() if k != "arrays"}, {k: np.asarray(v) for k, v in a.items()}


def repack(h: dict, a: dict, key: bytes, codec: str = "zlib") -> bytes:
    return sign(pack_message(h, a, deflate=True, codec=codec), key)


def with_header(data: bytes, header: dict, key: bytes) -> bytes:
    """A plain (uncompressed-header) message with its header replaced verbatim, signed."""
    _, v, flags, hlen, blen, _ = PREFIX.unpack_from(data)
    hb, body = json.dumps(header).encode(), data[PREFIX.size + hlen:]
    return sign(PREFIX.pack(b"SHOL", v, flags, len(hb), blen, zlib.crc32(hb + body)) + hb + body, key)


def huge_topics(key: bytes, K: int, V: int | None = None) -> bytes:
    """K (and V) stated far above the snapshot's: an unbounded decoder allocates K × V and cells × K."""
    h, a = honest(SPARSE, M=1000)
    return repack(dict(h, K=K, V=V or h["V"]), a, key)


def many_cells_many_topics(key: bytes, M: int = 100_000, K: int = 60_000) -> bytes:
    """100k sorted cells (steps of 1: a few hundred bytes deflated) each naming topic 0 of K = 60k."""
    h, a = honest(SPARSE)
    a = dict(a, topic_rows=a["topic_rows"][:1], topic_weights=a["topic_weights"][:1],
             tw_rows=a["tw_rows"][:1], tw_scale=a["tw_scale"][:1], tw_nnz=a["tw_nnz"][:1],
             tw_idx=a["tw_idx"][:int(a["tw_nnz"][0])], tw_val=a["tw_val"][:int(a["tw_nnz"][0])],
             cell_steps=np.tile(np.array([[1], [0], [0]], np.int16), (1, M - 1)),
             wt_log4=np.ones(M, np.uint8), theta_idx=np.zeros((M, 1), np.uint8))
    return repack(dict(h, K=K), a, key)


def sorted_cells(key: bytes, M: int, K: int = 6, labels=None, V: int | None = None, frame: int = 10) -> bytes:
    """A sorted map of M cells in a row (a few bytes deflated), each labelled `labels` (default topic 0), under a
    descriptor of K used topics over V words (log8, every code 1)."""
    h, a = honest()
    V = V or h["V"]
    a = dict(a, topic_rows=np.arange(K, dtype=np.uint16), topic_weights=np.ones(K, np.float32),
             tw_rows=np.arange(K, dtype=np.uint16), tw_scale=np.ones(K, np.float32),
             tw_log8_t=np.ones((V, K), np.uint8), cell_steps=np.tile(np.array([[1], [0], [0]], np.int16), (1, M - 1)),
             wt_log4=np.ones(M, np.uint8),
             theta_idx=(np.zeros(M, np.uint8) if labels is None else labels.astype(np.uint8)).reshape(M, 1))
    return repack(dict(h, K=K, V=V, frame_index=frame), a, key)


def at_limits(key: bytes, V: int = 200, limits=None) -> bytes:
    """Honest in shape and within every default limit: K = 256 topics (each some cell's argmax) × V words,
    cells × K = max_map_values: what the largest message a node accepts costs."""
    from train.fleet.limits import FleetLimits
    limits = limits or FleetLimits()
    M = limits.max_map_values // limits.max_topics
    return sorted_cells(key, M, limits.max_topics, np.arange(M) % limits.max_topics, V, frame=1000)


def sparse_count_lie(key: bytes) -> bytes:
    """Sparse rows claiming 2³² − 1 words each over an empty index list."""
    h, a = honest(SPARSE)
    n = len(a["tw_rows"])
    return repack(h, dict(a, tw_nnz=np.full(n, 2 ** 32 - 1, np.uint32), tw_idx=np.zeros(0, np.uint16),
                          tw_val=np.zeros(0, np.float32)), key)


def repeated_rows(key: bytes, n: int = 10 ** 6) -> bytes:
    """One used topic whose sparse descriptor row is listed n times (empty each): n Python iterations."""
    h, a = honest(SPARSE)
    a = dict(a, tw_rows=np.zeros(n, np.uint16), tw_scale=np.ones(n, np.float32), tw_nnz=np.zeros(n, np.uint32),
             tw_idx=np.zeros(0, np.uint16), tw_val=np.zeros(0, np.float32))
    return repack(h, a, key)


def block_mask_bomb(key: bytes, B: int = 2_000_000) -> bytes:
    """2M coarse blocks of 16 cells each (32M cells) in a few kB."""
    h, a = honest(CompressionConfig(theta_top=1, map_coding="sorted", map_stride=4, deflate=True))
    a = dict(a, cell_steps=np.tile(np.array([[1], [0], [0]], np.int16), (1, B - 1)),
             block_masks=np.full(B, 0xFFFF, np.uint16), wt_log4=np.ones(B, np.uint8),
             theta_idx=np.zeros((B, 1), np.uint8))
    return repack(dict(h, blocks=B), a, key)


def shape_overflow(key: bytes) -> bytes:
    """An array of 2³² × 2³² bytes: an int64 product wraps to 0 and slips past the byte bound."""
    h, a = honest()
    data = pack_message(h, a)
    hdr = json.loads(data[PREFIX.size:PREFIX.size + PREFIX.unpack_from(data)[3]])
    hdr["arrays"].append(["x", "|u1", [2 ** 32, 2 ** 32]])
    return with_header(data, hdr, key)


def many_arrays(key: bytes, n: int = 100_000) -> bytes:
    """A header listing n empty arrays: n rounds of array parsing for a few hundred kB."""
    h, a = honest()
    data = pack_message(h, a)
    hdr = json.loads(data[PREFIX.size:PREFIX.size + PREFIX.unpack_from(data)[3]])
    hdr["arrays"] += [[f"x{i}", "|u1", [0]] for i in range(n)]
    return with_header(data, hdr, key)


def zlib_body_bomb(key: bytes) -> bytes:
    """A body of 128 MiB of zeros (4 × the bound), 130 kB deflated."""
    h = {"schema": MSG_SCHEMA, "snapshot_schema": "shoal-snapshot/1"}
    raw = zlib.compressobj(9)
    body = b"".join(raw.compress(b"\0" * (1 << 24)) for _ in range(8)) + raw.flush()
    hb = json.dumps(dict(h, arrays=[["x", "|u1", [1 << 27]]])).encode()
    return sign(PREFIX.pack(b"SHOL", 1, 1, len(hb), len(body), zlib.crc32(hb + body)) + hb + body, key)


def lzma_array_bomb(key: bytes) -> bytes:
    """One LZMA2 array announcing 64 MiB of zeros (a few kB compressed)."""
    h, a = honest()
    return repack(h, dict(a, theta_idx=np.zeros((64 << 20, 1), np.uint8)), key, codec="lzma")


def wrong_types(key: bytes) -> dict[str, bytes]:
    """Header fields of the wrong type: seq a string, null, a list; K a string; a float frame; an int robot."""
    h, a = honest()
    out = {f"{k}={v!r}": repack(dict(h, **{k: v}), a, key)
           for k, v in [("seq", "x"), ("seq", None), ("seq", [1]), ("K", "6"), ("frame_index", 1.5),
                        ("robot", 5), ("epoch", True), ("extra", [1, 2])]}
    data = pack_message(h, a)
    hdr = json.loads(data[PREFIX.size:PREFIX.size + PREFIX.unpack_from(data)[3]])
    hdr["arrays"][0][2] = [1.5]
    out["arrays shape [1.5]"] = with_header(data, hdr, key)
    return out


def bombs(key: bytes) -> dict[str, tuple[bytes, str]]:
    out = {"K=120,000": (huge_topics(key, 120_000), "oversized"),
           "V=10^8": (huge_topics(key, 6, 10 ** 8), "oversized"),
           "K x V = 7.45 GiB": (huge_topics(key, 1000, 10 ** 6), "oversized"),
           "100k cells x 60k topics": (many_cells_many_topics(key), "oversized"),
           "10^6 repeated rows": (repeated_rows(key), "malformed"),
           "2^20 + 1 cells": (sorted_cells(key, (1 << 20) + 1), "oversized"),
           "100k cells x 256 topics": (sorted_cells(key, 100_000, 256), "oversized"),
           "2M blocks of 16 cells": (block_mask_bomb(key), "oversized"),
           "500k blocks of 16 cells": (block_mask_bomb(key, 500_000), "oversized"),
           "sparse rows of 2^32 words": (sparse_count_lie(key), "malformed"),
           "2^32 x 2^32 array": (shape_overflow(key), "oversized"),
           "100k arrays": (many_arrays(key), "oversized"),
           "zlib 128 MiB body": (zlib_body_bomb(key), "oversized"),
           "lzma 64 MiB array": (lzma_array_bomb(key), "oversized")}
    out.update({name: (p, "bad_header") for name, p in wrong_types(key).items()})
    return out
