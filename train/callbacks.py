"""Callbacks: a snapshot every N frames (to disk and to in-process hooks, e.g. a Zenoh publisher)."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import lightning as L

from train.snapshot import Snapshot

log = logging.getLogger(__name__)


class SnapshotCallback(L.Callback):
    """Writes out_dir/snapshots/<frames>.npz every `every` frames and final_snapshot.npz at the end.

    hooks: callables on_snapshot(snapshot) run in-process after each write; a failing hook is logged and
    counted (self.hook_errors), it never stops the robot.
    """

    def __init__(self, every: int, out_dir: str | Path, hooks: Optional[Sequence[Callable[[Snapshot], None]]] = None):
        if every <= 0:
            raise ValueError(f"snapshot interval must be positive, got {every}")
        self.every, self.out_dir = every, Path(out_dir)
        self.hooks: List[Callable[[Snapshot], None]] = list(hooks or [])
        self.hook_errors = 0
        self.last: Optional[Snapshot] = None
        self._last_at = -1

    def emit(self, module, name: str) -> Snapshot:
        snap = module.make_snapshot()
        snap.save(self.out_dir / name)
        self.last, self._last_at = snap, module.frames_seen
        for hook in self.hooks:
            try:
                hook(snap)
            except Exception as e:  # noqa: BLE001 - a publisher failure must not kill the robot
                self.hook_errors += 1
                log.warning("snapshot hook %r failed: %s: %s", hook, type(e).__name__, e)
        return snap

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        n = module.frames_seen
        if n and n % self.every == 0 and n != self._last_at and len(module.cell_map):
            self.emit(module, f"snapshots/{n:06d}.npz")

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
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        trainer.save_checkpoint(tmp)
        tmp.replace(self.path)
        return self.path

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        n = module.frames_seen
        if n and n % self.every == 0 and n != self._last_at:
            self.save(trainer)
            self._last_at = n
