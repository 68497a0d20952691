"""The scikit-learn LDA peer: batch LDA on a finished robot's very cells and documents, cached beside its run."""
from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

from eval.codehash import code_version
from eval.runcache import RunConfig, robot_documents
from models.lda import fit_lda
from train.snapshot import LocalMap, Snapshot, TopicDescriptor


def lda_version(cfg: RunConfig) -> str:
    """What an LDA peer fit is beyond its run, its settings and code: names the fit's cache file and keys the
    finished trials that score it."""
    return hashlib.sha256(repr((cfg.lda, code_version(LDA_CODE))).encode()).hexdigest()[:8]


def lda_path(run_dir: Path, cfg: RunConfig) -> Path:
    return run_dir / f"lda-{lda_version(cfg)}.npz"


def lda_snapshot(run_dir: Path, cfg: RunConfig) -> Snapshot:
    """The scikit-learn LDA peer on this finished robot's cells (cached beside the run)."""
    path = lda_path(run_dir, cfg)
    if path.is_file():
        return Snapshot.load(path)
    snap = Snapshot.load(run_dir / "final_snapshot.npz")
    docs, counts = robot_documents(run_dir, snap, cfg)
    theta, tw = fit_lda(docs, counts, cfg.lda)
    out = replace(snap, descriptor=TopicDescriptor(tw, tw.sum(axis=1)),
                  local_map=LocalMap(snap.local_map.cell_ids, snap.local_map.coords, snap.local_map.word_totals, theta),
                  extra=dict(snap.extra, model="sklearn-lda"))
    out.save(path)
    return out


def lda_task(run_dir: Path, cfg: RunConfig) -> None:
    """An LDA fit as a task: its snapshot stays on disk (lda_snapshot reads it), nothing is sent back."""
    lda_snapshot(run_dir, cfg)


LDA_CODE = ("models.lda",)                                      # what the LDA peer's fit depends on, beyond the run
