"""Team topics that flow back to the robots (beyond the paper).

After a fusion, each global label's pooled descriptor (the sum of the expected word counts of every robot topic
matched to it) is a team topic. The team topics go back to every robot, which re-infers its own cells with them
(the same EM as its map inference, over the team's topics instead of its own) and smooths those labels over its
cell grid (a Potts step), so every robot names the same terrain the same way, with statistics pooled over the
team. Anchor: Doherty, Flaspohler, Roy, Girdhar, IROS 2018 (distributed topic models that share topics instead of
observations).
The downlink message that carries them is train/fleet/downlink.py.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from models.cells import grid_neighbours
from models.sparse_em import refine_theta_sparse, row_blocks

_FLOOR = 1e-6   # every word keeps this share of a topic's mean mass: no word is impossible under a team topic


@dataclass(frozen=True)
class TeamTopics:
    round: int               # which fusion made them (increasing)
    vocab_hash: str
    topic_word: np.ndarray   # (m, V) word distributions, rows sum to 1
    # The node's colour translation (eval/colourwords.py), when on: the colour blocks' sizes (the vocabulary's last
    # sum(colour_bins) words) and, per robot, one row-stochastic (B, B) channel per block from its words to the team's.
    colour_bins: tuple[int, ...] = ()
    translations: dict[str, tuple[np.ndarray, ...]] = field(default_factory=dict)

    @property
    def num_topics(self) -> int:
        return int(self.topic_word.shape[0])

    def documents_for(self, robot: str, docs):
        """A robot's cell documents in the team's words (its colour words translated; unchanged without)."""
        t = self.translations.get(robot)
        return docs if t is None else translate(docs, t, colour_blocks(docs.shape[1], self.colour_bins))


def colour_blocks(vocab_size: int, bins: Sequence[int]) -> list[slice]:
    """The colour words' blocks (the last sum(bins) words of the vocabulary, in order: hue + grey, intensity)."""
    start = vocab_size - int(sum(bins))
    if start < 0 or any(b < 1 for b in bins):
        raise ValueError(f"colour bins {tuple(bins)} do not fit a vocabulary of {vocab_size} words")
    out = []
    for b in bins:
        out.append(slice(start, start + int(b)))
        start += int(b)
    return out


def translate(x, translations: Sequence[np.ndarray], blocks: Sequence[slice]):
    """Rows of word counts (dense or CSR) with each colour block through its translation (the other words kept)."""
    if sp.issparse(x):
        x = sp.csr_matrix(x)
        parts = [x[:, :blocks[0].start]] + [sp.csr_matrix(x[:, b] @ T) for b, T in zip(blocks, translations)]
        return sp.hstack(parts + [x[:, blocks[-1].stop:]], format="csr")
    y = np.array(x, dtype=np.float64, copy=True)
    for b, T in zip(blocks, translations):
        y[:, b] = y[:, b] @ T
    return y.astype(np.asarray(x).dtype)


def pooled_team_topics(descriptors: list[np.ndarray], tables: list[np.ndarray], vocab_hash: str,
                       round_: int = 0) -> TeamTopics:
    """Team topic g = the normalised sum of every robot topic k with tables[r][k] == g (−1: not matched)."""
    m = max((int(t.max()) for t in tables if len(t)), default=-1) + 1
    if m <= 0:
        raise ValueError("no matched topics to pool into team topics")
    pooled = np.zeros((m, descriptors[0].shape[1]), np.float64)
    for d, t in zip(descriptors, tables):
        keep = t >= 0
        np.add.at(pooled, t[keep], d[keep])
    return TeamTopics(round_, vocab_hash, floored_distributions(pooled))


def floored_distributions(x: np.ndarray) -> np.ndarray:
    """Rows of non-negative mass → word distributions (float32) in which no word is impossible."""
    x = np.asarray(x, np.float64)
    x = x + _FLOOR * x.sum(axis=1, keepdims=True).clip(min=1e-12) / x.shape[1]
    return (x / x.sum(axis=1, keepdims=True)).astype(np.float32)


TEAM_EM_STEPS = 10   # the flow-back map on the 8 training worlds: 0.836 at 5, 10 and 30 steps, 0.837 at 15 and 20


def reinfer_with_team(docs, team: TeamTopics, iters: int = TEAM_EM_STEPS) -> np.ndarray:
    """θ (M, m) of a robot's cells over the team topics: plain EM from a flat start on each cell's document
    (its words + its neighbours' at the team weight; dense or CSR). Only the argmax is used; it settles within a few
    steps from a flat start, so more steps (or SQUAREM, as the robot's own map θ) buy nothing but time."""
    theta0 = np.full((docs.shape[0], team.num_topics), 1.0 / team.num_topics, np.float32)
    # float32: 1.5× faster than float64, the same argmax on every cell of the paper worlds' robots
    return refine_theta_sparse(team.topic_word.astype(np.float32), sp.csr_matrix(docs), theta0, iters)


POTTS_STEPS = 5   # synchronous sweeps; the training worlds' maps settle in 2–4


def team_cell_labels(docs, team: TeamTopics, cell_ids: np.ndarray, smoothing: float) -> np.ndarray:
    """Each cell's team topic: the re-inference's θ, then the Potts step over the grid of the robot's cells
    (`cell_ids`, in the documents' order)."""
    return smoothed_labels(reinfer_with_team(docs, team), grid_neighbours(cell_ids), smoothing)


def smoothed_labels(theta: np.ndarray, neighbours: np.ndarray, weight: float, iters: int = POTTS_STEPS
                    ) -> np.ndarray:
    """argmax_g log θ_cg + weight · #(neighbours of c labelled g): iterated conditional modes of a Potts prior
    over the cell grid (neighbours: (M, n) rows, -1 none), every cell at once from θ's argmax, so the answer
    does not depend on an order. A cell whose evidence is clear keeps its label; one whose two best team topics
    are close (a terrain's speckle of its second-best topic) takes its neighbours'. weight 0: θ's argmax."""
    lab = theta.argmax(axis=1) if len(theta) else np.zeros(0, np.int64)
    if weight <= 0 or len(lab) == 0 or neighbours.size == 0:
        return lab
    m, score = theta.shape[1], np.log(np.maximum(theta, 1e-30))
    blocks = []   # (rows, row in block, neighbour row) of every neighbour pair: the same in every sweep
    for rows in row_blocks(len(lab), 65536):   # bounds the cells × topics votes on long missions
        r, c = np.nonzero(neighbours[rows] >= 0)
        blocks.append((rows, r, neighbours[rows][r, c]))
    for _ in range(iters):
        new = np.empty_like(lab)
        for rows, r, src in blocks:
            n = rows.stop - rows.start
            votes = np.bincount(r * m + lab[src], minlength=n * m).reshape(n, m)
            new[rows] = (score[rows] + weight * votes).argmax(axis=1)
        if np.array_equal(new, lab):
            break
        lab = new
    return lab
