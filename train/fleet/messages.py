"""A snapshot message: header + descriptor + map arrays, framed (framing.py), keyframes and deltas.

Compression (CompressionConfig) trades bytes for fidelity: float16 values with a per-row scale (no overflow),
sparse top words per topic (top-N and/or a mass fraction), cell ids as int16 offsets, θ as top-k topics quantised
to 8 bits, coords derived from cell ids, and deltas against the last *keyframe* (not the last message, so one lost
delta never breaks the next; a lost keyframe only costs deltas until the next one).
"""
from __future__ import annotations

import sys
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from train.fleet.compression import CompressionConfig
from train.fleet.descriptor_codec import decode_rows, encode_rows, used_topic_weights
from train.fleet.framing import MSG_SCHEMA, MessageError, pack_message, unpack_message
from train.fleet.limits import FleetLimits, check_snapshot_header
from train.fleet.map_codec import decode_cells, encode_cells, map_blocks, overlay_map
from train.fleet.values import wt_log4
from train.snapshot import Snapshot, TopicDescriptor


@dataclass
class Encoder:
    """One robot process's sender: numbers messages, keeps the keyframe its deltas refer to."""
    mission: str
    cfg: CompressionConfig = field(default_factory=CompressionConfig)
    instance: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    # process start (ms): a later instance of a robot has a larger epoch (the node's replay check)
    epoch: int = field(default_factory=lambda: time.time_ns() // 1_000_000)
    seq: int = 0
    base: Snapshot | None = None      # what a receiver reconstructed from our last keyframe
    base_seq: int = -1
    limits: FleetLimits = field(default_factory=FleetLimits)   # a snapshot over them fails here, not at the node

    def encode(self, snap: Snapshot) -> bytes:
        snap.validate()
        delta = self.base is not None and self.seq % self.cfg.keyframe_every != 0 and _can_delta(self.base, snap)
        data = encode_snapshot(snap, self.mission, self.instance, self.seq, self.cfg,
                               base=self.base if delta else None, base_seq=self.base_seq, epoch=self.epoch)
        if not delta:  # the receiver's view of a keyframe is its decode, lossy parts included
            own = unpack_message(data, max(len(data), 1), max_body=sys.maxsize)
            self.base, self.base_seq = decode_snapshot(*own, limits=self.limits), self.seq
        self.seq += 1
        return data


def _can_delta(base: Snapshot, snap: Snapshot) -> bool:
    """Deltas only add/overwrite cells and rows, so the base must be a subset of the new snapshot."""
    return (base.descriptor.topic_word.shape == snap.descriptor.topic_word.shape
            and base.local_map.team_round == snap.local_map.team_round
            and np.isin(base.local_map.cell_ids, snap.local_map.cell_ids).all())


def _changed_rows(base: Snapshot, snap: Snapshot, tol: float) -> np.ndarray:
    a, b = snap.descriptor.topic_word.astype(np.float64), base.descriptor.topic_word.astype(np.float64)
    na, nb = a.sum(1), b.sum(1)
    shape_change = np.abs(a / np.maximum(na, 1e-12)[:, None] - b / np.maximum(nb, 1e-12)[:, None]).sum(1)
    mass_change = np.abs(na - nb) / np.maximum(np.maximum(na, nb), 1e-12)
    return np.flatnonzero((shape_change > tol) | (mass_change > tol))


def _changed_cells(base: Snapshot, snap: Snapshot, cfg: CompressionConfig) -> np.ndarray:
    """Indices into snap's cells that are new, or whose argmax or team label changed, or whose θ (L1) or word
    total moved by more than delta_tol (a sorted map: whose word-total bin changed — all it sends); with
    delta_cells "new", only the new ones."""
    m, b = snap.local_map, base.local_map
    if len(b.cell_ids) == 0:
        return np.arange(len(m.cell_ids))
    order = np.argsort(b.cell_ids)
    j = order[np.clip(np.searchsorted(b.cell_ids[order], m.cell_ids), 0, len(order) - 1)]
    known = b.cell_ids[j] == m.cell_ids
    if cfg.delta_cells == "new":
        return np.flatnonzero(~known)
    if cfg.map_stride > 1:   # compare what a keyframe would deliver now; resend whole blocks
        blk = map_blocks(m, np.arange(len(m.cell_ids)), cfg.map_stride)
        moved = (blk.label[blk.inv] != b.labels()[j]) | (wt_log4(blk.total)[blk.inv] != wt_log4(b.word_totals[j]))
        if blk.team is not None and b.team_labels is not None:
            moved |= blk.team[blk.inv] != b.team_labels[j]
        resend = np.zeros(len(blk.ids), bool)
        resend[blk.inv[~known | moved]] = True
        return np.flatnonzero(resend[blk.inv])
    moved = m.labels() != b.labels()[j]
    if cfg.map_coding == "sorted":
        moved |= wt_log4(m.word_totals) != wt_log4(b.word_totals[j])
    else:
        th_change = np.abs(m.theta - b.theta[j]).sum(1)
        wt_change = np.abs(m.word_totals - b.word_totals[j]) / np.maximum(m.word_totals, 1e-12)
        moved |= (th_change > cfg.delta_tol) | (wt_change > cfg.delta_tol)
    if m.team_labels is not None and b.team_labels is not None:
        moved |= m.team_labels != b.team_labels[j]
    return np.flatnonzero(~known | moved)


def encode_snapshot(snap: Snapshot, mission: str, instance: str, seq: int, cfg: CompressionConfig,
                    base: Snapshot | None = None, base_seq: int = -1, epoch: int = 0) -> bytes:
    K, V = snap.descriptor.topic_word.shape
    used = snap.descriptor.used_topics(snap.local_map)  # topics a robot never used are not sent
    if base is None:
        rows, cells = used, np.arange(len(snap.local_map.cell_ids))
    else:
        newly_used = np.flatnonzero(base.descriptor.topic_weights == 0)  # the keyframe holds a zero row there
        rows = np.intersect1d(np.union1d(_changed_rows(base, snap, cfg.delta_tol), newly_used), used)
        cells = _changed_cells(base, snap, cfg)
    arrays = {"topic_rows": used.astype(np.uint16 if K <= 65536 else np.uint32),
              "topic_weights": snap.descriptor.topic_weights[used].astype(np.float32)}
    arrays.update(encode_rows(snap.descriptor.topic_word, rows, cfg))
    meta, cell_arrays = encode_cells(snap.local_map, cells, cfg)
    arrays.update(cell_arrays)
    header = {"schema": MSG_SCHEMA, "snapshot_schema": snap.schema, "mission": mission, "robot": snap.robot,
              "instance": instance, "epoch": int(epoch), "seq": int(seq), "kind": "key" if base is None else "delta",
              "base_seq": int(base_seq) if base is not None else -1, "frame_index": int(snap.frame_index),
              "t": float(snap.t), "vocab_hash": snap.vocab_hash, "cell_size": float(snap.cell_size),
              "K": int(K), "V": int(V), **({"extra": snap.extra} if cfg.send_extra else {}), **meta}
    return pack_message(header, arrays, deflate=cfg.deflate, codec=cfg.codec)


def _start_descriptor(h: dict, base: Snapshot | None) -> np.ndarray:
    """The (K, V) descriptor the message's rows are written into: zeros, or a copy of a delta's keyframe."""
    if h["kind"] == "key":
        return np.zeros((h["K"], h["V"]), np.float32)
    if base is None:
        raise MessageError("missing_base", f"delta {h['seq']} needs keyframe {h['base_seq']}")
    if base.descriptor.topic_word.shape != (h["K"], h["V"]):
        raise ValueError(f"delta of K×V {h['K']}×{h['V']} against a keyframe of {base.descriptor.topic_word.shape}")
    return base.descriptor.topic_word.astype(np.float32)


def decode_snapshot(header: dict, arrays: dict[str, np.ndarray], base: Snapshot | None = None,
                    limits: FleetLimits = FleetLimits()) -> Snapshot:
    """Rebuild a Snapshot; a delta needs the keyframe it names. Every size the message states is checked against
    `limits` before anything is allocated from it. Raises MessageError."""
    h = header
    check_snapshot_header(h, limits)
    try:
        tw = _start_descriptor(h, base)
        decode_rows(arrays, tw)
        weights = used_topic_weights(arrays, tw)
        cells = decode_cells(h, arrays, h["K"], float(h["cell_size"]), limits)
        if h["kind"] == "delta":
            cells = overlay_map(base.local_map, cells, limits)
        snap = Snapshot(robot=h["robot"], frame_index=h["frame_index"], t=float(h["t"]), vocab_hash=h["vocab_hash"],
                        cell_size=float(h["cell_size"]), descriptor=TopicDescriptor(tw, weights),
                        local_map=cells, schema=h["snapshot_schema"], extra=dict(h.get("extra") or {}))
    except MessageError:
        raise
    except Exception as e:
        raise MessageError("malformed", f"{type(e).__name__}: {e}") from None
    try:
        return snap.validate()
    except ValueError as e:
        raise MessageError("non_finite" if "non-finite" in str(e) else "malformed", str(e)) from None
