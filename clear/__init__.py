"""clear: consistent multi-view matching (CLEAR, Fathian et al., T-RO 2020) in torch, plus descriptor
similarities, association graphs and baselines. Depends only on torch, numpy and scipy.

    import clear
    sim = clear.similarity(descriptors, metric="cos")          # n×n, rows ordered view by view
    graph = clear.association_graph(sim, tau=0.75)             # noisy binary associations
    graph = clear.sparse_association_graph(descriptors, "cos", tau=0.75, k=32)   # large n: sparse, block by block
    result = clear.match(graph, view_sizes)                    # Matching(labels, num_objects, lifting)
"""
from .baselines import match_hungarian, match_id, match_spectral
from .graph import DEFAULT_TAU, KEEP_RULES, association_graph, sparse_association_graph
from .matching import Matching, matching_from_labels
from .multiway import SPARSE_MIN_ITEMS, match
from .similarity import METRICS, distance, similarity
from .thresholds import ThresholdChoice, histogram_threshold, stable_threshold
from .synthetic import pairwise_scores, permutation_problem, sparse_permutation_problem

__all__ = [
    "Matching", "matching_from_labels", "match", "SPARSE_MIN_ITEMS",
    "similarity", "distance", "METRICS", "association_graph", "sparse_association_graph", "KEEP_RULES",
    "histogram_threshold", "DEFAULT_TAU",
    "stable_threshold", "ThresholdChoice",
    "match_id", "match_hungarian", "match_spectral",
    "pairwise_scores", "permutation_problem", "sparse_permutation_problem",
]
