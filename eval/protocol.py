"""The paper's protocol on trained snapshots: random robot subsets × methods → AMI tables."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from eval.fusion import FusedMap
from eval.methods import PROTOCOL_METHODS, REGISTRY, FusionConfig, TeamInputs, get
from eval.metrics import CellGroundTruth, score_map
from train.snapshot import Snapshot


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


def fused_map(team: TeamInputs, chosen: Sequence[str], method: str, cfg: FusionConfig) -> FusedMap:
    """One method's map of the chosen robots (its registry entry's strategy)."""
    return get(method).map(team, chosen, cfg)


def score_method(team: TeamInputs, chosen: Sequence[str], method: str, gt: CellGroundTruth, cfg: FusionConfig) -> float:
    fused = fused_map(team, chosen, method, cfg)
    return score_map(fused.cell_ids, fused.labels, gt).ami


def first_draw(streams: Sequence[str], n: int, trial: int, seed: int) -> int:
    """The first trial that draws the same n robots as `trial` does. A fused map is a function of the chosen robots
    alone, so that trial's scores are this one's: at n = N every trial draws the whole team."""
    mine = robot_subset(streams, n, trial, seed)
    return next(t for t in range(trial + 1) if robot_subset(streams, n, t, seed) == mine)


def _robot_counts(streams: Sequence[str], cfg: ProtocolConfig) -> range:
    """The team sizes a trial fuses: 1..N (N: every stream, or max_robots)."""
    return range(1, min(cfg.max_robots or len(streams), len(streams)) + 1)


def run_trial(team: TeamInputs, gt: CellGroundTruth, trial: int, cfg: ProtocolConfig) -> dict:
    """{method: {n: ami}} for one trial over robot counts 1..N, leaving out each n whose robots an earlier trial
    drew (complete_trials fills those in)."""
    streams = sorted(team.final)
    out: dict[str, dict[str, float]] = {m: {} for m in cfg.methods}
    for n in _robot_counts(streams, cfg):
        if first_draw(streams, n, trial, cfg.seed) != trial:
            continue
        chosen = robot_subset(streams, n, trial, cfg.seed)
        for m in cfg.methods:
            out[m][str(n)] = score_method(team, chosen, m, gt, cfg.fusion)
    return out


def complete_trials(partial: Sequence[dict], streams: Sequence[str], cfg: ProtocolConfig) -> list[dict]:
    """Every trial's {method: {n: ami}}, the robot counts run_trial left out copied from the trial that drew them."""
    streams = sorted(streams)
    return [{m: {str(n): partial[first_draw(streams, n, t, cfg.seed)][m][str(n)] for n in _robot_counts(streams, cfg)}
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


def single_scores(team: TeamInputs, gt: CellGroundTruth, cfg: FusionConfig = FusionConfig()) -> dict:
    """Every single-robot row of the registry the team can score (the LDA rows need the LDA peer): name → AMI."""
    return {m.name: score_method(team, [], m.name, gt, cfg) for m in REGISTRY if m.single and m.available(team)}


def frames_seen(snap: Snapshot) -> int:
    """Frames a robot had processed at this snapshot (frame_index restarts when one robot chains streams)."""
    return int(snap.extra.get("frames_seen", snap.frame_index + 1))


def timeline(series: dict[str, list[Snapshot]], gt: CellGroundTruth, methods: Sequence[str],
             cfg: FusionConfig, progress: Callable[[str], None] = lambda s: None) -> dict:
    """fig 6: fused AMI of all robots' k-th periodic snapshots, per method, against frames per robot."""
    n_steps = min(len(v) for v in series.values())
    out = {"frames": [], **{m: [] for m in methods}}
    for k in range(n_steps):
        team = TeamInputs({s: series[s][k] for s in sorted(series)})
        out["frames"].append(int(np.mean([frames_seen(s) for s in team.final.values()])))
        for m in methods:
            out[m].append(score_method(team, sorted(series), m, gt, cfg))
        progress(f"timeline {k + 1}/{n_steps}")
    return out
