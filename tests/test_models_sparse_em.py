"""Sparse EM on CSR documents agrees with the dense torch EM it stands in for."""
import numpy as np
import scipy.sparse as sp
import torch

from models.sparse_em import refine_theta_sparse, row_blocks
from models.topic_model import refine_theta


def test_sparse_refinement_matches_dense_em_across_blocks_and_empty_cells():
    rng = np.random.default_rng(2)
    V, K, M = 50, 4, 9000                       # more cells than one row block (8192) and one gather block (4096)
    phi = rng.dirichlet(np.full(V, 0.2), K)          # float64: the two sum in different orders
    docs = rng.poisson(0.3, (M, V)).astype(np.float64)
    docs[::97] = 0                              # cells with no words keep their θ
    theta0 = rng.dirichlet(np.ones(K), M)
    assert len(list(row_blocks(M))) == 2
    got = refine_theta_sparse(phi, sp.csr_matrix(docs), theta0, iters=12)
    want = refine_theta(torch.from_numpy(phi), torch.from_numpy(docs), torch.from_numpy(theta0), 12).numpy()
    assert np.allclose(got, want, atol=1e-9)
    assert np.array_equal(got[::97], theta0[::97])
