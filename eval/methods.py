"""One registry of the methods a map can come from; each entry is a whole strategy.

A method fuses (`fuse(team, chosen, cfg) -> FusedMap`), names its Table I row, says what its fusion needs, what it
costs on the uplink and the downlink, and carries its post-steps (the matching's interleave merge, the team
labels' smoothing). The protocol, the experiment's summary, the report and the tuning tools iterate `REGISTRY`;
adding a method is one entry. CLEAR on any similarity at any τ (`clear-<metric>-<τ|auto>`) needs not even that:
`get` builds it from the name.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from eval.bandwidth import exchange_bytes
from eval.fusion import (MEDOID_TAUS, FusedMap, fuse_snapshots, fuse_with_team_topics, fuse_with_team_topics_medoid,
                         merge_own_topics, team_topics)
from eval.matching import RECOMMENDED, FusionConfig, matching
from models.cells import grid_neighbours
from models.topic_model import TopicModelConfig
from train.fleet.downlink import as_received, encode_team
from train.snapshot import Snapshot
from train.teamtopics import smoothed_labels, team_cell_labels

__all__ = ["FLOWBACK", "LDA", "MEDOID", "PROTOCOL_METHODS", "RECOMMENDED", "REGISTRY", "FusionConfig", "Method",
           "TeamInputs", "flowback_over", "get", "register", "snapshot_map"]


@dataclass
class TeamInputs:
    """What a method fuses, per stream: final snapshots; for the rows that need them the robots' cell documents,
    the LDA peer's snapshots and the single robot's (None when not loaded)."""
    final: dict[str, Snapshot]
    docs: dict[str, "sp.csr_matrix"] | None = None   # each robot's cell documents for the team re-inference (CSR)
    lda: dict[str, Snapshot] | None = None
    lda_single: Snapshot | None = None
    smoothing: float = TopicModelConfig().team_label_smoothing   # the robots' Potts weight on their team labels
    single: Snapshot | None = None                   # one robot over every stream (the single-robot rows)

    def snapshots(self, peer: str) -> dict[str, Snapshot]:
        """The robots a method fuses: the neural robots ("final") or the LDA peer ("lda")."""
        got = self.final if peer == "final" else self.lda
        if got is None:
            raise ValueError(f"this method fuses the {peer} snapshots, which were not loaded (TeamInputs.{peer})")
        return got


# --- strategies: (team, chosen streams, cfg, method) → FusedMap ---------------------------------------------------
def snapshot_map(s: Snapshot, labels: np.ndarray | None = None, method: str = "single") -> FusedMap:
    """One robot's map as a FusedMap, labelled by its own topics (or `labels`)."""
    m = s.local_map
    return FusedMap(m.cell_ids, m.coords, m.labels() if labels is None else labels,
                    np.zeros(len(m.cell_ids), np.int64), m.word_totals, [s.robot], method)


def _documents(team: TeamInputs, chosen: Sequence[str]) -> list:
    if team.docs is None:
        raise ValueError("the flow-back needs the robots' cell documents (TeamInputs.docs)")
    return [team.docs[s] for s in chosen]


def _fuse_matched(team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig, m: "Method") -> FusedMap:
    """The paper's fusion: every robot's cells labelled by its topic's global label."""
    snaps = team.snapshots(m.peer)
    return fuse_snapshots([snaps[s] for s in chosen], m.matching, cfg)


def fuse_flowback(team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig, m: "Method") -> FusedMap:
    """Team topics flow back; every robot re-infers its cells with them and smooths its labels."""
    snaps = [team.final[s] for s in chosen]
    return fuse_with_team_topics(snaps, _documents(team, chosen), m.matching, cfg, team.smoothing)[0]


def _fuse_flowback_medoid(team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig, m: "Method") -> FusedMap:
    """The flow-back at each τ of its grid, and the medoid of those maps (label-free)."""
    snaps = [team.final[s] for s in chosen]
    return fuse_with_team_topics_medoid(snaps, _documents(team, chosen), cfg, team.smoothing, m.taus)[0]


def _single(team: TeamInputs, peer: str) -> Snapshot:
    s = team.single if peer == "final" else team.lda_single
    if s is None:
        raise ValueError(f"the single-robot row needs the {peer} single robot (TeamInputs.single / lda_single)")
    return s


def _single_own(team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig, m: "Method") -> FusedMap:
    return snapshot_map(_single(team, m.peer), method=m.name)


def _single_merged(team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig, m: "Method") -> FusedMap:
    """One robot's duplicate topics merged by the recommended matching (the fair single-robot comparison), its
    labels smoothed as the flow-back's when the method smooths."""
    merged = merge_own_topics(_single(team, m.peer), cfg, m.matching)
    if not m.smooth:
        return snapshot_map(merged, method=m.name)
    ids = merged.local_map.cell_ids
    return snapshot_map(merged, smoothed_labels(merged.local_map.theta, grid_neighbours(ids), team.smoothing), m.name)


# --- costs and diagnostics ------------------------------------------------------------------------------------------
def _uplink_bytes(team: TeamInputs, m: "Method") -> int:
    """Mean bytes of one robot's uncompressed snapshot message that the method's fusion needs."""
    return exchange_bytes(list(team.snapshots(m.peer).values()), matching(m.matching).uses_descriptors)


def downlink_team(team: TeamInputs, cfg: FusionConfig, mission: str, m: "Method") -> int:
    """Bytes per robot of the team topics of a fusion of every robot, one message per τ of the method's grid."""
    snaps = list(team.final.values())
    return sum(len(encode_team(team_topics(snaps, name, cfg), mission)) for name in m.downlink_matchings)


def _leak_own(team: TeamInputs, cfg: FusionConfig, m: "Method") -> tuple[list[Snapshot], list | None]:
    return list(team.snapshots(m.peer).values()), None


def _leak_flowback(team: TeamInputs, cfg: FusionConfig, m: "Method") -> tuple[list[Snapshot], list | None]:
    """Each robot's map once the team topics of a fusion of every robot flow back (its cells re-inferred)."""
    received = as_received(team_topics(list(team.final.values()), m.matching, cfg))
    return list(team.final.values()), [team_cell_labels(received.documents_for(s.robot, team.docs[r]), received,
                                                        s.local_map.cell_ids, team.smoothing)
                                       for r, s in team.final.items()]


# --- the registry ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Method:
    """name; row, measure: Table I's row and its similarity / distance column; fuse: the strategy; matching: the
    matching its fusion runs (eval/matching.py); peer: whose snapshots it fuses ("final" neural robots, "lda" the
    LDA peer); needs: what TeamInputs must hold ("docs", "lda"); single: scored once on the single robot, not in the
    trials; smooth: labels smoothed over the cell grid (the robots' Potts weight); taus: a τ grid the strategy
    runs over; downlink: bytes per robot sent back, None = nothing; leak: the robots' maps for the viewing-leak
    diagnostic (results.json `viewing_leak_<name>`), None = not reported; opt_in: not among the protocol's default
    methods (its cost); --add-methods asks for it."""
    name: str
    row: str
    measure: str = "—"
    fuse: Callable[[TeamInputs, Sequence[str], FusionConfig, "Method"], FusedMap] = _fuse_matched
    matching: str | None = None
    peer: str = "final"
    needs: frozenset[str] = frozenset()
    single: bool = False
    smooth: bool = False
    taus: tuple[float, ...] = ()
    downlink: Callable[[TeamInputs, FusionConfig, str, "Method"], int] | None = None
    leak: Callable[[TeamInputs, FusionConfig, "Method"], tuple] | None = None
    opt_in: bool = False
    uplink: Callable[[TeamInputs, "Method"], int] = field(default=_uplink_bytes)

    def __post_init__(self):
        if self.matching is None:
            object.__setattr__(self, "matching", self.name)
        matching(self.matching)   # an unknown matching fails here, at registration

    @property
    def in_trials(self) -> bool:
        return not self.single

    @property
    def downlink_matchings(self) -> tuple[str, ...]:
        return tuple(f"clear-corr-{t:g}" for t in self.taus) or (self.matching,)

    def map(self, team: TeamInputs, chosen: Sequence[str], cfg: FusionConfig) -> FusedMap:
        return self.fuse(team, chosen, cfg, self)

    def available(self, team: TeamInputs) -> bool:
        """Whether the team holds what this method needs (the LDA rows need the LDA peer, etc.)."""
        return ("docs" not in self.needs or team.docs is not None) and ("lda" not in self.needs or (
            team.lda is not None and (not self.single or team.lda_single is not None)))


FLOWBACK = "flowback"
MEDOID = "flowback-auto"
LDA = "lda"
_LIFTED = "correlation of lifted descriptors"
DOCS, PEER = frozenset({"docs"}), frozenset({"lda"})
REGISTRY: list[Method] = [  # Table I's order: the paper's rows, then shoal's
    Method("id", "ID-based matching"),
    Method("hungarian-l1", "Hungarian matching", "L1 distance"),
    Method("hungarian-l2", "Hungarian matching", "L2 distance"),
    Method("hungarian-cos", "Hungarian matching", "cosine distance"),
    Method("spectral", "Spectral (Pachauri 2013)", "cosine similarity"),
    Method("clear-to-0.75", "CLEAR, τ = 0.75", "topic overlap"),
    Method("clear-cos-0.75", "CLEAR, τ = 0.75 (paper)", "cosine similarity"),
    Method("clear-corr-auto", "CLEAR, shoal's variant, label-free stable τ per mission ({variant})", _LIFTED),
    Method(RECOMMENDED, "CLEAR, shoal's matching: τ = 0.65 ({variant})", _LIFTED),
    Method(FLOWBACK, "shoal's matching + team topics flow back, robots re-infer their cells", _LIFTED,
           fuse_flowback, RECOMMENDED, needs=DOCS, smooth=True, downlink=downlink_team, leak=_leak_flowback),
    Method(MEDOID, "the same flow-back, τ per mission: the medoid of its maps over τ 0.45–0.75", _LIFTED,
           _fuse_flowback_medoid, RECOMMENDED, needs=DOCS, smooth=True, taus=MEDOID_TAUS, downlink=downlink_team,
           opt_in=True),
    Method(LDA, "scikit-learn LDA per robot, fused by shoal's matching", _LIFTED, _fuse_matched, RECOMMENDED,
           peer="lda", needs=PEER, leak=_leak_own),
    Method("single", "Single robot", fuse=_single_own, matching="id", single=True),
    Method("single-merged", "Single robot, own topics merged", _LIFTED, _single_merged, RECOMMENDED, single=True),
    Method("single-merged-smoothed", "Single robot, own topics merged, labels smoothed as the flow-back's", _LIFTED,
           _single_merged, RECOMMENDED, single=True, smooth=True),
    Method("lda-single", "scikit-learn LDA, single robot", fuse=_single_own, matching="id", peer="lda", needs=PEER,
           single=True),
]
PROTOCOL_METHODS = tuple(m.name for m in REGISTRY if m.in_trials and not m.opt_in)
_BY_NAME = {m.name: m for m in REGISTRY}


def register(m: Method) -> Method:
    """Adds a method (an extension's): the protocol, the summary and the table then know it by name. It is not
    among the protocol's default methods; --methods or --add-methods asks for it."""
    if m.name in _BY_NAME:
        raise ValueError(f"method {m.name!r} is registered already")
    REGISTRY.append(m)
    _BY_NAME[m.name] = m
    return m


def get(name: str) -> Method:
    """The registered method, or a paper-style fusion over any matching name (clear-<metric>-<τ|auto>, …)."""
    if name in _BY_NAME:
        return _BY_NAME[name]
    try:
        m = matching(name)
    except ValueError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(_BY_NAME)} (or any matching: "
                         f"clear-<metric>-<tau|auto>)") from None
    return Method(name, f"CLEAR, τ = {name.split('-')[2]}" if m.tau is not None else name, m.metric or "—")


def flowback_over(name: str) -> Method:
    """The flow-back over another matching (the tuning sweeps' τ grid); a flow-back method stays itself."""
    m = get(name)
    return m if m.fuse is not _fuse_matched else replace(_BY_NAME[FLOWBACK], name=f"{FLOWBACK}@{name}", matching=name)
