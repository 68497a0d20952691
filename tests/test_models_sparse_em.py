"""Sparse EM on CSR documents agrees with the dense torch EM steps it stands in for."""
import numpy as np
import scipy.sparse as sp
import torch

from models.sparse_em import refine_theta_sparse, row_blocks, sparse_times_dense
from models.topic_model import em_step


def test_sparse_refinement_matches_dense_em_across_blocks_and_empty_cells():
    rng = np.random.default_rng(2)
    V, K, M = 50, 4, 9000                       # more cells than one row block (8192) and one gather block (4096)
    phi = rng.dirichlet(np.full(V, 0.2), K)          # float64: the two sum in different orders
    docs = rng.poisson(0.3, (M, V)).astype(np.float64)
    docs[::97] = 0                              # cells with no words keep their θ
    theta0 = rng.dirichlet(np.ones(K), M)
    assert len(list(row_blocks(M))) == 2
    got = refine_theta_sparse(phi, sp.csr_matrix(docs), theta0, iters=12)
    phi_t, docs_t, want = torch.from_numpy(phi), torch.from_numpy(docs), torch.from_numpy(theta0)
    for _ in range(12):   # the sparse path is plain EM (the team re-inference), not the map's SQUAREM
        want = em_step(phi_t, docs_t, want, docs_t.sum(1, keepdim=True) > 0)
    want = want.numpy()
    assert np.allclose(got, want, atol=1e-9)
    assert np.array_equal(got[::97], theta0[::97])


def test_sparse_times_dense_is_scipys_product_bit_for_bit():
    """torch's CSR kernel sums each row's stored words in storage order, as scipy's does: the LDA peer and the
    team re-inference keep their results exactly (float32 and float64, a sliced CSR, an empty row, no rows)."""
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        x = sp.random(700, 277, density=0.25, random_state=4, dtype=dtype, format="csr")
        x = x[rng.permutation(700)[:600]]                     # row slicing: the E-step's compaction does it
        x = sp.vstack([sp.csr_matrix((x.data * 37, x.indices, x.indptr), shape=x.shape),
                       sp.csr_matrix((1, 277), dtype=dtype)], format="csr")   # and an empty row
        d = rng.gamma(0.5, 2.0, (277, 16)).astype(dtype)
        got = sparse_times_dense(x, d)
        assert got.dtype == dtype and np.array_equal(got, x @ d)
    mixed = sparse_times_dense(x.astype(np.float32), d)                # float32 words, float64 topics: scipy's
    assert mixed.dtype == np.float64 and np.array_equal(mixed, x.astype(np.float32) @ d)
    empty = sp.csr_matrix((0, 277), dtype=np.float32)
    assert sparse_times_dense(empty, np.ones((277, 16), np.float32)).shape == (0, 16)
