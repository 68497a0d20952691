"""Adjusted mutual information as scikit-learn computes it (`average_method="max"`), without its cost.

scikit-learn sums the expected mutual information over every possible count n_ij of every cell of the contingency
table: min(a_i, b_j) terms each, ~45 ms a call on a 12-robot fused map, a quarter of a protocol trial. The
hypergeometric weight of n_ij is log-concave, so the terms beyond where it has fallen e^-80 below its peak add
less than N·e^-80 of the sum; only the window around the peak is summed, in one vectorised pass. Agrees with
scikit-learn to ~1e-13 (tests/test_ami.py).
"""
from __future__ import annotations

import numpy as np
from scipy.special import gammaln

_DROP = 80.0   # log-weight below the peak beyond which terms are left out


def _label_index(x: np.ndarray) -> np.ndarray:
    """Each label's rank among the distinct labels (small non-negative integers by a lookup, not a sort)."""
    if len(x) and np.issubdtype(x.dtype, np.integer) and x.min() >= 0 and x.max() < 4 * len(x) + 1024:
        used = np.bincount(x) > 0
        return (np.cumsum(used) - 1)[x]
    return np.unique(x, return_inverse=True)[1].ravel()


def _contingency_table(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(R, C) counts of each (label of a, label of b) pair, labels in sorted order."""
    ai, bi = _label_index(a), _label_index(b)
    r = int(ai.max()) + 1 if len(ai) else 0
    c = int(bi.max()) + 1 if len(bi) else 0
    return np.bincount(ai * c + bi, minlength=r * c).reshape(r, c)


def entropy(counts: np.ndarray) -> float:
    """Entropy (nats) of a labelling from its label counts, as sklearn's `_entropy`."""
    pi = counts[counts > 0].astype(np.float64)
    total = pi.sum()
    return float(-np.sum((pi / total) * (np.log(pi) - np.log(total))))


def mutual_information(table: np.ndarray) -> float:
    """MI (nats) of a contingency table, as sklearn's `mutual_info_score`."""
    n = float(table.sum())
    pi, pj = table.sum(axis=1), table.sum(axis=0)
    r, c = np.nonzero(table)
    nz = table[r, c].astype(np.float64)
    outer = pi[r].astype(np.int64) * pj[c].astype(np.int64)
    log_outer = -np.log(outer) + np.log(pi.sum()) + np.log(pj.sum())
    mi = (nz / n) * (np.log(nz) - np.log(n)) + (nz / n) * log_outer
    mi = np.where(np.abs(mi) < np.finfo(np.float64).eps, 0.0, mi)
    return float(max(mi.sum(), 0.0))


_LOG_FACT = np.zeros(1)   # log k! for k = 0..n, grown on demand (a protocol scores maps of similar sizes)


def log_factorials(n: int) -> np.ndarray:
    global _LOG_FACT
    if len(_LOG_FACT) <= n:
        _LOG_FACT = gammaln(np.arange(2 * n + 2) + 1.0)
    return _LOG_FACT


def _hypergeom_logpmf(nij, a, b, n: int, lf: np.ndarray) -> np.ndarray:
    """log P(n_ij) for margins a, b of n samples (the weight of each term of the expected MI); lf[k] = log k!."""
    return lf[a] + lf[b] + lf[n - a] + lf[n - b] - lf[n] - lf[nij] - lf[a - nij] - lf[b - nij] - lf[n - a - b + nij]


def peak_windows(a: np.ndarray, b: np.ndarray, n: int, lf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per (a, b) pair, the n_ij range [lo, hi] outside which every term's weight is e^-DROP below the peak
    (13 sd: a normal's log weight falls 84 there; where the edge is not yet low enough the window doubles)."""
    first, last = np.maximum(1, a + b - n), np.minimum(a, b)
    mode = np.clip((a + 1) * (b + 1) // (n + 2), first, last)
    peak = _hypergeom_logpmf(mode, a, b, n, lf)
    sd = np.sqrt(a * b * (n - a) * (n - b) / (float(n) ** 2 * max(n - 1, 1)))
    half = np.ceil(13 * sd + 12).astype(np.int64)
    while True:
        lo, hi = np.maximum(first, mode - half), np.minimum(last, mode + half)
        ok = ((lo == first) | (_hypergeom_logpmf(lo, a, b, n, lf) < peak - _DROP)) & \
             ((hi == last) | (_hypergeom_logpmf(hi, a, b, n, lf) < peak - _DROP))
        if ok.all():
            return lo, hi
        half = np.where(ok, half, 2 * half)


def _expected_mutual_information(table: np.ndarray) -> float:
    """E[MI] of two random labellings with the table's margins (the hypergeometric model)."""
    n = int(table.sum())
    a, b = table.sum(axis=1).astype(np.int64), table.sum(axis=0).astype(np.int64)
    if len(a) == 1 or len(b) == 1:
        return 0.0
    ai, bj = [x.ravel() for x in np.meshgrid(a, b, indexing="ij")]
    lf = log_factorials(n)
    lo, hi = peak_windows(ai, bj, n, lf)
    size = np.maximum(hi - lo + 1, 0)
    pair = np.repeat(np.arange(len(ai)), size)
    nij = lo[pair] + np.arange(size.sum()) - np.repeat(np.cumsum(size) - size, size)
    av, bv = ai[pair], bj[pair]
    const = (lf[ai] + lf[bj] + lf[n - ai] + lf[n - bj] - lf[n])[pair]   # the pair's part of log P
    log_p = const - lf[nij] - lf[av - nij] - lf[bv - nij] - lf[n - av - bv + nij]
    term = (nij / n) * (np.log(n) + np.log(nij) - np.log(ai)[pair] - np.log(bj)[pair])
    return float(np.sum(term * np.exp(log_p)))


def _bounded_away_from_zero(x: float) -> float:
    """x, or ±eps where it is smaller (scikit-learn's guard against 0/0 at a perfect match)."""
    eps = np.finfo(np.float64).eps
    return min(x, -eps) if x < 0 else max(x, eps)


def ami_nmi(labels_true, labels_pred) -> tuple[float, float]:
    """(AMI with `average_method="max"`, NMI with `"geometric"`), each as scikit-learn's `adjusted_mutual_info_score`
    and `normalized_mutual_info_score`, from one contingency table."""
    t, p = np.asarray(labels_true).ravel(), np.asarray(labels_pred).ravel()
    if len(t) != len(p):
        raise ValueError(f"{len(t)} true labels but {len(p)} predicted")
    table = _contingency_table(t, p)
    r, c = table.shape
    if r == c == 1 or r == c == 0:
        return 1.0, 1.0
    if r == 1 or c == 1:
        return 0.0, 0.0
    mi, emi = mutual_information(table), _expected_mutual_information(table)
    h_true, h_pred = entropy(table.sum(axis=1)), entropy(table.sum(axis=0))
    ami = _bounded_away_from_zero(mi - emi) / _bounded_away_from_zero(max(h_true, h_pred) - emi)
    nmi = 0.0 if mi == 0 else mi / max(np.sqrt(h_true * h_pred), np.finfo(np.float64).eps)
    return float(ami), float(nmi)


def adjusted_mutual_info(labels_true, labels_pred) -> float:
    """scikit-learn's `adjusted_mutual_info_score(labels_true, labels_pred, average_method="max")`."""
    return ami_nmi(labels_true, labels_pred)[0]
