"""The paper's protocol on trained snapshots: random robot subsets × methods → AMI tables."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from eval.fusion import FusedMap, fuse_snapshots, fuse_with_team_topics, fuse_with_team_topics_medoid, merge_own_topics
from eval.methods import MEDOID, PROTOCOL_METHODS, RECOMMENDED, FusionConfig, get
from eval.metrics import CellGroundTruth, score_map
from models.cells import grid_neighbours
from models.topic_model import TopicModelConfig
from train.snapshot import Snapshot
from train.teamtopics import smoothed_labels


@dataclass
class TeamInputs:
    """What a trial fuses, per stream: final snapshots, and for the flow-back and LDA rows the robots' cell
    documents and the LDA peer's snapshots, its single robot's too (None when those rows are not run)."""
    final: dict[str, Snapshot]
    docs: dict[str, "sp.csr_matrix"] | None = None   # each robot's cell documents for the team re-inference (CSR)
    lda: dict[str, Snapshot] | None = None
    lda_single: Snapshot | None = None
    smoothing: float = TopicModelConfig().team_label_smoothing   # the robots' Potts weight on their team labels


@dataclass(frozen=True)
class ProtocolConfig:
    trials: int = 10
    methods: tuple[str, ...] = PROTOCOL_METHODS
    max_robots: int | None = None  # None = every stream of the dataset
    seed: int = 0
    fusion: FusionConfig = field(default_factory=FusionConfig)


def robot_subset(streams: Sequence[str], n: int, trial: int, seed: int) -> list[str]:
    """The n robots fused in a trial: a random draw, reproducible from (seed, trial, n)."""
    rng = np.random.default_rng([seed, trial, n])
    return [streams[i] for i in sorted(rng.choice(len(streams), size=n, replace=False))]


def score_snapshot(snap: Snapshot, gt: CellGroundTruth) -> float:
    return score_map(snap.local_map.cell_ids, snap.local_map.labels(), gt).ami


def score_fusion(snaps: Sequence[Snapshot], method: str, gt: CellGroundTruth, cfg: FusionConfig) -> float:
    fused = fuse_snapshots(snaps, method, cfg)
    return score_map(fused.cell_ids, fused.labels, gt).ami


def fused_map(team: TeamInputs, chosen: Sequence[str], method: str, cfg: FusionConfig) -> FusedMap:
    """One method's fused map of the chosen robots."""
    kind = get(method).kind
    if kind == "flowback":
        if team.docs is None:
            raise ValueError("the flowback row needs the robots' cell documents (TeamInputs.docs)")
        snaps, docs = [team.final[s] for s in chosen], [team.docs[s] for s in chosen]
        if method == MEDOID:   # τ per mission, as tune_fusion scores it
            return fuse_with_team_topics_medoid(snaps, docs, cfg, team.smoothing)[0]
        return fuse_with_team_topics(snaps, docs, RECOMMENDED, cfg, team.smoothing)[0]
    if kind == "lda":
        if team.lda is None:
            raise ValueError("the lda row needs the LDA peer's snapshots (TeamInputs.lda)")
        return fuse_snapshots([team.lda[s] for s in chosen], RECOMMENDED, cfg)
    return fuse_snapshots([team.final[s] for s in chosen], method, cfg)


def score_method(team: TeamInputs, chosen: Sequence[str], method: str, gt: CellGroundTruth, cfg: FusionConfig) -> float:
    fused = fused_map(team, chosen, method, cfg)
    return score_map(fused.cell_ids, fused.labels, gt).ami


def first_draw(streams: Sequence[str], n: int, trial: int, seed: int) -> int:
    """The first trial that draws the same n robots as `trial` does. A fused map is a function of the chosen robots
    alone, so that trial's scores are this one's: at n = N every trial draws the whole team."""
    mine = robot_subset(streams, n, trial, seed)
    return next(t for t in range(trial + 1) if robot_subset(streams, n, t, seed) == mine)


def robot_counts(streams: Sequence[str], cfg: ProtocolConfig) -> range:
    """The team sizes a trial fuses: 1..N (N: every stream, or max_robots)."""
    return range(1, min(cfg.max_robots or len(streams), len(streams)) + 1)


def run_trial(team: TeamInputs, gt: CellGroundTruth, trial: int, cfg: ProtocolConfig) -> dict:
    """{method: {n: ami}} for one trial over robot counts 1..N, leaving out each n whose robots an earlier trial
    drew (complete_trials fills those in)."""
    streams = sorted(team.final)
    out: dict[str, dict[str, float]] = {m: {} for m in cfg.methods}
    for n in robot_counts(streams, cfg):
        if first_draw(streams, n, trial, cfg.seed) != trial:
            continue
        chosen = robot_subset(streams, n, trial, cfg.seed)
        for m in cfg.methods:
            out[m][str(n)] = score_method(team, chosen, m, gt, cfg.fusion)
    return out


def complete_trials(partial: Sequence[dict], streams: Sequence[str], cfg: ProtocolConfig) -> list[dict]:
    """Every trial's {method: {n: ami}}, the robot counts run_trial left out copied from the trial that drew them."""
    streams = sorted(streams)
    return [{m: {str(n): partial[first_draw(streams, n, t, cfg.seed)][m][str(n)] for n in robot_counts(streams, cfg)}
             for m in cfg.methods} for t in range(len(partial))]


def summarise_trials(trials: Sequence[dict]) -> dict:
    """Per method and robot count: mean, std and the per-trial values (the results.json layout)."""
    summary: dict = {}
    for m in trials[0]:
        summary[m] = {}
        for n in trials[0][m]:
            vals = [t[m][n] for t in trials]
            summary[m][n] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "trials": vals}
    return summary


def single_scores(single: Snapshot, gt: CellGroundTruth, cfg: FusionConfig = FusionConfig(),
                  smoothing: float = TopicModelConfig().team_label_smoothing) -> dict:
    """The single robot's map, with its own topics merged, and that smoothed by the flow-back's Potts step (the
    fair reference for a team row that smooths)."""
    merged = merge_own_topics(single, cfg)
    ids = merged.local_map.cell_ids
    smoothed = smoothed_labels(merged.local_map.theta, grid_neighbours(ids), smoothing)
    return {"single": score_snapshot(single, gt), "single-merged": score_snapshot(merged, gt),
            "single-merged-smoothed": score_map(ids, smoothed, gt).ami}


def frames_seen(snap: Snapshot) -> int:
    """Frames a robot had processed at this snapshot (frame_index restarts when one robot chains streams)."""
    return int(snap.extra.get("frames_seen", snap.frame_index + 1))


def timeline(series: dict[str, list[Snapshot]], gt: CellGroundTruth, methods: Sequence[str],
             cfg: FusionConfig, progress: Callable[[str], None] = lambda s: None) -> dict:
    """fig 6: fused AMI of all robots' k-th periodic snapshots, per method, against frames per robot."""
    n_steps = min(len(v) for v in series.values())
    out = {"frames": [], **{m: [] for m in methods}}
    for k in range(n_steps):
        snaps = [series[s][k] for s in sorted(series)]
        out["frames"].append(int(np.mean([frames_seen(s) for s in snaps])))
        for m in methods:
            out[m].append(score_fusion(snaps, m, gt, cfg))
        progress(f"timeline {k + 1}/{n_steps}")
    return out
