"""Snapshot: the only thing that leaves a robot (topic descriptor + local map), with a versioned file format."""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write_bytes

SCHEMA = "shoal-snapshot/1"


@dataclass
class TopicDescriptor:
    """Per-topic word distributions as expected word counts (K, V) and per-topic weights (K,)."""
    topic_word: np.ndarray
    topic_weights: np.ndarray

    @property
    def num_topics(self) -> int:
        return int(self.topic_word.shape[0])

    def used_topics(self, local_map: "LocalMap | None" = None, min_weight: float = 1e-6) -> np.ndarray:
        """Indices of topics worth sending/matching: some weight, and (given a map) the argmax of some cell."""
        used = self.topic_weights > min_weight * max(float(self.topic_weights.sum()), 1e-12)
        if local_map is not None and len(local_map.cell_ids):
            hit = np.zeros(self.num_topics, dtype=bool)
            hit[np.unique(local_map.labels())] = True
            used &= hit
        return np.flatnonzero(used)


@dataclass
class LocalMap:
    """A robot's cells: packed ids (M,), centres (M, 3), word totals (M,), topic distribution θ (M, K).

    team_labels (M,): each cell's team topic (train/teamtopics.py) of fusion round `team_round`, when the robot
    has received team topics (None before)."""
    cell_ids: np.ndarray
    coords: np.ndarray
    word_totals: np.ndarray
    theta: np.ndarray
    team_labels: np.ndarray | None = None
    team_round: int = -1

    def labels(self) -> np.ndarray:
        return np.argmax(self.theta, axis=1) if len(self.theta) else np.zeros(0, dtype=np.int64)


@dataclass
class Snapshot:
    robot: str
    frame_index: int
    t: float
    vocab_hash: str
    cell_size: float
    descriptor: TopicDescriptor
    local_map: LocalMap
    schema: str = SCHEMA
    extra: dict = field(default_factory=dict)

    def validate(self) -> "Snapshot":
        """Raise ValueError on anything a fusion node must not trust."""
        if self.schema != SCHEMA:
            raise ValueError(f"snapshot schema {self.schema!r} is not {SCHEMA!r}")
        tw, w = self.descriptor.topic_word, self.descriptor.topic_weights
        if tw.ndim != 2 or w.shape != (tw.shape[0],):
            raise ValueError(f"descriptor shapes {tw.shape} / {w.shape} do not agree")
        if not (np.isfinite(tw).all() and np.isfinite(w).all()):
            raise ValueError(f"robot {self.robot}: descriptor has non-finite values")
        m = self.local_map
        M = len(m.cell_ids)
        if m.coords.shape != (M, 3) or m.word_totals.shape != (M,) or m.theta.shape != (M, tw.shape[0]):
            raise ValueError(f"robot {self.robot}: local map shapes do not agree with {M} cells and K={tw.shape[0]}")
        if not np.isfinite(m.theta).all():
            raise ValueError(f"robot {self.robot}: local map has non-finite topic distributions")
        if m.team_labels is not None and (m.team_labels.shape != (M,) or m.team_round < 0):
            raise ValueError(f"robot {self.robot}: team labels must be (M,) with a round >= 0")
        return self

    # --- file format: one .npz, arrays plus a JSON header -------------------------------------------
    def to_bytes(self, compress: bool = True) -> bytes:
        header = {"schema": self.schema, "robot": self.robot, "frame_index": int(self.frame_index),
                  "t": float(self.t), "vocab_hash": self.vocab_hash, "cell_size": float(self.cell_size),
                  "extra": self.extra, "team_round": int(self.local_map.team_round)}
        team = {} if self.local_map.team_labels is None else {"team_labels": self.local_map.team_labels.astype(np.int32)}
        buf = io.BytesIO()
        (np.savez_compressed if compress else np.savez)(
            buf, **team, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
            topic_word=self.descriptor.topic_word.astype(np.float32),
            topic_weights=self.descriptor.topic_weights.astype(np.float32),
            cell_ids=self.local_map.cell_ids.astype(np.int64), coords=self.local_map.coords.astype(np.float32),
            word_totals=self.local_map.word_totals.astype(np.float32), theta=self.local_map.theta.astype(np.float32))
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "Snapshot":
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            h = json.loads(bytes(z["header"]).decode())
            snap = cls(robot=str(h["robot"]), frame_index=int(h["frame_index"]), t=float(h["t"]),
                       vocab_hash=str(h["vocab_hash"]), cell_size=float(h["cell_size"]),
                       descriptor=TopicDescriptor(z["topic_word"], z["topic_weights"]),
                       local_map=LocalMap(z["cell_ids"], z["coords"], z["word_totals"], z["theta"],
                                          z["team_labels"] if "team_labels" in z.files else None,
                                          int(h.get("team_round", -1))),
                       schema=str(h["schema"]), extra=dict(h.get("extra", {})))
        except Exception as e:  # zip, json and key errors all mean the same thing to a caller
            raise ValueError(f"not a readable snapshot: {type(e).__name__}: {e}") from None
        return snap.validate()

    def save(self, path: str | Path, compress: bool = True) -> Path:
        """compress=False: ~10× faster to write (a long mission's periodic snapshots), ~2× larger."""
        return atomic_write_bytes(path, self.to_bytes(compress))  # a reader never sees half a snapshot

    @classmethod
    def load(cls, path: str | Path) -> "Snapshot":
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read snapshot {path}: {e}") from None
        try:
            return cls.from_bytes(data)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
