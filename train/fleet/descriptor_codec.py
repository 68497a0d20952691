"""The topic descriptor on the wire: only the topics a robot uses (`TopicDescriptor.used_topics`) travel;
`topic_rows` lists them, `topic_weights` and the descriptor rows are theirs; the receiver rebuilds K × V with every
other row and weight zero. Rows are dense or sparse top words, linear float or log-coded.
"""
from __future__ import annotations

import numpy as np

from train.fleet.compression import CompressionConfig
from train.fleet.values import log4_decode, log4_encode, log4_pack, log4_unpack, log8_decode, log8_encode


def _keep_words(row: np.ndarray, cfg: CompressionConfig) -> np.ndarray:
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
    kept = [_keep_words(r, cfg) for r in sub]
    idx = np.concatenate(kept) if kept else np.zeros(0, np.int64)
    vals = np.concatenate([sub[i, k] / scale[i] for i, k in enumerate(kept)]) if kept else np.zeros(0)
    out["tw_nnz"] = np.array([len(k) for k in kept], dtype=np.uint32)
    out["tw_idx"] = idx.astype(np.uint16 if V <= 65536 else np.uint32)
    out["tw_val"] = code(vals)
    return out


CHUNK = 1 << 20   # values decoded at a time: float64 temporaries stay at 8 MiB whatever K × V


def _row_values(a: np.ndarray) -> np.ndarray:
    """Descriptor values of a message array: log8 codes (uint8) or floats."""
    return log8_decode(a) if a.dtype == np.uint8 else a.astype(np.float64)


def need(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


def _topic_list(a: dict[str, np.ndarray], name: str, K: int) -> np.ndarray:
    """A message's list of topics (`topic_rows`, `tw_rows`): 1-D unsigned, below K, none listed twice (a repeated
    row would be decoded once per listing: work unbounded by the message's size)."""
    r = a[name]
    need(r.ndim == 1 and r.dtype.kind == "u" and len(r) <= K, f"{name} must be at most K={K} unsigned topics, "
         f"got {r.dtype} {r.shape}")
    r = r.astype(np.int64)
    need(not r.size or r.max() < K, f"{name}: topic {r.max(initial=0)} out of range K={K}")
    need(len(np.unique(r)) == len(r), f"{name} lists a topic twice")
    return r


def _write_rows(tw: np.ndarray, rows: np.ndarray, scale: np.ndarray, word_major: np.ndarray, decode) -> None:
    """tw[rows] = decode(word_major).T × scale, a few rows at a time (word_major: V × rows codes or values)."""
    step = max(1, CHUNK // tw.shape[1])
    for i in range(0, len(rows), step):
        tw[rows[i:i + step]] = decode(word_major[:, i:i + step]).T * scale[i:i + step, None]


def _write_sparse(a: dict[str, np.ndarray], tw: np.ndarray, rows: np.ndarray, scale: np.ndarray) -> None:
    """Sparse rows: tw_nnz words per row, their indices tw_idx and values tw_val, in row order."""
    V = tw.shape[1]
    nnz, idx, val = a["tw_nnz"], a["tw_idx"], a["tw_val"]
    need(nnz.shape == rows.shape and nnz.dtype.kind == "u" and idx.ndim == 1 and idx.dtype.kind == "u"
         and val.shape == idx.shape and nnz.max(initial=0) <= V, "sparse descriptor arrays do not fit its rows")
    nnz = nnz.astype(np.int64)
    need(nnz.sum() == len(idx) and idx.max(initial=0) < V, "sparse descriptor counts do not add up")
    starts = np.concatenate([[0], np.cumsum(nnz)])
    tw[rows] = 0.0
    step = max(1, CHUNK // V)
    for i in range(0, len(rows), step):
        sl = slice(starts[i], starts[min(i + step, len(rows))])
        at = (np.repeat(rows[i:i + step], nnz[i:i + step]), idx[sl].astype(np.int64))
        tw[at] = _row_values(val[sl]) * np.repeat(scale[i:i + step], nnz[i:i + step])


def decode_rows(a: dict[str, np.ndarray], tw: np.ndarray) -> None:
    """Write the rows a message carries into `tw` (K, V) in place; every array's shape is checked first."""
    V = tw.shape[1]
    rows = _topic_list(a, "tw_rows", tw.shape[0])
    scale = a["tw_scale"]
    need(scale.shape == rows.shape and scale.dtype.kind == "f", f"tw_scale must be {len(rows)} floats")
    scale = scale.astype(np.float64)
    if "tw_log4_t" in a:
        _write_rows(tw, rows, scale, log4_unpack(a["tw_log4_t"], V, len(rows)), log4_decode)
    elif "tw_log8_t" in a:
        codes = a["tw_log8_t"]
        need(codes.dtype == np.uint8 and codes.shape == (V, len(rows)), f"tw_log8_t must be {V}×{len(rows)} uint8")
        _write_rows(tw, rows, scale, codes, log8_decode)
    elif "tw_dense" in a:
        dense = a["tw_dense"]
        need(dense.shape == (len(rows), V) and dense.dtype.kind in "uf", f"tw_dense must be {len(rows)}×{V}")
        _write_rows(tw, rows, scale, dense.T, _row_values)
    else:
        _write_sparse(a, tw, rows, scale)


def used_topic_weights(a: dict[str, np.ndarray], tw: np.ndarray) -> np.ndarray:
    """(K,) weights from the used topics a message lists; every other topic gets weight 0 and a zero row
    (also one a delta's keyframe still held, since the robot stopped using it)."""
    K = tw.shape[0]
    used = _topic_list(a, "topic_rows", K)
    if a["topic_weights"].shape != used.shape:
        raise ValueError(f"{len(a['topic_weights'])} topic weights for {len(used)} used topics")
    if not np.isin(a["tw_rows"].astype(np.int64), used).all():
        raise ValueError("a topic row is sent for a topic not listed as used")
    weights = np.zeros(K, np.float32)
    weights[used] = a["topic_weights"].astype(np.float32)
    unused = np.ones(K, bool)
    unused[used] = False
    tw[unused] = 0.0
    return weights
