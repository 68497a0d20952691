"""Fusion: robots' snapshots + a matching method → one map with global labels (FusedMap)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from eval.ami import ami_nmi
from eval.cellvote import vote_shared_cells
from eval.colourwords import compose, estimate_translations, translated_snapshot
from eval.interleave import interleave_table
from eval.metrics import unique_pairs
from eval.matching import RECOMMENDED, FusionConfig, distributions, match_topics, match_with_clear, matching, similarity_matrix
from models.topic_model import TopicModelConfig
from train.snapshot import Snapshot, TopicDescriptor
from train.teamtopics import TeamTopics, colour_blocks, pooled_team_topics, team_cell_labels
from train.fleet.downlink import as_received

log = logging.getLogger("shoal.fusion")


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
        pairs, inv = unique_pairs(self.cell_ids, self.labels)
        w = np.bincount(inv, weights=self.weights + 1e-9)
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


def topic_tables(snaps: Sequence[Snapshot], method: str, cfg: FusionConfig) -> list[np.ndarray]:
    """Per robot, a (K,) table local topic → global label (-1 for topics never used, which are never sent)."""
    tables = [np.full(s.descriptor.num_topics, -1, dtype=np.int64) for s in snaps]
    if not matching(method).uses_descriptors:   # ID: topic indices are the labels
        return [np.arange(s.descriptor.num_topics) for s in snaps]
    used = [s.descriptor.used_topics(s.local_map) for s in snaps]
    labels = match_topics([s.descriptor.topic_word[u] for s, u in zip(snaps, used)], method, cfg)
    start = 0
    for t, u in zip(tables, used):
        t[u] = labels[start:start + len(u)]
        start += len(u)
    if interleave_applies(method, cfg):
        tables = _merge_interleaved_labels(snaps, tables, cfg)
    return tables


def interleave_applies(method: str, cfg: FusionConfig) -> bool:
    """The interleave merge runs after the matchings that carry it (clear-corr) when it is on."""
    return matching(method).variant and cfg.interleave_threshold > 0


def relabelled(tables: list[np.ndarray], mapping: np.ndarray) -> list[np.ndarray]:
    """Each table's global labels through `mapping` (−1, no label, kept)."""
    return [np.where(t >= 0, mapping[np.maximum(t, 0)], -1) for t in tables]


def _merge_interleaved_labels(snaps: Sequence[Snapshot], tables: list[np.ndarray], cfg: FusionConfig
                             ) -> list[np.ndarray]:
    """The tables with global labels that interleave in the fused map merged (eval/interleave.py), compacted."""
    fused = _fused_from_labels(snaps, [t[s.local_map.labels()] for t, s in zip(tables, snaps)], "")
    num = max((int(t.max()) + 1 for t in tables if len(t)), default=0)
    merged = interleave_table(fused, cfg.interleave_threshold, cfg.interleave_min_share, num)
    return compact_tables(relabelled(tables, merged))


def compact_tables(tables: list[np.ndarray]) -> list[np.ndarray]:
    """Global labels renumbered 0..m-1 in order (−1 kept): team topics are one row per label in use."""
    used = np.unique(np.concatenate([t[t >= 0] for t in tables])) if tables else np.zeros(0, np.int64)
    if len(used) == 0:
        return tables
    new = np.full(int(used.max()) + 1, -1, np.int64)
    new[used] = np.arange(len(used))
    return relabelled(tables, new)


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
    labels = [t[s.local_map.labels()] for t, s in zip(tables, snaps)]
    unlabelled = int(sum((lab < 0).sum() for lab in labels))
    if unlabelled:  # a cell whose topic has no weight (inconsistent input) has no global label
        log.warning("fusion: %d cells whose topic carries no weight are left out", unlabelled)
    return _fused_from_labels(snaps, labels, method)


def team_topics(snaps: Sequence[Snapshot], method: str = RECOMMENDED, cfg: FusionConfig = FusionConfig(),
                round_: int = 0) -> TeamTopics:
    """The fusion's global topics as word distributions: what flows back to every robot."""
    return _tables_and_team(snaps, method, cfg, round_)[1]


def matched_tables(snaps: Sequence[Snapshot], method: str = RECOMMENDED, cfg: FusionConfig = FusionConfig()
                   ) -> list[np.ndarray]:
    """Each robot's topic → global label table as the fusion matches them (colour-translated where it is on)."""
    return _tables_and_team(snaps, method, cfg, 0)[0]


def _tables_and_team(snaps: Sequence[Snapshot], method: str, cfg: FusionConfig, round_: int
                     ) -> tuple[list[np.ndarray], TeamTopics]:
    """Each robot's topic → global label table, and the team topics pooled over them (with the colour
    translation on: matched and pooled on translated words, each robot's translation carried with the topics)."""
    check_compatible(snaps)
    if cfg.colour_translation and matching(method).uses_descriptors:
        if len({s.robot for s in snaps}) != len(snaps):   # each robot's translation is sent under its id
            raise ValueError("colour translation: two snapshots carry the same robot id")
        moved, tables, translations = colour_translated(snaps, method, cfg)
        team = pooled_team_topics([s.descriptor.topic_word for s in moved], tables, snaps[0].vocab_hash, round_)
        return tables, replace(team, colour_bins=tuple(int(b) for b in cfg.colour_bins),
                               translations={s.robot: tuple(t) for s, t in zip(snaps, translations)})
    tables = topic_tables(snaps, method, cfg)
    return tables, pooled_team_topics([s.descriptor.topic_word for s in snaps], tables, snaps[0].vocab_hash, round_)


def nearest_topics(old: np.ndarray, new: np.ndarray, cfg: FusionConfig = FusionConfig()) -> np.ndarray:
    """For each row of `old` (word distributions), the index of the most similar row of `new` (correlation of
    descriptors lifted by the mean of `new`, as the matching compares topics)."""
    mean = new.mean(axis=0, keepdims=True) + 1e-6
    lift = (lambda p: p / mean) if cfg.weighting == "lift" else (lambda p: p)  # noqa: E731
    return similarity_matrix(lift(distributions(old.astype(np.float64))), "corr",
                             lift(distributions(new.astype(np.float64)))).argmax(axis=1)


def fuse_with_reported_team_labels(snaps: Sequence[Snapshot], teams: dict[int, TeamTopics], round_: int,
                                   method: str = RECOMMENDED, cfg: FusionConfig = FusionConfig()
                                   ) -> tuple[FusedMap, TeamTopics]:
    """The fleet's flow-back fusion. CLEAR on every robot's own topics gives the global labels and this round's
    team topics; a robot that labelled its cells with the team topics of an earlier round (`teams` holds the
    rounds this node sent) keeps those labels, each translated to the current global label whose team topic is
    nearest. Robots without team labels (or of a round the node no longer knows) are labelled as in fusion."""
    tables, team = _tables_and_team(snaps, method, cfg, round_)
    labels = []
    for s, t in zip(snaps, tables):
        lab = t[s.local_map.labels()] if len(s.local_map.cell_ids) else np.zeros(0, np.int64)
        old = teams.get(s.local_map.team_round) if s.local_map.team_labels is not None else None
        if old is not None:
            tl = s.local_map.team_labels
            ok = (tl >= 0) & (tl < old.num_topics)
            lab = np.where(ok, nearest_topics(old.topic_word, team.topic_word, cfg)[np.where(ok, tl, 0)], lab)
        labels.append(lab)
    return merged_interleaved_map(_fused_from_labels(snaps, labels, method), method, cfg), team


def _fused_from_labels(snaps: Sequence[Snapshot], labels: Sequence[np.ndarray], method: str) -> FusedMap:
    """FusedMap of every robot's cells with the given global labels (cells labelled -1 are left out)."""
    lab = np.concatenate(labels).astype(np.int64) if labels else np.zeros(0, np.int64)
    keep = lab >= 0
    cat = lambda f, dt: np.concatenate([f(s).astype(dt) for s in snaps])[keep]  # noqa: E731
    return FusedMap(
        cell_ids=cat(lambda s: s.local_map.cell_ids, np.int64), coords=cat(lambda s: s.local_map.coords, np.float64),
        labels=lab[keep],
        robot=np.concatenate([np.full(len(s.local_map.cell_ids), i, np.int64) for i, s in enumerate(snaps)])[keep],
        weights=cat(lambda s: s.local_map.word_totals, np.float64), robots=[s.robot for s in snaps], method=method)


def fuse_with_team_topics(snaps: Sequence[Snapshot], docs: Sequence[np.ndarray], method: str = RECOMMENDED,
                          cfg: FusionConfig = FusionConfig(),
                          smoothing: float = TopicModelConfig().team_label_smoothing) -> tuple[FusedMap, TeamTopics]:
    """The flow-back row: fuse, send the team topics back (as the downlink codes them), and let every robot label
    its cells by re-inferring them with the team topics (docs[r]: robot r's cell documents, in its local map's cell
    order), then smoothing those labels over its cell grid (the robots' team_label_smoothing). The robots then
    name every terrain by one global topic id, so the fused map needs no further matching."""
    for s, d in zip(snaps, docs):
        if d.shape[0] != len(s.local_map.cell_ids):
            raise ValueError(f"robot {s.robot}: {d.shape[0]} documents for {len(s.local_map.cell_ids)} cells")
    team = team_topics(snaps, method, cfg)
    received = as_received(team)   # what the downlink delivers: log8-coded topics (and translations)
    fused = merged_interleaved_map(_fused_from_labels(snaps, [
        team_cell_labels(received.documents_for(s.robot, d), received, s.local_map.cell_ids, smoothing)
        for s, d in zip(snaps, docs)], "flowback"), method, cfg)
    if cfg.shared_cell_vote:
        fused = replace(fused, labels=vote_shared_cells(fused.cell_ids, fused.labels, fused.weights))
    return fused, team


def colour_translated(snaps: Sequence[Snapshot], method: str, cfg: FusionConfig
                      ) -> tuple[list[Snapshot], list[np.ndarray], list[list[np.ndarray]]]:
    """Every robot's snapshot with its colour words translated into the team's, the topic tables matched on them,
    and each robot's translations: `colour_rounds` rounds of estimate, translate, match (eval/colourwords.py)."""
    check_compatible(snaps)
    blocks = colour_blocks(snaps[0].descriptor.topic_word.shape[1], cfg.colour_bins)
    tables, moved, translations = topic_tables(snaps, method, cfg), list(snaps), None
    for _ in range(cfg.colour_rounds):
        step = estimate_translations([s.descriptor.topic_word for s in moved], tables, blocks, cfg.colour_prior)
        translations = compose(translations, step)
        moved = [translated_snapshot(s, t, blocks) for s, t in zip(snaps, translations)]
        tables = topic_tables(moved, method, cfg)
    return moved, tables, translations


# flowback-auto's grid. On the twelve training worlds the medoid scored 0.855–0.859 on each of five windows of 5–7
# of its points (docs/decisions/flowback-auto.md): the grid's ends are not a tuned constant.
MEDOID_TAUS = (0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75)


def medoid_index(labelings: Sequence[np.ndarray]) -> int:
    """Which labeling of the same items agrees best with the others: the highest summed AMI (first on a tie)."""
    if len({len(x) for x in labelings}) > 1:
        raise ValueError("medoid: the labelings must label the same items")
    agree = np.zeros(len(labelings))
    for i in range(len(labelings)):
        for j in range(i + 1, len(labelings)):
            a = ami_nmi(labelings[i], labelings[j])[0] if len(labelings[i]) > 1 else 1.0
            agree[i] += a
            agree[j] += a
    return int(agree.argmax())


def fuse_with_team_topics_medoid(snaps: Sequence[Snapshot], docs: Sequence[np.ndarray],
                                 cfg: FusionConfig = FusionConfig(),
                                 smoothing: float = TopicModelConfig().team_label_smoothing,
                                 taus: Sequence[float] = MEDOID_TAUS) -> tuple[FusedMap, TeamTopics, float]:
    """flowback-auto: the flow-back map at each τ of the grid, and of those the medoid (medoid_index). Label-free:
    the maps are only compared with each other, and where single topics join or leave a team topic as τ moves, the
    map most of the grid agrees with is kept. Costs a flow-back per grid point."""
    maps = [fuse_with_team_topics(snaps, docs, f"clear-corr-{t:g}", cfg, smoothing) for t in taus]
    i = medoid_index([fused.labels for fused, _ in maps])
    return maps[i][0], maps[i][1], float(taus[i])


def merged_interleaved_map(fused: FusedMap, method: str, cfg: FusionConfig) -> FusedMap:
    """A flow-back map with the team labels that interleave in it merged, as the matching merges robot topics:
    re-inference can split one terrain over two team topics that the robots' own labels kept apart."""
    if not interleave_applies(method, cfg) or len(fused.labels) == 0:
        return fused
    num = int(fused.labels.max()) + 1
    return replace(fused, labels=interleave_table(fused, cfg.interleave_threshold, cfg.interleave_min_share, num)
                   [fused.labels])


def merge_own_topics(snap: Snapshot, cfg: FusionConfig = FusionConfig(), method: str = RECOMMENDED) -> Snapshot:
    """'single-merged': one robot's duplicate topics merged by the same CLEAR step as `method` (a clear-corr
    method: same weighting and τ rule, distinct=False, one view, interleaved labels merged as in fusion) — the
    fair single-robot comparison."""
    m = matching(method)
    if m.match is not match_with_clear or not m.variant:
        raise ValueError(f"merging a robot's own topics needs a clear-corr method, got {method!r}")
    used = snap.descriptor.used_topics(snap.local_map)
    if len(used) == 0:
        raise ValueError(f"robot {snap.robot}: an empty map has no topics to merge")
    table = topic_tables([snap], method, cfg)[0]
    K = int(table[used].max()) + 1
    theta = np.zeros((len(snap.local_map.cell_ids), K), dtype=np.float32)
    np.add.at(theta.T, table[used], snap.local_map.theta[:, used].T)
    tw = np.zeros((K, snap.descriptor.topic_word.shape[1]), np.float32)
    np.add.at(tw, table[used], snap.descriptor.topic_word[used])
    w = np.bincount(table[used], weights=snap.descriptor.topic_weights[used], minlength=K).astype(np.float32)
    return replace(snap, descriptor=TopicDescriptor(tw, w), local_map=replace(snap.local_map, theta=theta))
