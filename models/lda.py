"""The peer a user would try instead: batch variational-Bayes LDA on a robot's cells (same cells, same documents).

A cell's document is its words plus half its neighbours' (as the neural model's), K topics, batch VB over every
cell the robot mapped. The maths and random draws are scikit-learn's `LatentDirichletAllocation(learning_method=
"batch")` (tests/test_lda.py checks they agree, with `warm_start=False`); its E-step loops over documents in Python (~1 min per team robot),
so the E-step here updates every unconverged document at once on the sparse matrix. Used by eval/ as a comparison
row, never by a robot's online run.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from models.sparse_em import (expected_counts_sparse, gather_plan, responsibility_weights, sparse_times_dense,
                              stored_mixture)

INIT_SHAPE, INIT_SCALE = 100.0, 0.01    # scikit-learn's gamma draw for both variational parameters
DOC_ITERS, DOC_TOL = 100, 1e-3           # its per-document E-step limit and mean-change tolerance
_COMPACT = 0.9                            # cut the working rows down once fewer than this share still iterate


@dataclass(frozen=True)
class LdaConfig:
    num_topics: int = 16      # the neural model's K
    max_iter: int = 25        # batch VB passes over all cells
    seed: int = 0
    warm_start: bool = False  # True: each pass's E-step starts from the last pass's γ instead of scikit-learn's
                              # fresh random draw: 2.8× faster on a team robot's 8.7k cells, but a 2.7 % lower
                              # likelihood on the test corpus, so the peer keeps scikit-learn's recipe


PSI_SHIFT, PSI_BLOCK = 6.0, 1 << 15     # scikit-learn's ψ: recurrence up to x ≥ 6, then the asymptotic series


def _psi_into(x: np.ndarray, out: np.ndarray, work: np.ndarray, step: np.ndarray, small: np.ndarray) -> None:
    """ψ(x) of positive values into `out`, in x's dtype, as scikit-learn's LDA computes it (ψ(x) = ψ(x + 1) − 1/x
    until x ≥ 6, then ln x − 1/2x − 1/12x² + 1/120x⁴ − 1/252x⁶); `work`, `step`, `small` are scratch of x's size."""
    np.copyto(work, x)
    out.fill(0)
    for _ in range(int(PSI_SHIFT)):
        np.less(work, PSI_SHIFT, out=small)
        np.divide(small, work, out=step)
        out -= step
        work += small
    out += np.log(work, out=step)
    np.reciprocal(work, out=step)
    step *= 0.5
    out -= step
    np.multiply(step, step, out=work)
    work *= 4.0                                   # 1/x²
    step[:] = 1 / 252
    step *= work
    np.subtract(1 / 120, step, out=step)
    step *= work
    np.subtract(1 / 12, step, out=step)
    step *= work
    out -= step


def digamma_positive(x: np.ndarray) -> np.ndarray:
    """ψ of an array of positive values, a cache-sized block at a time: 2.1× scipy's on the E-step's γ (float32
    88,568 × 16 and 7,388 × 16; scipy computes a float32 ψ in float64, scikit-learn in float32 as here)."""
    x = np.asarray(x)
    flat = np.ascontiguousarray(x, dtype=x.dtype if x.dtype in (np.float32, np.float64) else np.float64).reshape(-1)
    out = np.empty_like(flat)                     # both flat and contiguous: the blocks below are views
    n = min(PSI_BLOCK, flat.size)
    work, step, small = np.empty(n, flat.dtype), np.empty(n, flat.dtype), np.empty(n, bool)
    for s in range(0, flat.size, PSI_BLOCK):
        e = min(s + PSI_BLOCK, flat.size)
        _psi_into(flat[s:e], out[s:e], work[:e - s], step[:e - s], small[:e - s])
    return out.reshape(x.shape)


def _dirichlet_expectation(g: np.ndarray) -> np.ndarray:
    """exp E[log x] under Dirichlet(g), row by row."""
    e = digamma_positive(g)
    e -= digamma_positive(g.sum(axis=1, keepdims=True))
    return np.exp(e, out=e)


def _infer_documents(x: sp.csr_matrix, exp_beta: np.ndarray, alpha: float, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E-step: (γ, exp E[log θ]) iterated from `gamma`; a document stops once its mean |Δγ| < DOC_TOL and keeps
    the γ it stopped at. Most documents stop late and a few at every step, so the working rows (and their CSR and
    gather plan) are cut down only once COMPACT of them still iterate: stopped rows in between are computed and
    their result dropped, which costs less than copying the matrix at every step (1.13–1.16× per fit)."""
    gamma, beta_t = gamma.copy(), np.ascontiguousarray(exp_beta.T)     # (V, K): word rows gather fast
    exp_theta = _dirichlet_expectation(gamma)
    rows, xw = np.arange(x.shape[0]), x
    g, et, going = gamma, exp_theta, np.ones(x.shape[0], bool)   # written back into gamma, exp_theta
    plan, ratio = gather_plan(xw), xw.copy()
    for _ in range(DOC_ITERS):
        np.divide(xw.data, stored_mixture(xw, et, beta_t, plan=plan), out=ratio.data)   # x / p(w | θ), in place
        new = sparse_times_dense(ratio, beta_t)
        new *= et
        new += alpha
        change = np.abs(new - g).mean(axis=1)
        if not going.all():
            new[~going] = g[~going]
        g = new
        et = _dirichlet_expectation(g)
        going &= change >= DOC_TOL
        n = int(going.sum())
        if n == 0 or n < _COMPACT * len(rows):
            gamma[rows], exp_theta[rows] = g, et
            if n == 0:
                break
            rows, xw, g, et = rows[going], xw[going], g[going], et[going]
            going = np.ones(n, bool)
            plan, ratio = gather_plan(xw), xw.copy()
    else:
        gamma[rows], exp_theta[rows] = g, et
    return gamma, exp_theta


def _topic_statistics(x: sp.csr_matrix, exp_theta: np.ndarray, exp_beta: np.ndarray) -> np.ndarray:
    """Expected topic–word counts of the M-step, (K, V)."""
    ratio = responsibility_weights(x, exp_theta, np.ascontiguousarray(exp_beta.T))
    return np.asarray((ratio.T @ exp_theta).T) * exp_beta


def batch_lda(docs, cfg: LdaConfig) -> tuple[np.ndarray, np.ndarray]:
    """(normalised θ (M, K), topic–word parameters λ (K, V)) of batch VB with priors 1/K."""
    dtype = docs.dtype if docs.dtype in (np.float32, np.float64) else np.float64     # as scikit-learn
    x = sp.csr_matrix(docs, dtype=dtype)
    k = cfg.num_topics
    rng = np.random.RandomState(cfg.seed)
    lam = rng.gamma(INIT_SHAPE, INIT_SCALE, (k, x.shape[1])).astype(dtype)
    gamma = None
    for _ in range(cfg.max_iter):
        if gamma is None or not cfg.warm_start:
            gamma = rng.gamma(INIT_SHAPE, INIT_SCALE, (x.shape[0], k)).astype(dtype)
        exp_beta = _dirichlet_expectation(lam)
        gamma, exp_theta = _infer_documents(x, exp_beta, 1.0 / k, gamma)
        lam = 1.0 / k + _topic_statistics(x, exp_theta, exp_beta)
    gamma, _ = _infer_documents(x, _dirichlet_expectation(lam), 1.0 / k, np.ones((x.shape[0], k), dtype))
    return gamma / gamma.sum(axis=1, keepdims=True), lam


def fit_lda(docs, counts, cfg: LdaConfig = LdaConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(θ (M, K), expected topic–word counts (K, V) of the cells' own words) of batch LDA on `docs`."""
    if docs.shape[0] == 0:
        raise ValueError("LDA needs at least one cell")
    theta, lam = batch_lda(docs, cfg)
    phi = (lam / lam.sum(axis=1, keepdims=True)).astype(np.float64)
    topic_word = expected_counts_sparse(phi, sp.csr_matrix(counts), theta)   # each word split by responsibility
    return theta.astype(np.float32), topic_word.astype(np.float32)
