"""The paper's evaluation protocol on datasets in the shoal-rgbd/1 format.

Trains each robot once (runs and words cached, so a rerun resumes), runs the single-robot baseline, then fuses random
robot subsets with every method per trial, and writes results.json, table1.md and figures 4–6.
"""
from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write
from data.config_dicts import config_json
from data.dataset import read_info
from eval.codehash import TRIAL_CODE, code_version
from eval.figures import plot_ami_vs_frames, plot_ami_vs_robots, plot_maps
from eval.fusion import FusedMap, merge_own_topics
from eval.groundtruth import ground_truth_task, robot_tracks, run_ground_truth
from eval.lda_peer import lda_path, lda_snapshot, lda_task, lda_version
from eval.methods import FLOWBACK, RECOMMENDED, REGISTRY, TeamInputs, get, snapshot_map
from eval.metrics import CellGroundTruth, error_ratio, leak_summary, score_map, speckle, track_axes
from eval.protocol import (
    ProtocolConfig,
    complete_trials,
    frames_seen,
    fused_map,
    run_trial,
    single_scores,
    summarise_trials,
    timeline,
)
from eval.runcache import SINGLE, RunConfig, at_a_time, load_runs, robot_tasks, team_documents
from eval.report import BEST_SINGLE, provenance, write_results
from eval.tasks import Task, log, run_tasks, worker_count
from models.device import resolve_devices


DEVICES = ("runs.robot.device", "protocol.fusion.device")   # the experiment's device settings (--device sets both)


@dataclass(frozen=True)
class ExperimentConfig:
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    runs: RunConfig = field(default_factory=RunConfig)
    timeline_methods: tuple[str, ...] = (RECOMMENDED, "clear-cos-0.75", "hungarian-l2", "id")


def check_colour_bins(cfg: ExperimentConfig) -> None:
    """The flow-back's colour translation must know the vocabulary's colour words (hue + grey, intensity)."""
    f, bins = cfg.protocol.fusion, cfg.runs.vocab.codebook.colour_bins
    if f.colour_translation and tuple(f.colour_bins) != bins:
        raise ValueError(f"protocol.fusion.colour_bins {tuple(f.colour_bins)} are not the vocabulary's colour words "
                         f"{bins}: --set protocol.fusion.colour_bins=[{bins[0]},{bins[1]}]")


def _experiment_tasks(datasets: list[Path], out: Path, cfg: ExperimentConfig, entries: dict
                     ) -> tuple[list[Task], list[str]]:
    """(every dataset's tasks in one list, the datasets' names). Each dataset's tasks are followed by its summary
    task (results.json entry and figures, into `entries` by name), so one cluster keeps both cores busy across
    datasets: the next one's robots start while this one's last trials, fit and summary run."""
    tasks: list[Task] = []
    names: list[str] = []
    for d in datasets:
        root, partial, own = _dataset_tasks(d, out, cfg)
        base = len(tasks)
        tasks += [replace(t, after=tuple(i + base for i in t.after)) for t in own]
        name = read_info(d).name or Path(d).name
        names.append(name)
        tasks.append(Task(f"{name}: summary and figures", _summarise_dataset, (d, root, partial, out, cfg),
                          after=tuple(range(base, len(tasks))),
                          done=lambda result: entries.__setitem__(*result)))
    return tasks, names


def _summarise_dataset(dataset: Path, root: Path, partial: Path, out: Path, cfg: ExperimentConfig) -> tuple[str, dict]:
    """(name, results.json entry) of a dataset whose runs, fits and trials are done; writes its figures."""
    runs = load_runs(dataset, root)
    gt = run_ground_truth(root)
    team = team_inputs(runs, cfg)
    done = load_partial(partial)
    trials = complete_trials([done[str(t)] for t in range(cfg.protocol.trials)], runs.final, cfg.protocol)
    methods = [get(m) for m in cfg.protocol.methods]
    entry = {
        "ami": summarise_trials(trials),
        **{m: {"mean": v, "std": 0.0} for m, v in single_scores(team, gt, cfg.protocol.fusion).items()},
        "bytes_per_exchange": {m.name: m.uplink(team, m) for m in methods},
        "robots": sorted(runs.final),
        "cells_per_robot": float(np.mean([len(s.local_map.cell_ids) for s in runs.final.values()])),
        "viewing_leak": leak_summary(runs.final.values(), gt),
        # after each robot's own duplicate topics merge (as single-merged does): a terrain split by viewing folds back
        "viewing_leak_merged": leak_summary([merge_own_topics(s, cfg.protocol.fusion)
                                             for s in runs.final.values() if len(s.local_map.cell_ids)], gt),
    }
    for m in methods:   # what a method reports beyond its AMI: its robots' maps' leak, its downlink
        if m.leak is not None:
            snaps, labels = m.leak(team, cfg.protocol.fusion, m)
            entry[f"viewing_leak_{m.name}"] = leak_summary(snaps, gt, labels)
        if m.downlink is not None:
            entry.setdefault("downlink_bytes_per_robot", {})[m.name] = m.downlink(team, cfg.protocol.fusion,
                                                                                  runs.name, m)
    maps = _whole_team_maps(team, cfg)
    entry["speckle"] = _map_speckle(maps, gt, robot_tracks(dataset, sorted(runs.final), cfg.runs.max_frames),
                                   runs.cell_size)
    entry["error_ratio"] = _team_error_ratio(entry, FLOWBACK)
    figures(runs.name, runs, team, gt, entry, maps, out, cfg)
    return runs.name, entry


def _whole_team_maps(team: TeamInputs, cfg: ExperimentConfig) -> dict[str, FusedMap]:
    """Every protocol method's map of the whole team, then every single-robot row's map: what fig. 5 draws and
    the speckle scores."""
    maps = {m: fused_map(team, sorted(team.final), m, cfg.protocol.fusion) for m in cfg.protocol.methods}
    return maps | {m.name: m.map(team, [], cfg.protocol.fusion) for m in REGISTRY if m.single and m.available(team)}


def _map_speckle(maps: dict[str, FusedMap], gt: CellGroundTruth, tracks: list[np.ndarray], cell_size: float) -> dict:
    """{method: speckle} of each map with one label per world cell, split along / across the robots' tracks (the
    single robot ran every stream in turn: the same tracks)."""
    out = {}
    for name, fused in maps.items():
        d = fused.deduplicated()
        out[name] = speckle(d.cell_ids, d.labels, gt.lookup(d.cell_ids), track_axes(d.cell_ids, cell_size, tracks))
    return out


def _team_error_ratio(entry: dict, team: str) -> dict | None:
    """{"team", "single", "ratio"}: the team's error (1 − AMI, the largest robot count) ÷ its best single robot's
    (the better of single-merged and single-merged-smoothed); None where the team's row or both single rows were
    not run."""
    per_n = entry["ami"].get(team)
    singles = {m: entry[m]["mean"] for m in BEST_SINGLE if m in entry}
    if not per_n or not singles:
        return None
    return {"team": team, "single": max(singles, key=singles.get),
            "ratio": error_ratio(per_n[str(max(map(int, per_n)))]["mean"], list(singles.values()))}


def partial_path(name: str, root: Path, out: Path, cfg: ExperimentConfig) -> Path:
    """Finished trials, so an interrupted experiment resumes; keyed by the runs, the protocol, the LDA peer's
    settings and code (its fits are the `lda` row's input: an edit refits them, and the trials must follow) and the
    matching and scoring code, so a change to any of them starts the trials afresh."""
    key = hashlib.sha256(repr((root.name, cfg.protocol, lda_version(cfg.runs), code_version(TRIAL_CODE))
                              ).encode()).hexdigest()[:10]
    return out / f".partial-{name}-{key}.json"


def _dataset_tasks(dataset: Path, out: Path, cfg: ExperimentConfig) -> tuple[Path, Path, list[Task]]:
    """The work a dataset still needs, as tasks that keep every core busy: the robot runs; ground truth; the
    single robot's LDA fit as soon as its run is done; each robot's LDA fit as soon as that robot is done (beside
    the single robot's run and fit); then the trials not yet finished, beside that fit. Returns (run folder,
    partial-trials file, tasks): the file is named once, here, so code edited while the experiment runs cannot
    orphan its trials."""
    root, tasks = robot_tasks(dataset, cfg.runs)
    info = read_info(dataset)
    name = info.name or Path(dataset).name
    run_task = {t.args[2]: i for i, t in enumerate(tasks)}    # stream (or 'single') → its robot-run task
    tasks.append(Task(f"{name}: ground truth", ground_truth_task, (dataset, root, cfg.runs)))
    ready = tuple(i for n, i in run_task.items() if n != SINGLE) + (len(tasks) - 1,)   # what the trials wait
                                                                                       # for (not the single robot)
    if "lda" in needs(cfg):
        # the single robot's fit first: the longest task, it starts as soon as its run is done, ahead of the
        # team's short fits, which fill in around it (listed last, it ran alone at the end: ~20 s of a paper run)
        for n in [SINGLE] + list(info.streams):
            if not lda_path(root / n, cfg.runs).is_file():
                after = (run_task[n],) if n in run_task else ()
                tasks.append(Task(f"{name}: LDA peer {n}", lda_task, (root / n, cfg.runs), after=after))
                ready += () if n == SINGLE else (len(tasks) - 1,)
    out.mkdir(parents=True, exist_ok=True)
    partial = partial_path(name, root, out, cfg)
    done = load_partial(partial)
    inputs = functools.cache(lambda: (team_inputs(load_runs(dataset, root, with_single=False), cfg),
                                      run_ground_truth(root)))

    def save(t: int):
        def keep(result: dict) -> None:   # each finished trial, so a killed experiment resumes there
            done[str(t)] = result
            atomic_write(partial, lambda p: p.write_text(json.dumps(done)))
        return keep
    for t in range(cfg.protocol.trials):
        if str(t) not in done:
            tasks.append(Task(f"{name}: trial {t}", run_trial, lambda t=t: (*inputs(), t, cfg.protocol),
                              after=ready, done=save(t)))
    return root, partial, tasks


def needs(cfg: ExperimentConfig) -> frozenset[str]:
    """What the protocol's methods need beyond the final snapshots ("docs", "lda")."""
    return frozenset().union(*(get(m).needs for m in cfg.protocol.methods))


def team_inputs(runs, cfg: ExperimentConfig) -> TeamInputs:
    """The final snapshots, plus what the protocol's methods need (read from the runs' folders: the tasks wrote
    them)."""
    want = needs(cfg)
    docs = {s: team_documents(runs.run_dir(s), snap, cfg.runs) for s, snap in runs.final.items()} \
        if "docs" in want else None
    lda, single = None, None
    if "lda" in want:
        lda = {s: lda_snapshot(runs.run_dir(s), cfg.runs) for s in runs.final}
        single = lda_snapshot(runs.run_dir(SINGLE), cfg.runs) if runs.single is not None else None
    return TeamInputs(runs.final, docs, lda, single, cfg.runs.robot.model.team_label_smoothing, runs.single)


def load_partial(path: Path) -> dict:
    """Trials finished by an earlier run; an unreadable file is set aside (logged), not trusted."""
    if not path.exists():
        return {}
    try:
        done = json.loads(path.read_text())
        if not isinstance(done, dict):
            raise ValueError("not a JSON object")
        return done
    except ValueError as e:
        log(f"{path}: unreadable partial results ({e}); running those trials again")
        path.replace(path.with_suffix(".corrupt"))
        return {}


def figures(name: str, runs, team: TeamInputs, gt: CellGroundTruth, entry: dict, maps: dict[str, FusedMap], out: Path,
            cfg: ExperimentConfig) -> None:
    plot_ami_vs_robots(entry["ami"], {k: entry[k] for k in ("single", "single-merged")},
                       f"{name}: AMI vs robots fused", out / f"fig4_{name}.png")
    snaps = [runs.final[s] for s in sorted(runs.final)]
    fused = {m: maps[m] for m in cfg.protocol.methods} | {"single": snapshot_map(runs.single)}
    plot_maps(gt, fused, runs.cell_size, f"{name}: ground truth and fused maps ({len(snaps)} robots)", out / f"fig5_{name}.png")
    if runs.series and min(len(v) for v in runs.series.values()) > 0:
        tl = timeline(runs.series, gt, cfg.timeline_methods, cfg.protocol.fusion, progress=log)
        single_tl = {"frames": [frames_seen(s) / len(runs.series) for s in runs.single_series],
                     "ami": [score_map(s.local_map.cell_ids, s.local_map.labels(), gt).ami for s in runs.single_series]}
        entry["timeline"] = tl
        plot_ami_vs_frames(tl, single_tl, f"{name}: fused AMI vs images per robot", out / f"fig6_{name}.png")


def run_experiment(datasets: list[Path], out: Path, cfg: ExperimentConfig, command: str = "") -> dict:
    """The whole protocol on these datasets: OUT/config.json, then every task, then results.json, table1.md and the
    figures. Returns the results; `command` (what made them) is kept with them, beside the commit and the date."""
    resolve_devices(cfg, DEVICES)   # a GPU this machine lacks: an error now, not after the robots' runs
    check_colour_bins(cfg)          # so does a fusion setting that does not fit the vocabulary
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "config.json", lambda p: p.write_text(config_json(cfg)))
    t0 = time.time()
    entries: dict = {}
    tasks, names = _experiment_tasks(datasets, out, cfg, entries)
    log(f"{len(tasks)} tasks for {len(datasets)} dataset(s), {at_a_time(cfg.runs)}")
    run_tasks(tasks, worker_count(cfg.runs.workers), log, cfg.runs.scheduler)
    results = {"recommended": FLOWBACK, "datasets": {n: entries[n] for n in names},
               "seconds": round(time.time() - t0, 1), "provenance": provenance(command)}
    write_results(results, out)
    log(f"wrote {out}/results.json, table1.md and figures in {results['seconds']:.0f}s")
    return results
