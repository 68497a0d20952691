"""The peer a user would try instead: scikit-learn's batch LDA on a robot's cells (same cells, same documents).

A cell's document is its words plus half its neighbours' (as the neural model's), K topics, batch variational
Bayes over every cell the robot mapped. Used by eval/ as a comparison row, never by a robot's online run.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.decomposition import LatentDirichletAllocation


@dataclass(frozen=True)
class LdaConfig:
    num_topics: int = 16      # the neural model's K
    max_iter: int = 25        # batch VB passes over all cells
    seed: int = 0


def fit_lda(docs: np.ndarray, counts: np.ndarray, cfg: LdaConfig = LdaConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(θ (M, K), expected topic–word counts (K, V) of the cells' own words) of batch LDA on `docs`."""
    if len(docs) == 0:
        raise ValueError("LDA needs at least one cell")
    lda = LatentDirichletAllocation(n_components=cfg.num_topics, max_iter=cfg.max_iter, random_state=cfg.seed,
                                    learning_method="batch")
    theta = lda.fit_transform(docs)
    phi = lda.components_ / lda.components_.sum(axis=1, keepdims=True)
    p_w = np.maximum(theta @ phi, 1e-12)
    topic_word = phi * (theta.T @ (counts / p_w))       # each observed word split by its responsibility
    return theta.astype(np.float32), topic_word.astype(np.float32)
