"""Topic-mixture maths on sparse documents: work in stored words × K, never cells × V × K.

A cell holds tens of the V words: the divisions and the products back onto topics run only where a document has
words (the mixture θ φ itself is a dense BLAS product per block of rows, then gathered).
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import torch


def gather_plan(x: sp.csr_matrix, block: int = 4096) -> list[tuple[int, int, int, int, np.ndarray]]:
    """Per block of rows (s, e, lo, hi, flat): where each stored entry of rows s..e sits in the block's dense
    (e - s, V) mixture. It depends only on x's pattern, so an EM loop computes it once."""
    v, plan = x.shape[1], []
    for s in range(0, x.shape[0], block):
        e = min(s + block, x.shape[0])
        lo, hi = x.indptr[s], x.indptr[e]
        plan.append((s, e, lo, hi, np.repeat(np.arange(0, (e - s) * v, v), np.diff(x.indptr[s: e + 1]))
                     + x.indices[lo:hi]))
    return plan


def stored_mixture(x: sp.csr_matrix, theta: np.ndarray, phi_t: np.ndarray, block: int = 4096,
                   plan: list | None = None) -> np.ndarray:
    """Σ_k θ_dk φ_kw at each stored (d, w) of `x` (φ given transposed, (V, K)), plus eps. A block of rows' dense
    θ φ (BLAS) then a gather by flat index: 3.7× faster than a per-entry dot product at 20 % fill (and the flat
    np.take 1.3–1.8× faster than 2-D fancy indexing), memory bounded by `block`; `plan`: gather_plan(x, block)."""
    out = np.empty(x.nnz, np.result_type(theta, phi_t))
    for s, e, lo, hi, flat in plan if plan is not None else gather_plan(x, block):
        np.take((theta[s:e] @ phi_t.T).ravel(), flat, out=out[lo:hi])
    out += np.finfo(x.dtype).eps
    return out


def responsibility_weights(x: sp.csr_matrix, theta: np.ndarray, phi_t: np.ndarray, plan: list | None = None
                           ) -> sp.csr_matrix:
    """x_dw / p(w | θ_d) at the stored entries, as a CSR of x's pattern (`plan`: gather_plan(x), for loops)."""
    return sp.csr_matrix((x.data / stored_mixture(x, theta, phi_t, plan=plan), x.indices, x.indptr), shape=x.shape)


def sparse_times_dense(x: sp.csr_matrix, d: np.ndarray) -> np.ndarray:
    """x @ d for a CSR x and a dense d of x's dtype, by torch's CSR kernel on the same arrays (no copies): the
    same sums in the same order as scipy's, bit for bit (tests/test_models_sparse_em.py), 2-2.5x faster at K = 16 on
    one thread, and the E-steps' largest cost after the mixture. Other dtypes, or mixed ones, go to scipy."""
    if x.dtype != d.dtype or x.dtype not in (np.float32, np.float64):
        return np.asarray(x @ d)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)    # "CSR support is in beta": only its matmul is used
        t = torch.sparse_csr_tensor(torch.from_numpy(x.indptr), torch.from_numpy(x.indices),
                                    torch.from_numpy(x.data), size=x.shape, check_invariants=False)
    return (t @ torch.from_numpy(np.ascontiguousarray(d))).numpy()


def row_blocks(n: int, block: int = 8192):
    """Row ranges that bound the nnz × K temporaries (a robot's map can hold 10⁵–10⁶ cells)."""
    return (slice(s, min(s + block, n)) for s in range(0, n, block))


def refine_theta_sparse(phi: np.ndarray, docs: sp.csr_matrix, theta: np.ndarray, iters: int) -> np.ndarray:
    """models.topic_model.refine_theta on a CSR of documents: θ_k ← θ_k Σ_w x_w φ_kw / p(w | θ), renormalised.
    Cells with no words keep their θ."""
    docs = sp.csr_matrix(docs, dtype=phi.dtype)
    phi_t = np.ascontiguousarray(phi.T)
    theta = np.asarray(theta, phi.dtype).copy()
    for rows in row_blocks(docs.shape[0]):
        x, th = docs[rows], theta[rows]
        has = np.diff(x.indptr) > 0
        x, t = x[has], th[has]
        plan = gather_plan(x)   # the pattern is fixed over the iterations: only the ratios change
        for _ in range(iters):
            new = t * sparse_times_dense(responsibility_weights(x, t, phi_t, plan), phi_t)
            t = new / np.maximum(new.sum(axis=1, keepdims=True), 1e-12)
        th[has] = t
    return theta


def expected_counts_sparse(phi: np.ndarray, counts: sp.csr_matrix, theta: np.ndarray) -> np.ndarray:
    """(K, V) expected word counts: each stored word split over topics by its posterior responsibility."""
    counts = sp.csr_matrix(counts, dtype=phi.dtype)
    theta, phi_t = np.asarray(theta, phi.dtype), np.ascontiguousarray(phi.T)
    out = np.zeros_like(phi)
    for rows in row_blocks(counts.shape[0]):
        out += np.asarray(responsibility_weights(counts[rows], theta[rows], phi_t).T @ theta[rows]).T
    return out * phi
