"""Colour words across cameras: each robot's hue and intensity words translated into the team's, label-free.

A robot's camera (white balance, exposure, gamma) moves the hue and intensity words of every block, so the same
terrain has other colour words on another robot: its topics match less well and, worse, the flow-back's pooled team
topics describe no robot's cells (docs/decisions/colour-translation.md). Within one robot the words stay consistent,
so the node can learn, per robot and per colour block (the hue words with their grey word, the intensity words), a
translation T (B × B, rows sum to 1: the share of the robot's word i that is the team's word j) from the topics the
matching put together: the robot's own topics of a global label should, translated, have the colour words of the
other robots' topics of that label. Each T is fitted by EM (the robot's word is a hidden cause of the team's
word, as a noisy channel) under a prior towards the identity, worth `colour_prior` of the robot's colour words:
with cameras that agree T stays near the identity. The robot's descriptor and cell documents are translated, the
topics matched again, and so for `colour_rounds` rounds; the flow-back then pools and re-infers on translated words.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from train.snapshot import Snapshot, TopicDescriptor
from train.teamtopics import translate

EM_STEPS = 100   # a 13 × 13 channel from ~10 topics settles in a few dozen


def channel_em(P: np.ndarray, Q: np.ndarray, w: np.ndarray, prior: float, steps: int = EM_STEPS) -> np.ndarray:
    """Row-stochastic T (B, B) with P T ≈ Q: P, Q (k, B) row distributions (a robot's topic, the team's topic of its
    label), w (k,) each row's weight; prior: pseudo-counts on T's diagonal (a Dirichlet prior towards the identity)."""
    B = P.shape[1]
    T = np.full((B, B), 0.1 / B) + 0.9 * np.eye(B)
    for _ in range(steps):
        ratio = w[:, None] * Q / np.maximum(P @ T, 1e-12)
        counts = T * (P.T @ ratio) + prior * np.eye(B)   # expected counts of (robot word i, team word j)
        T = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1e-12)
    return T


def _by_label(topic_word: np.ndarray, table: np.ndarray, m: int) -> np.ndarray:
    """(m, V) the summed word counts of a robot's topics of each global label (−1: left out)."""
    out = np.zeros((m, topic_word.shape[1]))
    keep = table >= 0
    np.add.at(out, table[keep], topic_word[keep].astype(np.float64))
    return out


def estimate_translations(descriptors: Sequence[np.ndarray], tables: Sequence[np.ndarray], blocks: Sequence[slice],
                          prior: float) -> list[list[np.ndarray]]:
    """Per robot, per colour block, the translation of its words into the other robots' (identity where it shares
    no label with another robot)."""
    m = max((int(t.max()) + 1 for t in tables if len(t)), default=0)
    own = [_by_label(d, t, m) for d, t in zip(descriptors, tables)]
    pooled = np.sum(own, axis=0) if own else np.zeros((0, 0))
    out = []
    for o in own:
        per_block = []
        for b in blocks:
            P, Q = o[:, b], pooled[:, b] - o[:, b]
            ok = (P.sum(axis=1) > 0) & (Q.sum(axis=1) > 0)
            eye = np.eye(b.stop - b.start)
            if not ok.any():
                per_block.append(eye)
                continue
            w = P[ok].sum(axis=1)
            P_, Q_ = P[ok] / w[:, None], Q[ok] / Q[ok].sum(axis=1, keepdims=True)
            per_block.append(channel_em(P_, Q_, w, prior * float(w.sum())))
        out.append(per_block)
    return out


def translated_snapshot(s: Snapshot, translations: Sequence[np.ndarray], blocks: Sequence[slice]) -> Snapshot:
    tw = translate(s.descriptor.topic_word, translations, blocks).astype(s.descriptor.topic_word.dtype)
    return replace(s, descriptor=TopicDescriptor(tw, s.descriptor.topic_weights))


def compose(old: list[list[np.ndarray]] | None, new: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """Translations of translated words: first `old`, then `new`."""
    return new if old is None else [[a @ b for a, b in zip(o, n)] for o, n in zip(old, new)]
