"""The local map on the wire: cell ids (int64, or int16 offsets, or sorted per-axis steps), θ (full, top-k,
quantised), word totals, coords (or derived from ids), and coarse block maps (one label per s × s block + a mask).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.cells import cell_centres, pack_cells, unpack_cells
from train.fleet.compression import CompressionConfig
from train.fleet.framing import MessageError
from train.fleet.limits import FleetLimits
from train.fleet.values import WT_LOG4_MAX, wt_log4
from train.snapshot import LocalMap

CHUNK = 1 << 20            # θ values rebuilt at a time (float64 temporaries of 8 MiB)


_BLOCK_ARRAYS = ("wt_log4", "theta_idx", "team_labels")   # a coarse map's arrays with one row per block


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
        return _encode_blocks(m, sel, cfg.map_stride)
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


def _encode_blocks(m: LocalMap, sel: np.ndarray, stride: int) -> tuple[dict, dict[str, np.ndarray]]:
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


def _check_cells(M: int, K: int, limits: FleetLimits) -> int:
    """M, once a map of M cells × K topics is within the limits (before any per-cell array is built)."""
    if M > limits.max_cells or M * K > limits.max_map_values:
        raise MessageError("oversized", f"{M} cells × K={K} in one map (at most {limits.max_cells} cells and "
                           f"{limits.max_map_values} values)")
    return M


def _mask_cells(masks: np.ndarray, stride: int) -> int:
    """How many cells the block masks stand for (one bit plane at a time: no B × s² temporary)."""
    return sum(int(((masks >> b) & 1).sum()) for b in range(stride * stride))


def _expand_blocks(bkeys: np.ndarray, masks: np.ndarray, stride: int, K: int = 1,
                  limits: FleetLimits = FleetLimits()) -> tuple[np.ndarray, np.ndarray]:
    """Block keys + cell masks → (cell keys, index of each cell's block). The cells they stand for are counted
    against the limits first (a few bytes of masks would otherwise stand for millions of cells)."""
    if masks.ndim != 1 or masks.dtype.kind != "u":
        raise ValueError(f"block masks must be a 1-D unsigned array, got {masks.dtype} of shape {masks.shape}")
    if masks.size and (masks.min() < 1 or masks.max() >= 1 << stride * stride):
        raise ValueError(f"block masks must be 1..{(1 << stride * stride) - 1}")
    _check_cells(_mask_cells(masks, stride), K, limits)
    blk, b = np.nonzero((masks[:, None] >> np.arange(stride * stride, dtype=masks.dtype)) & 1)
    keys = np.stack([bkeys[blk, 0] * stride + b // stride, bkeys[blk, 1] * stride + b % stride, bkeys[blk, 2]], axis=1)
    return keys, blk


def _step_keys(h: dict, steps: np.ndarray) -> np.ndarray:
    """Cell keys from key_first and per-axis steps (3 × (M − 1) signed planes)."""
    if steps.ndim != 2 or steps.shape[0] != 3 or steps.dtype.kind != "i":
        raise ValueError(f"cell_steps must be 3 signed planes, got {steps.dtype} of shape {steps.shape}")
    first = np.asarray(h["key_first"], np.int64).reshape(1, 3)
    return np.concatenate([first, first + np.cumsum(steps.T.astype(np.int64), axis=0)])


def _block_cells(h: dict, a: dict[str, np.ndarray], K: int, limits: FleetLimits) -> tuple[np.ndarray, dict]:
    """A coarse map's cell keys, and its arrays with every per-block one expanded to the block's cells."""
    stride, n, steps = int(h["map_stride"]), int(h["blocks"]), a["cell_steps"]
    if not 1 < stride <= 4 or not 0 <= n <= limits.max_cells or steps.ndim != 2 \
            or steps.shape[1] != max(n - 1, 0):
        raise ValueError(f"{steps.shape} block steps for {n} blocks of stride {stride}")
    keys = _step_keys(h, steps)[:n]   # an empty map: key_first is a placeholder
    per_block = [a[k] for k in _BLOCK_ARRAYS if k in a]
    if not len(a["block_masks"]) == len(keys) == n or any(len(v) != n for v in per_block):
        raise ValueError(f"{len(a['block_masks'])} block masks and {len(keys)} block keys for {n} blocks "
                         f"of stride {stride} (and {[len(v) for v in per_block]} block values)")
    keys, blk = _expand_blocks(keys, a["block_masks"], stride, K, limits)
    return keys, {k: (v[blk] if k in _BLOCK_ARRAYS else v) for k, v in a.items()}


def _map_cell_ids(h: dict, a: dict[str, np.ndarray], K: int, limits: FleetLimits) -> tuple[np.ndarray, dict]:
    """The map's cell ids (their number checked against the limits before anything per cell is built) and its
    arrays (a coarse map's expanded to its cells)."""
    if "cell_steps" in a and "block_masks" in a:
        keys, a = _block_cells(h, a, K, limits)
        return pack_cells(keys), a
    if "cell_steps" in a:
        _check_cells(a["cell_steps"].shape[-1] + 1, K, limits)
        return pack_cells(_step_keys(h, a["cell_steps"])), a
    if "cell_keys" in a:
        ck = a["cell_keys"]
        if ck.ndim != 2 or ck.shape[1] != 3 or ck.dtype.kind != "u":
            raise ValueError(f"cell_keys must be M × 3 unsigned, got {ck.dtype} of shape {ck.shape}")
        _check_cells(len(ck), K, limits)
        return pack_cells(ck.astype(np.int64) + np.asarray(h["key_origin"], np.int64)), a
    ids = a["cell_ids"]
    if ids.ndim != 1 or ids.dtype.kind != "i":
        raise ValueError(f"cell_ids must be 1-D signed, got {ids.dtype} of shape {ids.shape}")
    _check_cells(len(ids), K, limits)
    return ids.astype(np.int64), a


def _check_cell_arrays(a: dict[str, np.ndarray], M: int, K: int) -> None:
    """Every per-cell array has one row per cell (and θ's columns fit K)."""
    shapes = {"theta": (M, K), "word_totals": (M,), "wt_log4": (M,), "coords": (M, 3), "team_labels": (M,)}
    bad = [k for k, s in shapes.items() if k in a and a[k].shape != s]
    if "theta_idx" in a:
        idx = a["theta_idx"]
        if idx.ndim != 2 or idx.shape[0] != M or not 1 <= idx.shape[1] <= K or idx.dtype.kind != "u":
            bad.append("theta_idx")
        if "theta_val" in a and a["theta_val"].shape != idx.shape:
            bad.append("theta_val")
    if bad:
        raise ValueError(f"{bad} do not fit {M} cells × K={K}")


def _topk_theta(idx: np.ndarray, val: np.ndarray | None, K: int) -> np.ndarray:
    """(n, K) float32 θ rows from each cell's top-k topics and their values (implied 1 for k = 1)."""
    idx = idx.astype(np.int64)
    if idx.size and idx.max() >= K:
        raise ValueError(f"θ topic index {idx.max()} out of range K={K}")
    val = (np.ones(idx.shape) if val is None else
           val.astype(np.float64) / (255.0 if val.dtype == np.uint8 else 1.0))
    # quantisation can tie the top values; a tiny rank bonus keeps the sender's argmax (the cell's label)
    val = val + 1e-6 * (idx.shape[1] - np.arange(idx.shape[1]))
    theta = np.zeros((len(idx), K), np.float64)
    np.put_along_axis(theta, idx, val, axis=1)
    return (theta / np.maximum(theta.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _decode_theta(a: dict[str, np.ndarray], M: int, K: int) -> np.ndarray:
    """θ (M, K) float32: sent whole, or rebuilt from top-k a few cells at a time (bounded temporaries)."""
    if "theta" in a:
        return a["theta"].astype(np.float32)
    theta = np.empty((M, K), np.float32)
    step = max(1, CHUNK // K)
    idx, val = a["theta_idx"], a.get("theta_val")
    for i in range(0, M, step):
        theta[i:i + step] = _topk_theta(idx[i:i + step], None if val is None else val[i:i + step], K)
    return theta


def decode_cells(h: dict, a: dict[str, np.ndarray], K: int, cell_size: float,
                 limits: FleetLimits = FleetLimits()) -> LocalMap:
    ids, a = _map_cell_ids(h, a, K, limits)
    M = len(ids)
    _check_cell_arrays(a, M, K)
    if "wt_log4" in a and (a["wt_log4"].dtype != np.uint8 or a["wt_log4"].max(initial=0) > WT_LOG4_MAX):
        raise ValueError(f"word-total bins must be uint8 ≤ {WT_LOG4_MAX}")
    wt = 4.0 ** a["wt_log4"].astype(np.float64) if "wt_log4" in a else \
        a["word_totals"].astype(np.float64) * float(h["wt_scale"])
    theta = _decode_theta(a, M, K)
    coords = a["coords"].astype(np.float32) if "coords" in a else cell_centres(ids, cell_size).astype(np.float32)
    team = None
    if "team_labels" in a:
        t = a["team_labels"].astype(np.int64)
        team = np.where(t == 65535, -1, t)
    return LocalMap(ids, coords, wt.astype(np.float32), theta, team, int(h.get("team_round", -1)) if team is not None else -1)


def overlay_map(base: LocalMap, new: LocalMap, limits: FleetLimits = FleetLimits()) -> LocalMap:
    """Base cells, overwritten/extended by the cells a delta carries (together within the limits)."""
    keep = ~np.isin(base.cell_ids, new.cell_ids)
    _check_cells(int(keep.sum()) + len(new.cell_ids), base.theta.shape[1], limits)
    cat = lambda f: np.concatenate([f(base)[keep], f(new)])  # noqa: E731
    team = None   # deltas never cross team rounds (_can_delta), so both carry team labels or neither
    if base.team_labels is not None and new.team_labels is not None:
        team = cat(lambda m: m.team_labels)
    return LocalMap(cat(lambda m: m.cell_ids), cat(lambda m: m.coords), cat(lambda m: m.word_totals),
                    cat(lambda m: m.theta), team, new.team_round if team is not None else -1)
