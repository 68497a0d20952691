"""CLEAR's steps 1–6 on a scipy sparse matrix (CPU, float64): the driver of the sparse path."""
from __future__ import annotations

import scipy.sparse as sp
import torch

from .steps import eigenpairs_wanted, embedding_from_blocks
from .steps_sparse import (block_eigendecomposition_sparse, build_laplacian_sparse, normalise_laplacian_sparse,
                           symmetrise_and_force_distinct_sparse)


def spectral_embedding(a: sp.csr_matrix, view_sizes, num_objects, eig_threshold, distinct) -> torch.Tensor:
    """The row-normalised n×m embedding of a validated sparse affinity."""
    p = symmetrise_and_force_distinct_sparse(a, view_sizes, distinct)
    laplacian, adjacency, degree = build_laplacian_sparse(p)
    lap_nrm = normalise_laplacian_sparse(laplacian, degree)
    need, threshold = eigenpairs_wanted(view_sizes, num_objects, eig_threshold, distinct)
    blocks = block_eigendecomposition_sparse(lap_nrm, adjacency, need, threshold)
    return embedding_from_blocks(blocks, a.shape[0], view_sizes, num_objects, eig_threshold, distinct)
