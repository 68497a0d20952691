"""Value codecs of the wire format: log-scale 8- and 4-bit codes (per-row scale) and their packing."""
from __future__ import annotations

import numpy as np

LOG8_RANGE = np.log(1e7)   # log8 descriptors: values below 1e-7 × their row's largest are sent as 0


LOG4_RANGE = np.log(1e4)   # log4 (15 levels, within a factor 1.39): a coarser code over fewer decades, 2 a byte


WT_LOG4_MAX = 60           # 4^60 still fits float32


def _log_encode(v: np.ndarray, top: int, span: float) -> np.ndarray:
    """Values in [0, 1] → uint8 codes: 0 below e^-span, else 1..top evenly in ln v."""
    ln = np.log(np.maximum(v, 1e-300))
    q = np.round(1 + (top - 1) * (ln + span) / span)
    return np.where(ln < -span, 0, np.clip(q, 1, top)).astype(np.uint8)


def _log_decode(q: np.ndarray, top: int, span: float) -> np.ndarray:
    q = q.astype(np.float64)
    return np.where(q > 0, np.exp((q - 1) / (top - 1) * span - span), 0.0)


def log8_encode(v: np.ndarray) -> np.ndarray:
    """8-bit codes over LOG8_RANGE (±3.2 % relative error)."""
    return _log_encode(v, 255, LOG8_RANGE)


def log8_decode(q: np.ndarray) -> np.ndarray:
    return _log_decode(q, 255, LOG8_RANGE)


def log4_encode(v: np.ndarray) -> np.ndarray:
    """4-bit codes (0..15) over LOG4_RANGE (rounding: within a factor exp(LOG4_RANGE / 28) = 1.39)."""
    return _log_encode(v, 15, LOG4_RANGE)


def log4_decode(q: np.ndarray) -> np.ndarray:
    return _log_decode(q, 15, LOG4_RANGE)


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


def wt_log4(wt: np.ndarray) -> np.ndarray:
    """Word totals as base-4 log bins: all the fused map uses them for is which duplicate cell holds more words."""
    return np.clip(np.round(np.log2(np.maximum(wt, 1.0)) / 2), 0, 255).astype(np.uint8)
