"""One robot's online run: frames → words → cells → online topic model, with snapshots and resumable checkpoints.

    python train/online.py --dataset DIR --stream r00 --out RUN/r00 [--vocab V.npz] [--export PATH]

Programmatic: run_robot(frames, cfg, out_dir, vocab=...) -> final Snapshot. Re-running on the same out_dir
resumes from out_dir/checkpoints/last.ckpt (frames already mapped are skipped, no mapped cell is lost).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import lightning as L
import torch

from data.config_dicts import add_device_argument, add_set_argument, overridden
from models.device import resolve_device, resolve_devices
from models.photometric import PhotometricConfig, normalise_frames
from models.vocabulary import Vocabulary
from models.words import WordExtractor
from train.callbacks import ResumeCheckpoint, SnapshotCallback
from train.config import RobotConfig
from train.mapstore import MapJournal
from train.module import MAP_DIR, OnlineTopicModule, checkpoint_frames_seen
from train.snapshot import Snapshot
from train.stream import FrameSource, RobotStream, stream_loader
from train.teamtopics import TeamTopics

log = logging.getLogger(__name__)
CKPT_DIR, CKPT_NAME = "checkpoints", "last"


def checkpoint_path(out_dir: str | Path) -> Path:
    return Path(out_dir) / CKPT_DIR / f"{CKPT_NAME}.ckpt"


def _resolve_vocabulary(cfg: RobotConfig, vocab: Optional[Vocabulary]) -> Vocabulary:
    if vocab is not None:
        return vocab
    if not cfg.vocab_path:
        raise ValueError("no vocabulary: pass vocab= or set RobotConfig.vocab_path (the mission's own: "
                         "train.vocab.mission_vocabulary, or `shoal-vocab --dataset DIR --out V.npz`)")
    return Vocabulary.load(cfg.vocab_path)


def trainer_devices(dev: torch.device) -> tuple[str, list[int] | int]:
    """Lightning's (accelerator, devices) for one torch.device: one process on that one device."""
    if dev.type == "cuda":
        return "cuda", [dev.index if dev.index is not None else torch.cuda.current_device()]
    return "cpu", 1


def _lightning_trainer(progress: bool, callbacks=(), root: Path | None = None,
                      device: torch.device = torch.device("cpu")) -> L.Trainer:
    """One pass over the stream on `device`: no logger, validation or Lightning checkpoints (ours are
    incremental)."""
    accelerator, devices = trainer_devices(device)
    return L.Trainer(max_epochs=1, accelerator=accelerator, devices=devices, logger=False, callbacks=list(callbacks),
                     enable_checkpointing=False, enable_progress_bar=progress, enable_model_summary=False,
                     num_sanity_val_steps=0, limit_val_batches=0, log_every_n_steps=1,
                     default_root_dir=str(root) if root is not None else None)


def _make_trainer(cfg: RobotConfig, out: Path, snap_cb: SnapshotCallback, device: torch.device) -> L.Trainer:
    ckpt = ResumeCheckpoint(cfg.train.checkpoint_every, checkpoint_path(out))
    return _lightning_trainer(cfg.train.progress, [snap_cb, ckpt], out, device)


def _reader_stats(frames: FrameSource) -> dict:
    """The frame reader's skip counts per reason (e.g. data.dataset.StreamDataset.skipped), when it keeps them."""
    skipped = getattr(frames, "skipped", None)
    return {} if skipped is None else {"reader_skipped": {str(k): int(v) for k, v in dict(skipped).items()}}


def _normalised_source(frames: FrameSource, cfg: PhotometricConfig) -> FrameSource:
    """The robot's frames after its photometric step (the source itself when that step is off)."""
    if cfg.off:
        return frames
    return lambda: normalise_frames(frames() if callable(frames) else frames, cfg)


def run_robot(frames: FrameSource, cfg: RobotConfig, out_dir: str | Path, vocab: Optional[Vocabulary] = None,
              hooks: Optional[Sequence[Callable[[Snapshot], None]]] = None, export: str | Path | None = None,
              resume: bool = True, team_source: Optional[Callable[[], Optional[TeamTopics]]] = None) -> Snapshot:
    """Run one robot over `frames` (an iterable, or a callable returning one); returns the final snapshot.

    team_source: returns the newest team topics a fusion sent back (the fleet's downlink), or None; snapshots
    then also label every cell with its team topic.

    Every snapshot's `extra` holds the module's counters, `hook_errors` and, when the frame source keeps skip
    counts (a `.skipped` mapping, as data.dataset.StreamDataset), `reader_skipped`."""
    if export:
        from models.export import program_path
        if program_path(export) == Path(export):   # found now, not after the whole run
            raise ValueError(f"export {export}: the TorchScript path must not end in .pt2 (its program's suffix)")
    device = resolve_device(cfg.device, "device")   # a GPU this machine lacks: an error before any work
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    voc = _resolve_vocabulary(cfg, vocab)
    torch.set_num_threads(cfg.train.threads)
    module = OnlineTopicModule(voc.size, voc.hash, cfg, team_source=team_source, colour_bins=voc.cfg.colour_bins)
    ckpt_path = checkpoint_path(out)
    module.journal = MapJournal(ckpt_path.parent / MAP_DIR)
    start = checkpoint_frames_seen(ckpt_path) if (resume and ckpt_path.is_file()) else 0
    stream = RobotStream(_normalised_source(frames, cfg.photometric), WordExtractor(voc, cfg.words, device=device),
                         cfg.cells, start=start)
    snap_cb = SnapshotCallback(cfg.train.snapshot_every, out, hooks, run_stats=lambda: _reader_stats(frames))
    (out / "config.json").write_text(json.dumps(dict(cfg.to_dict(), vocab_hash=voc.hash), indent=1))
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    trainer = _make_trainer(cfg, out, snap_cb, device)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(does not have many workers|IterableDataset|"
                                "that has `__len__`|Total length of|checkpoint callback).*")
        trainer.fit(module, train_dataloaders=stream_loader(stream),
                    ckpt_path=str(ckpt_path) if start > 0 else None)
    if module.frames_seen == 0:
        raise ValueError(f"robot {cfg.robot}: the stream yielded no frames")
    if start > 0 and module.frames_seen == start:
        log.warning("robot %s: %s marks this run finished at %d frames; later frames are not read "
                    "(use --no-resume / resume=False to train on a changed stream)", cfg.robot, ckpt_path, start)
    if len(module.cell_map) == 0:
        raise ValueError(f"robot {cfg.robot}: {module.frames_seen} frames but none had valid depth "
                         f"({module.stats})")
    ResumeCheckpoint(1, ckpt_path).save(trainer)
    snap = snap_cb.last if (snap_cb.last is not None and snap_cb.last.extra.get("frames_seen") == module.frames_seen) \
        else snap_cb.emit(module, "final_snapshot.npz")
    if export:
        from models.export import export_onboard
        export_onboard(module.model, voc, cfg, export)
    return snap


def train_on_payloads(payloads: list, cfg: RobotConfig, vocab_size: int, vocab_hash: str) -> OnlineTopicModule:
    """Benchmark path: the same module and Trainer on precomputed per-frame payloads (no snapshots/checkpoints)."""
    torch.set_num_threads(cfg.train.threads)
    module = OnlineTopicModule(vocab_size, vocab_hash, cfg)
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    trainer = _lightning_trainer(progress=False, device=resolve_device(cfg.device, "device"))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore")
        trainer.fit(module, train_dataloaders=stream_loader(payloads))
    return module


def _dataset_frames(dataset: str, stream: str):
    """Frames of one stream of a shoal-rgbd dataset folder (the data package's reader)."""
    from data.dataset import StreamDataset
    # re-iterable, skips (and counts) unreadable frames; a robot never reads labels (nor skips on a bad label file)
    return StreamDataset(dataset, stream, load_labels=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="shoal-rgbd dataset folder")
    ap.add_argument("--stream", required=True, help="stream (robot) id, e.g. r00")
    ap.add_argument("--out", default="", help="output folder for snapshots and checkpoints "
                    "(default: runs/online/<dataset folder>/<stream>)")
    ap.add_argument("--vocab", default="", help="vocabulary .npz (default: the mission's own, built from the first frames of every "
                    "stream of --dataset and cached; train/vocab.py)")
    ap.add_argument("--export", default="", help="write the TorchScript onboard module here, "
                    "and its torch.export program beside it (suffix .pt2)")
    ap.add_argument("--no-resume", action="store_true")
    ap.add_argument("--snapshot-every", type=int, default=None)
    ap.add_argument("--fleet", default="", help="fleet config JSON: publish every snapshot over Zenoh (train/fleet/publisher.py)")
    ap.add_argument("--insecure", action="store_true", help="with --fleet: run unsigned when the config names no "
                    'keys (as "auth": {"mode": "none"}; a trusted network only)')
    add_set_argument(ap, "RobotConfig", "model.num_topics=8, cells.cell_size=0.5; the full config is written to "
                     "OUT/config.json")
    add_device_argument(ap, ["device"])
    a = ap.parse_args(argv)
    out = a.out or str(Path("runs") / "online" / Path(a.dataset).resolve().name / a.stream)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = RobotConfig(robot=a.stream)
    if a.snapshot_every is not None:
        cfg = replace(cfg, train=replace(cfg.train, snapshot_every=a.snapshot_every))
    cfg = overridden(ap, cfg, a.set)
    from train.vocab import vocabulary_for_dataset
    try:
        resolve_devices(cfg, ["device"])   # before the vocabulary, which may take a while
        voc = Vocabulary.load(a.vocab) if a.vocab else vocabulary_for_dataset(a.dataset, photometric=cfg.photometric)
        fleet = None
        if a.fleet:
            from train.fleet.publisher import fleet_hook
            fleet = fleet_hook(a.fleet, a.stream, state_dir=out, insecure=a.insecure)
        try:
            snap = run_robot(_dataset_frames(a.dataset, a.stream), cfg, out, vocab=voc,
                             export=a.export or None, resume=not a.no_resume,
                             hooks=[fleet.on_snapshot] if fleet else None,
                             team_source=fleet.latest_team if fleet else None)
        finally:
            if fleet:
                fleet.close()
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"robot": snap.robot, "frame_index": snap.frame_index, "cells": len(snap.local_map.cell_ids),
                      "vocab_hash": snap.vocab_hash, **snap.extra}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
