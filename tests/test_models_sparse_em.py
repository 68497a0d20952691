"""Sparse EM on CSR documents agrees with the dense torch EM steps it stands in for."""
import numpy as np
import scipy.sparse as sp
import torch

from models.sparse_em import refine_theta_sparse, row_blocks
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
