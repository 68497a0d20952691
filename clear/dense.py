"""CLEAR's steps 1–6 on a dense tensor (any device): the driver of the dense path."""
from __future__ import annotations

import torch

from .steps import (block_eigendecomposition, build_laplacian, eigenpairs_wanted, embedding_from_blocks,
                    normalise_laplacian, symmetrise_and_force_distinct)


def spectral_embedding(a: torch.Tensor, view_sizes, num_objects, eig_threshold, distinct) -> torch.Tensor:
    """The row-normalised n×m embedding of a validated dense affinity."""
    p = symmetrise_and_force_distinct(a, view_sizes, distinct)
    laplacian, adjacency, degree = build_laplacian(p)
    lap_nrm = normalise_laplacian(laplacian, degree)
    need, threshold = eigenpairs_wanted(view_sizes, num_objects, eig_threshold, distinct)
    blocks = block_eigendecomposition(lap_nrm, adjacency, need, threshold)
    return embedding_from_blocks(blocks, a.shape[0], view_sizes, num_objects, eig_threshold, distinct)
