"""Callbacks: a snapshot every N frames (to disk and to in-process hooks, e.g. a Zenoh publisher)."""
from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import lightning as L

from data.atomic_files import atomic_write
from train.snapshot import Snapshot

log = logging.getLogger(__name__)


class SnapshotCallback(L.Callback):
    """Writes out_dir/snapshots/<frames>.npz every `every` frames and final_snapshot.npz at the end.

    hooks: callables on_snapshot(snapshot) run in-process after each write; a failing hook is logged and
    counted (self.hook_errors), it never stops the robot.
    run_stats: returns run-level counts (e.g. the frame reader's skips) merged into every snapshot's `extra`,
    next to `hook_errors`, so skips are visible in the run's output, not only in its log.
    """

    def __init__(self, every: int, out_dir: str | Path, hooks: Optional[Sequence[Callable[[Snapshot], None]]] = None,
                 run_stats: Optional[Callable[[], dict]] = None):
        if every <= 0:
            raise ValueError(f"snapshot interval must be positive, got {every}")
        self.every, self.out_dir = every, Path(out_dir)
        self.hooks: List[Callable[[Snapshot], None]] = list(hooks or [])
        self.run_stats = run_stats
        self.hook_errors = 0
        self.last: Optional[Snapshot] = None
        self._last_at = -1

    def run_extra(self) -> dict:
        return dict(self.run_stats() if self.run_stats else {}, hook_errors=self.hook_errors)

    def emit(self, module, name: str, full: bool = True) -> Snapshot:
        snap = module.make_snapshot(full)
        snap.extra.update(self.run_extra())
        snap.save(self.out_dir / name, compress=full)   # periodic ones: writing costs what the map costs
        self.last, self._last_at = snap, module.frames_seen
        errors_before = self.hook_errors
        for hook in self.hooks:
            try:
                hook(snap)
            except Exception as e:  # noqa: BLE001 - a publisher failure must not kill the robot
                self.hook_errors += 1
                log.warning("snapshot hook %r failed: %s: %s", hook, type(e).__name__, e)
        if self.hook_errors != errors_before:   # the file also counts the failures of its own hooks
            snap = replace(snap, extra=dict(snap.extra, hook_errors=self.hook_errors))
            snap.save(self.out_dir / name, compress=full)
            self.last = snap
        return snap

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        n = module.frames_seen
        if n and n % self.every == 0 and n != self._last_at and len(module.cell_map):
            self.emit(module, f"snapshots/{n:06d}.npz", full=False)   # bounded work, whatever the map's size

    def on_train_end(self, trainer, module) -> None:
        if len(module.cell_map):
            self.emit(module, "final_snapshot.npz")


class ResumeCheckpoint(L.Callback):
    """A Lightning checkpoint (trainer.save_checkpoint: model, optimiser, loops and the robot's cell map)
    written atomically to `path` every `every` frames, so a killed robot restarts where it stopped."""

    def __init__(self, every: int, path: str | Path):
        if every <= 0:
            raise ValueError(f"checkpoint interval must be positive, got {every}")
        self.every, self.path = every, Path(path)
        self._last_at = -1

    def save(self, trainer) -> Path:
        return atomic_write(self.path, trainer.save_checkpoint)

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        n = module.frames_seen
        if n and n % self.every == 0 and n != self._last_at:
            self.save(trainer)
            self._last_at = n
