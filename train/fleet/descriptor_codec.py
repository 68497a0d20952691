"""The topic descriptor on the wire: only the topics a robot uses (`TopicDescriptor.used_topics`) travel;
`topic_rows` lists them, `topic_weights` and the descriptor rows are theirs; the receiver rebuilds K × V with every
other row and weight zero. Rows are dense or sparse top words, linear float or log-coded.
"""
from __future__ import annotations

import numpy as np

from train.fleet.compression import CompressionConfig
from train.fleet.values import log4_decode, log4_encode, log4_pack, log4_unpack, log8_decode, log8_encode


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
