"""Matching topics across robots: descriptors → global labels, and the catalogue of matchings by name.

A matching is the descriptor step of a method (eval/methods.py holds the methods, each a whole strategy): CLEAR on
any similarity of `clear.METRICS` at any τ (`clear-<metric>-<τ|auto>`), Hungarian on a distance, spectral, or ID
(topic indices as labels). Whether shoal's variant and its post-step (the interleave merge) apply is a field of
the matching.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

import clear
from data.config_dicts import config_from_dict
from models.device import check_device_setting, resolve_device
from models.vocabulary import VocabConfig

@dataclass(frozen=True)
class FusionConfig:
    """Settings of shoal's variant (clear-corr-<τ|auto>); defaults: docs/decisions/ (tau, lift-weighting, interleave).

    merge_own: a robot's own duplicate topics may merge (CLEAR without per-view distinctness).
    weighting: "lift" = descriptors divided by the team's mean word distribution before the similarity, so
    words every terrain shares (colour casts, blur) stop making unrelated topics look alike; or "none".
    tau_step, tau_upper: the grid of the stable-τ search (clear.stable_threshold) for -auto.
    interleave_threshold, interleave_min_share: after the matching, global labels that each hold at least that
    share of the map's cells and interleave cell by cell by at least the threshold are one terrain and merge
    (eval/interleave.py; 0 = off). clear-corr methods only, and so flowback, lda and single-merged.
    device: where CLEAR's tensors live (the clear-* matchings, the τ search included): auto (the GPU where torch
    sees one, else the CPU), cpu, cuda or cuda:N (models/device.py).
    sparse_graph_from, sparse_graph_k, sparse_graph_keep: from `sparse_graph_from` topics on, CLEAR's association
    graph is built block by block (clear.sparse_association_graph: the same τ rule, each topic keeping at most
    `sparse_graph_k` of the pairs above τ, chosen by `sparse_graph_keep`), never the dense n×n similarity; below it,
    the dense graph as always (docs/decisions/sparse-graph.md).
    shared_cell_vote: the flow-back's rows of a cell that several robots label differently take the word-weighted
    label vote of the cell's 3×3×3 block (eval/cellvote.py): misregistered cells where drifting tracks overlap.
    Off: where parts overlap it raises the map by 0.00–0.03 with or without drift, so it does not repair what drift
    costs and it moves the ideal team by more than 0.01; with disjoint parts nothing moves (docs/robustness.md).
    colour_translation, colour_prior, colour_rounds, colour_bins: the flow-back first translates every robot's
    colour words into the team's (eval/colourwords.py: a translation per robot and colour block, fitted from the
    matched topics under a prior towards the identity worth `colour_prior` of its colour words, `colour_rounds`
    rounds of translate-and-match; `colour_bins` the vocabulary's hue (+ grey) and intensity bins, its last words).
    On by default: docs/decisions/colour-translation.md.
    """
    merge_own: bool = True
    weighting: str = "lift"
    tau_step: float = 0.02
    tau_upper: float = 0.85
    hungarian_max_distance: float | None = None
    interleave_threshold: float = 0.35
    interleave_min_share: float = 0.02
    device: str = "auto"
    sparse_graph_from: int = 4096
    sparse_graph_k: int = 32
    sparse_graph_keep: str = "sample"
    shared_cell_vote: bool = False   # the flow-back: cells robots label differently voted over 3×3×3 (cellvote.py)
    colour_translation: bool = True    # the flow-back: robots' colour words translated into the team's first
    colour_prior: float = 0.03         # the identity's weight in each translation (docs/decisions/colour-translation.md)
    colour_rounds: int = 3
    colour_bins: tuple = VocabConfig().colour_bins   # the default vocabulary's (13, 8); the experiment checks its own

    def __post_init__(self):
        check_device_setting(self.device, "fusion.device")
        if self.weighting not in ("lift", "none"):
            raise ValueError(f"fusion weighting must be lift or none, got {self.weighting!r}")
        if not (0 < self.tau_step < 1 and 0 < self.tau_upper <= 1):
            raise ValueError(f"fusion tau_step must be in (0, 1) and tau_upper in (0, 1], got {self.tau_step}, "
                             f"{self.tau_upper}")
        if not (0 <= self.interleave_threshold <= 1 and 0 <= self.interleave_min_share < 1):
            raise ValueError(f"interleave_threshold must be in [0, 1] and interleave_min_share in [0, 1), got "
                             f"{self.interleave_threshold}, {self.interleave_min_share}")
        if self.sparse_graph_from < 1 or self.sparse_graph_k < 1 or self.sparse_graph_keep not in clear.KEEP_RULES:
            raise ValueError(f"fusion sparse_graph_from and sparse_graph_k must be >= 1 and sparse_graph_keep one of "
                             f"{clear.KEEP_RULES}, got {self.sparse_graph_from}, {self.sparse_graph_k}, "
                             f"{self.sparse_graph_keep!r}")
        if not (self.colour_prior > 0 and isinstance(self.colour_rounds, int) and self.colour_rounds >= 1
                and len(self.colour_bins) >= 1 and all(isinstance(b, int) and b >= 1 for b in self.colour_bins)):
            raise ValueError(f"colour_prior must be > 0, colour_rounds an int >= 1 and colour_bins positive ints, got "
                             f"{self.colour_prior}, {self.colour_rounds}, {self.colour_bins}")
        if self.hungarian_max_distance is not None and not self.hungarian_max_distance > 0:
            raise ValueError(f"hungarian_max_distance must be > 0 or null, got {self.hungarian_max_distance}")

    @classmethod
    def from_dict(cls, d: dict) -> "FusionConfig":
        return config_from_dict(cls, d, "fusion")


# --- how each kind matches: (K_r × V expected-count descriptors per robot, cfg, method) → global labels ---------
def distributions(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(x.sum(axis=1, keepdims=True), 1e-12)


def reweight(p: np.ndarray, weighting: str) -> np.ndarray:
    if weighting == "none":
        return p
    if weighting == "lift":
        return p / (p.mean(axis=0, keepdims=True) + 1e-6)
    raise ValueError(f"unknown descriptor weighting {weighting!r} (none | lift)")


def similarity_matrix(p: np.ndarray, metric: str, q: np.ndarray | None = None) -> np.ndarray:
    """clear.similarity of the rows of p with themselves (or with the rows of q), as numpy."""
    sim = clear.similarity(p, q, metric=metric)
    return sim.cpu().numpy() if hasattr(sim, "cpu") else np.asarray(sim)


def choose_tau(sim, sizes: Sequence[int], weights: np.ndarray, distinct: bool, cfg: FusionConfig) -> float:
    """Label-free τ for this mission: the most stable τ of CLEAR's matching (clear.stable_threshold, on the
    similarity's device), each topic weighted by its word mass. Too few topics to judge (< 3) → every topic apart
    (τ above any similarity)."""
    if len(sim) < 3:
        return float(sim.max()) + 1.0
    return clear.stable_threshold(sim, sizes, weights=weights, step=cfg.tau_step, upper=cfg.tau_upper,
                                  distinct=distinct).tau


def _match_with_hungarian(x: np.ndarray, sizes, cfg: FusionConfig, method: "Matching") -> np.ndarray:
    dist = {"l1": "l1", "l2": "l2", "cos": "cosdist"}[method.metric]
    return clear.match_hungarian(distributions(x), sizes, metric=dist,
                                 max_distance=cfg.hungarian_max_distance).labels.cpu().numpy()


def _match_with_spectral(x: np.ndarray, sizes, cfg: FusionConfig, method: "Matching") -> np.ndarray:
    return clear.match_spectral(similarity_matrix(distributions(x), method.metric), sizes).labels.cpu().numpy()


def match_with_clear(x: np.ndarray, sizes, cfg: FusionConfig, method: "Matching") -> np.ndarray:
    """The paper's CLEAR on raw distributions (one topic per robot each), or shoal's variant (`corr`: lifted
    descriptors, own-topic merge per cfg); τ fixed or chosen per mission. It runs on cfg.device."""
    ours = method.variant
    p = distributions(x)
    descriptors = reweight(p, cfg.weighting) if ours else p
    distinct = not (ours and cfg.merge_own)
    dev = resolve_device(cfg.device, "fusion.device")
    if len(x) >= cfg.sparse_graph_from:   # scipy's sparse graph: on the CPU whatever the device
        return clear.match(sparse_graph(descriptors, cfg, method), sizes, distinct=distinct).labels.cpu().numpy()
    # on the device: so are the graph and every CLEAR run
    sim = clear.similarity(torch.as_tensor(descriptors, device=dev), metric=method.metric)
    tau = choose_tau(sim, sizes, x.sum(axis=1), distinct, cfg) if method.tau == "auto" else float(method.tau)
    return clear.match(clear.association_graph(sim, tau), sizes, distinct=distinct).labels.cpu().numpy()


def sparse_graph(descriptors: np.ndarray, cfg: FusionConfig, method: "Matching"):
    """A large fusion's association graph, block by block (clear.sparse_association_graph) at the method's fixed τ.
    The label-free τ judges CLEAR's matching on the dense similarity, which is what this path never builds."""
    if method.tau == "auto":
        raise ValueError(f"{method.name}: a label-free τ needs the dense similarity of all {len(descriptors)} "
                         f"topics, from fusion.sparse_graph_from = {cfg.sparse_graph_from} on; use a fixed τ (e.g. "
                         f"{RECOMMENDED})")
    return clear.sparse_association_graph(descriptors, method.metric, float(method.tau), k=cfg.sparse_graph_k,
                                          keep=cfg.sparse_graph_keep)


@dataclass(frozen=True)
class Matching:
    """name; metric and τ of its similarity; match: (stacked descriptors, sizes, cfg, self) → labels, None = topic
    indices as labels (no descriptor is needed); variant: shoal's variant of CLEAR (lifted descriptors, a robot's own
    topics may merge, and after it global labels that interleave cell by cell merge: eval/interleave.py, when
    FusionConfig.interleave_threshold > 0)."""
    name: str
    metric: str | None = None
    tau: float | str | None = None
    match: Callable | None = None
    variant: bool = False

    @property
    def uses_descriptors(self) -> bool:
        return self.match is not None


_HUNGARIAN = {"l1": "l1", "l2": "l2", "cos": "cos"}
# The recommended matching (the flow-back and the own-topic merge build on it): the best mean flow-back map and the
# smallest worst-world loss on the training worlds of both kinds (docs/decisions/tau.md)
RECOMMENDED = "clear-corr-0.65"


def matching(name: str) -> Matching:
    """The matching a name spells: id, spectral, hungarian-<l1|l2|cos>, clear-<metric>-<τ|auto>. shoal's variant
    (clear-corr-*: lifted descriptors, own-topic merge, interleaved labels merged) is the variant."""
    parts = name.split("-")
    if name == "id":
        return Matching(name)
    if name == "spectral":
        return Matching(name, "cos", match=_match_with_spectral)
    if len(parts) == 2 and parts[0] == "hungarian" and parts[1] in _HUNGARIAN:
        return Matching(name, parts[1], match=_match_with_hungarian)
    if len(parts) == 3 and parts[0] == "clear" and parts[1] in clear.METRICS:
        try:
            tau = "auto" if parts[2] == "auto" else float(parts[2])
        except ValueError:
            tau = None
        if tau is not None:
            return Matching(name, parts[1], tau, match_with_clear, variant=parts[1] == "corr")
    raise ValueError(f"unknown matching {name!r}: id, spectral, hungarian-<l1|l2|cos> or "
                     f"clear-<{'|'.join(clear.METRICS)}>-<tau|auto>")


def match_topics(descriptors: Sequence[np.ndarray], name: str, cfg: FusionConfig = FusionConfig()) -> np.ndarray:
    """Global label of every (robot, used topic) row, in robot order; descriptors are (K_r, V) expected counts."""
    m = matching(name)
    if m.match is None:
        raise ValueError(f"{name!r} labels by topic index, not by matching descriptors")
    sizes = [int(d.shape[0]) for d in descriptors]
    return m.match(np.concatenate(descriptors, axis=0).astype(np.float64), sizes, cfg, m)
