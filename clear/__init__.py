"""clear: consistent multi-view matching (CLEAR, Fathian et al., T-RO 2020) in torch, plus descriptor
similarities, association graphs and baselines. Depends only on torch, numpy and scipy.

    import clear
    sim = clear.similarity(descriptors, metric="cos")          # n×n, rows ordered view by view
    graph = clear.association_graph(sim, tau=0.75)             # noisy binary associations
    result = clear.match(graph, view_sizes)                    # Matching(labels, num_objects, lifting)
"""
from .baselines import match_hungarian, match_id, match_spectral
from .graph import DEFAULT_TAU, association_graph
from .matching import Matching, matching_from_labels
from .multiway import SPARSE_MIN_ITEMS, match
from .similarity import METRICS, distance, similarity
from .thresholds import ThresholdChoice, histogram_threshold, stable_threshold
from .synthetic import pairwise_scores, permutation_problem, sparse_permutation_problem

__all__ = [
    "Matching", "matching_from_labels", "match", "SPARSE_MIN_ITEMS",
    "similarity", "distance", "METRICS", "association_graph", "histogram_threshold", "DEFAULT_TAU",
    "stable_threshold", "ThresholdChoice",
    "match_id", "match_hungarian", "match_spectral",
    "pairwise_scores", "permutation_problem", "sparse_permutation_problem",
]
