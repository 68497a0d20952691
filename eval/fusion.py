"""Fusion: robots' snapshots + a matching method → one map with global labels (FusedMap)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

import clear
from train.snapshot import Snapshot, TopicDescriptor

# Methods of the paper's protocol plus shoal's own default; `single`/`single-merged` are runs, not matchings.
METHODS = ("clear-cos-auto", "clear-cos-0.75", "clear-to-0.75", "hungarian-l1", "hungarian-l2",
           "hungarian-cos", "spectral", "id")
RECOMMENDED = "clear-cos-auto"
log = logging.getLogger("shoal.fusion")


@dataclass
class FusionConfig:
    """Settings of shoal's own variant (clear-<metric>-auto); defaults chosen on a training world (README).

    auto_tau: None = the label-free valley of the similarity histogram, a number = that fixed τ.
    weighting: "none", or "lift" = descriptors divided by the team's mean word distribution before the
    similarity, so words every terrain shares (colour casts, blur) stop making unrelated topics look alike.
    """
    auto_merge_own: bool = True
    auto_tau: float | None = 0.80
    weighting: str = "lift"
    hungarian_max_distance: float | None = None


@dataclass
class FusedMap:
    """Every robot's cells with a global label; `robot` indexes `robots`. Duplicated world cells are kept."""
    cell_ids: np.ndarray
    coords: np.ndarray
    labels: np.ndarray
    robot: np.ndarray
    weights: np.ndarray
    robots: list[str]
    method: str

    @property
    def num_labels(self) -> int:
        return int(len(np.unique(self.labels)))

    def deduplicated(self) -> "FusedMap":
        """One label per world cell: the label with the largest summed word weight over robots that saw it."""
        if len(self.cell_ids) == 0:
            return self
        pairs, inv = np.unique(np.stack([self.cell_ids, self.labels], 1), axis=0, return_inverse=True)
        w = np.bincount(inv.ravel(), weights=self.weights + 1e-9)
        order = np.lexsort((-w, pairs[:, 0]))
        pairs = pairs[order]
        first = np.ones(len(pairs), bool)
        first[1:] = pairs[1:, 0] != pairs[:-1, 0]
        ids, labels = pairs[first, 0], pairs[first, 1]
        _, pos = np.unique(self.cell_ids, return_index=True)  # cell ids sorted like `ids`
        return FusedMap(ids, self.coords[pos], labels, np.full(len(ids), -1), np.bincount(
            np.searchsorted(ids, self.cell_ids), weights=self.weights, minlength=len(ids)), self.robots, self.method)


def check_compatible(snaps: Sequence[Snapshot]) -> None:
    """Fusion refuses snapshots built on different vocabularies or cell sizes."""
    if not snaps:
        raise ValueError("no snapshots to fuse")
    ref = snaps[0]
    for s in snaps[1:]:
        if s.vocab_hash != ref.vocab_hash:
            raise ValueError(f"vocabulary mismatch: robot {s.robot} has {s.vocab_hash}, robot {ref.robot} {ref.vocab_hash}")
        if s.descriptor.topic_word.shape[1] != ref.descriptor.topic_word.shape[1]:
            raise ValueError(f"robot {s.robot}: descriptor width differs from robot {ref.robot}")
        if s.cell_size != ref.cell_size:
            raise ValueError(f"robot {s.robot}: cell size {s.cell_size} differs from {ref.cell_size}")


def parse_method(method: str) -> tuple[str, str | None, float | str | None]:
    """'clear-cos-0.75' → ('clear', 'cos', 0.75); 'hungarian-l2' → ('hungarian', 'l2', None); 'id' → ('id', None, None)."""
    parts = method.split("-")
    kind = parts[0]
    if kind in ("id", "spectral") and len(parts) == 1:
        return kind, None, None
    if kind == "hungarian" and len(parts) == 2 and parts[1] in ("l1", "l2", "cos"):
        return kind, parts[1], None
    if kind == "clear" and len(parts) == 3 and parts[1] in ("cos", "to"):
        if parts[2] == "auto":
            return kind, parts[1], "auto"
        try:
            return kind, parts[1], float(parts[2])
        except ValueError:
            pass
    raise ValueError(f"unknown matching method {method!r}; known: {', '.join(METHODS)} (clear-<cos|to>-<tau|auto>)")


def match_topics(descriptors: Sequence[np.ndarray], method: str, cfg: FusionConfig = FusionConfig()) -> np.ndarray:
    """Global label of every (robot, used topic) row, in robot order; descriptors are (K_r, V) expected counts."""
    kind, metric, tau = parse_method(method)
    sizes = [int(d.shape[0]) for d in descriptors]
    X = np.concatenate(descriptors, axis=0).astype(np.float64)
    if kind == "id":
        raise ValueError("'id' matching uses topic indices, not descriptors; see fuse_snapshots")
    if kind == "hungarian":
        dist = {"l1": "l1", "l2": "l2", "cos": "cosdist"}[metric]
        m = clear.match_hungarian(_distributions(X), sizes, metric=dist, max_distance=cfg.hungarian_max_distance)
        return m.labels.cpu().numpy()
    P = _distributions(X)
    if kind == "spectral":
        return clear.match_spectral(_similarity(P, "cos"), sizes).labels.cpu().numpy()
    if tau == "auto":
        sim = _similarity(reweight(P, cfg.weighting), metric)
        t = pick_threshold(sim, sizes) if cfg.auto_tau is None else cfg.auto_tau
        m = clear.match(clear.association_graph(sim, t), sizes, distinct=not cfg.auto_merge_own)
    else:
        m = clear.match(clear.association_graph(_similarity(P, metric), float(tau)), sizes)
    return m.labels.cpu().numpy()


def reweight(P: np.ndarray, weighting: str) -> np.ndarray:
    if weighting == "none":
        return P
    if weighting == "lift":
        return P / (P.mean(axis=0, keepdims=True) + 1e-6)
    raise ValueError(f"unknown descriptor weighting {weighting!r} (none | lift)")


def _similarity(P: np.ndarray, metric: str) -> np.ndarray:
    sim = clear.similarity(P, metric=metric)
    return sim.cpu().numpy() if hasattr(sim, "cpu") else np.asarray(sim)


def pick_threshold(sim: np.ndarray, sizes: Sequence[int]) -> float:
    """Label-free τ from the similarity distribution; one robot alone uses its own topics' pairs."""
    try:
        return clear.auto_threshold(sim, sizes if len(sizes) > 1 else None)
    except ValueError as e:  # too few or identical similarities: no valley to find
        log.warning("automatic τ unavailable (%s); using τ = %.2f", e, clear.DEFAULT_TAU)
        return clear.DEFAULT_TAU


def _distributions(X: np.ndarray) -> np.ndarray:
    return X / np.maximum(X.sum(axis=1, keepdims=True), 1e-12)


def topic_tables(snaps: Sequence[Snapshot], method: str, cfg: FusionConfig) -> list[np.ndarray]:
    """Per robot, a (K,) table local topic → global label (-1 for topics never used, which are never sent)."""
    tables = [np.full(s.descriptor.num_topics, -1, dtype=np.int64) for s in snaps]
    if parse_method(method)[0] == "id":
        return [np.arange(s.descriptor.num_topics) for s in snaps]
    used = [s.descriptor.used_topics(s.local_map) for s in snaps]
    labels = match_topics([s.descriptor.topic_word[u] for s, u in zip(snaps, used)], method, cfg)
    start = 0
    for t, u in zip(tables, used):
        t[u] = labels[start:start + len(u)]
        start += len(u)
    return tables


def fuse_snapshots(snaps: Sequence[Snapshot], method: str = RECOMMENDED, cfg: FusionConfig = FusionConfig()) -> FusedMap:
    """Concatenate every robot's cells, each labelled by its local argmax topic's global label.

    Robots with an empty map have nothing to fuse and are left out (logged)."""
    check_compatible(snaps)
    empty = [s.robot for s in snaps if len(s.local_map.cell_ids) == 0]
    if empty:
        log.warning("fusion: robots %s have empty maps and are left out", empty)
        snaps = [s for s in snaps if len(s.local_map.cell_ids)]
        if not snaps:
            raise ValueError("no robot has a non-empty map to fuse")
    tables = topic_tables(snaps, method, cfg)
    labels = np.concatenate([t[s.local_map.labels()] for t, s in zip(tables, snaps)]).astype(np.int64)
    keep = labels >= 0  # a cell whose topic has no weight (inconsistent input) has no global label
    if not keep.all():
        log.warning("fusion: %d cells whose topic carries no weight are left out", int((~keep).sum()))
    cat = lambda f, dt: np.concatenate([f(s).astype(dt) for s in snaps])[keep]  # noqa: E731
    return FusedMap(
        cell_ids=cat(lambda s: s.local_map.cell_ids, np.int64), coords=cat(lambda s: s.local_map.coords, np.float64),
        labels=labels[keep],
        robot=np.concatenate([np.full(len(s.local_map.cell_ids), i, np.int64) for i, s in enumerate(snaps)])[keep],
        weights=cat(lambda s: s.local_map.word_totals, np.float64), robots=[s.robot for s in snaps], method=method)


def merge_own_topics(snap: Snapshot, cfg: FusionConfig = FusionConfig()) -> Snapshot:
    """'single-merged': one robot's duplicate topics merged by the same CLEAR step as clear-cos-auto
    (same weighting and τ, distinct=False, one view) — the fair single-robot comparison."""
    used = snap.descriptor.used_topics(snap.local_map)
    if len(used) == 0:
        raise ValueError(f"robot {snap.robot}: an empty map has no topics to merge")
    P = _distributions(snap.descriptor.topic_word[used].astype(np.float64))
    sim = _similarity(reweight(P, cfg.weighting), "cos")
    t = pick_threshold(sim, [len(used)]) if cfg.auto_tau is None else cfg.auto_tau
    labels = clear.match(clear.association_graph(sim, t), [len(used)], distinct=False).labels.cpu().numpy()
    table = np.zeros(snap.descriptor.num_topics, dtype=np.int64)
    table[used] = labels
    K = int(labels.max()) + 1
    theta = np.zeros((len(snap.local_map.cell_ids), K), dtype=np.float32)
    np.add.at(theta.T, table[used], snap.local_map.theta[:, used].T)
    tw = np.zeros((K, snap.descriptor.topic_word.shape[1]), np.float32)
    np.add.at(tw, table[used], snap.descriptor.topic_word[used])
    w = np.bincount(table[used], weights=snap.descriptor.topic_weights[used], minlength=K).astype(np.float32)
    return replace(snap, descriptor=TopicDescriptor(tw, w), local_map=replace(snap.local_map, theta=theta))
