"""The fusion node's admission of one message: authenticate, unpack, check that it belongs to this mission and this
robot instance, that it is not a replay, and that its snapshot can be fused with the others.

No disk and no fusion here: `Admission.judge` returns a verdict and the decoded snapshot; the node stores it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from train.fleet.auth import TAG_BYTES, Keyring, drop_tag, is_signed, verify
from train.fleet.config import FleetConfig
from train.fleet.framing import MessageError, unpack_message
from train.fleet.messages import decode_snapshot
from train.fleet.transport import robot_from_key
from train.snapshot import Snapshot

log = logging.getLogger("shoal.fuse")
REJECT_REASONS = ("oversized", "truncated", "wrong_schema", "checksum", "malformed", "wrong_mission",
                  "key_mismatch", "unknown_vocab", "wrong_cell_size", "wrong_vocab_size", "no_topics",
                  "non_finite", "missing_base", "duplicate_robot", "unsigned", "bad_signature", "unknown_key",
                  "replayed")


@dataclass
class Verdict:
    accepted: bool
    reason: str          # "accepted", "stale" (older/duplicate, harmless) or one of REJECT_REASONS
    robot: str | None = None
    detail: str = ""


@dataclass
class RobotState:
    instance: str
    last_seen: float
    keyframes: dict[int, Snapshot] = field(default_factory=dict)  # seq → decoded keyframe, for deltas
    key_seq: int = -1    # the newest keyframe, also cached on disk so deltas still decode after a node restart
    epoch: int = -1      # signed fleets: the instance's start and its last sequence number (replay check,
    seq: int = -1        # kept in the cache across node restarts)


@dataclass
class Mission:
    """What every snapshot must share: the vocabulary (fixed by the config or by the first accepted snapshot),
    the cell size and V (fixed by the first accepted snapshot)."""
    vocab_hash: str | None = None
    cell_size: float | None = None
    vocab_size: int | None = None

    def fix(self, snap: Snapshot) -> None:
        self.vocab_hash = self.vocab_hash or snap.vocab_hash
        if self.cell_size is None:
            self.cell_size = float(snap.cell_size)
        if self.vocab_size is None:
            self.vocab_size = int(snap.descriptor.topic_word.shape[1])

    def misfit(self, snap: Snapshot) -> tuple[str, str] | None:
        """(reason, detail) if the snapshot cannot be fused with the mission's others; one such robot would
        otherwise make every later fusion fail."""
        V = snap.descriptor.topic_word.shape[1]
        if self.cell_size is not None and not np.isclose(snap.cell_size, self.cell_size, rtol=1e-6, atol=0):
            return "wrong_cell_size", f"cell size {snap.cell_size} is not the mission's {self.cell_size}"
        if self.vocab_size is not None and V != self.vocab_size:
            return "wrong_vocab_size", f"V={V} words is not the mission's {self.vocab_size}"
        if len(snap.descriptor.used_topics(snap.local_map)) == 0:
            return "no_topics", f"frame {snap.frame_index}: no used topic (no weight on any cell's argmax)"
        return None


@dataclass
class Judged:
    """A verdict, and for a message that decoded: its snapshot and whether it is a keyframe (with its seq)."""
    verdict: Verdict
    snapshot: Snapshot | None = None
    keyframe_seq: int | None = None
    size: int = 0


class Admission:
    def __init__(self, cfg: FleetConfig, mission: Mission, clock: Callable[[], float]):
        self.cfg, self.mission, self.clock = cfg, mission, clock
        self.keys = Keyring(cfg.auth) if cfg.auth.enabled else None
        self.robots: dict[str, RobotState] = {}

    def judge(self, key: str, payload: bytes, latest: dict[str, Snapshot]) -> Judged:
        """What to do with one message, given the newest accepted snapshot per robot."""
        now = self.clock()
        try:
            signed = is_signed(payload)
            payload = self.authenticate(key, payload)
            h, arrays = unpack_message(payload, self.cfg.max_message_bytes)
        except MessageError as e:
            return Judged(Verdict(False, e.reason, robot_from_key(key), str(e)))
        robot = str(h.get("robot"))
        if h.get("mission") != self.cfg.mission:
            return Judged(Verdict(False, "wrong_mission", robot, f"mission {h.get('mission')!r}"))
        if robot_from_key(key) != robot:
            return Judged(Verdict(False, "key_mismatch", robot, f"key {key} carries robot {robot}"))
        vocab = self.mission.vocab_hash
        if vocab is not None and h.get("vocab_hash") != vocab:
            return Judged(Verdict(False, "unknown_vocab", robot, f"vocabulary {h.get('vocab_hash')} is not {vocab}"))
        verified = self.keys is not None and signed   # unsigned ones (auth.require false) never move replay state
        replay = self.replayed(robot, h) if verified else None
        if replay is not None:
            return Judged(Verdict(False, "replayed", robot, replay))
        state = self.owner(robot, str(h.get("instance")), now)
        if state is None:
            return Judged(Verdict(False, "duplicate_robot", robot,
                                  f"instance {h.get('instance')} while {self.robots[robot].instance} is live"))
        if verified:
            state.epoch, state.seq = int(h.get("epoch", -1)), int(h["seq"])
        base = state.keyframes.get(int(h.get("base_seq", -1))) if h.get("kind") == "delta" else None
        try:
            snap = decode_snapshot(h, arrays, base)
        except MessageError as e:
            return Judged(Verdict(False, e.reason, robot, str(e)))
        bad = self.mission.misfit(snap)
        if bad is not None:
            return Judged(Verdict(False, bad[0], robot, bad[1]))
        state.last_seen = now
        keyframe = int(h["seq"]) if h["kind"] == "key" else None
        cur = latest.get(robot)
        if cur is not None and snap.frame_index <= cur.frame_index:
            return Judged(Verdict(False, "stale", robot, f"frame {snap.frame_index} <= held {cur.frame_index}"),
                          snap, keyframe, len(payload))
        return Judged(Verdict(True, "accepted", robot), snap, keyframe, len(payload))

    def authenticate(self, key: str, payload: bytes) -> bytes:
        """The message without its tag, verified with the key of the robot named by the key expression (the
        header must then name the same robot: key_mismatch). Without keys a tag is dropped unchecked."""
        if self.keys is None:
            return drop_tag(payload)
        if len(payload) > self.cfg.max_message_bytes + TAG_BYTES:   # before hashing it
            raise MessageError("oversized", f"{len(payload)} bytes > limit {self.cfg.max_message_bytes}")
        return verify(payload, self.keys.robot(robot_from_key(key) or ""), self.cfg.auth.require)

    def replayed(self, robot: str, h: dict) -> str | None:
        """Why a verified message is an old one: an earlier sequence number of the current instance, or any
        message of an instance that started before it (a replay after a robot or node restart)."""
        st = self.robots.get(robot)
        if st is None or st.epoch < 0:
            return None
        epoch, seq = int(h.get("epoch", -1)), int(h["seq"])
        if str(h.get("instance")) == st.instance:
            return None if seq > st.seq else f"seq {seq} <= {st.seq} already seen from instance {st.instance}"
        return None if epoch > st.epoch else f"instance {h.get('instance')} started at {epoch}, not after {st.epoch}"

    def owner(self, robot: str, instance: str, now: float) -> RobotState | None:
        """The robot's state if `instance` may speak for it: same instance, first one, or a restart (takeover)."""
        st = self.robots.get(robot)
        if st is None or st.instance == instance:
            if st is None:
                st = self.robots[robot] = RobotState(instance, now)
            return st
        if now - st.last_seen < self.cfg.takeover_after_s:
            return None
        log.info("robot %s: instance %s takes over from silent %s (restart)", robot, instance, st.instance)
        st = self.robots[robot] = RobotState(instance, now)
        return st
