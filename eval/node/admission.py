"""The fusion node's admission of one message: authenticate, unpack, check that it belongs to this mission and this
robot instance, that it is not a replay, and that its snapshot can be fused with the others.

No disk and no fusion here: `Admission.judge` returns a verdict and the decoded snapshot; the node stores it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

from train.fleet.auth import TAG_BYTES, Keyring, drop_tag, is_signed, verify
from train.fleet.config import FleetConfig, mission_misfit
from train.fleet.framing import MessageError, unpack_message
from train.fleet.limits import check_snapshot_header
from train.fleet.messages import decode_snapshot
from train.fleet.transport import robot_from_key
from train.snapshot import Snapshot

log = logging.getLogger("shoal.fuse")
REJECT_REASONS = ("oversized", "truncated", "wrong_schema", "checksum", "malformed", "bad_header", "wrong_mission",
                  "key_mismatch", "unknown_vocab", "wrong_cell_size", "wrong_vocab_size", "no_topics",
                  "non_finite", "missing_base", "duplicate_robot", "unsigned", "bad_signature", "unknown_key",
                  "revoked", "replayed")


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
    """What every snapshot must share: the vocabulary (hash and size V) and the cell size, from the fleet config.
    Only an unsigned node may run without them: it learns what is unset from the first snapshot it accepts."""
    vocab_hash: str | None = None
    cell_size: float | None = None
    vocab_size: int | None = None

    @classmethod
    def from_config(cls, cfg: FleetConfig) -> "Mission":
        unset = [k for k, v in cfg.mission_params.items() if v is None]
        if unset and cfg.auth.enabled:   # else the first key holder to speak would fix them for everyone
            raise ValueError(f"a signed fleet's config must state the mission's {', '.join(unset)} (train/vocab.py "
                             f"prints the vocabulary's hash and size; cell_size is the robots' cells.cell_size)")
        if unset:
            log.warning("mission %s: %s unset: the first snapshot accepted fixes them", cfg.mission, ", ".join(unset))
        return cls(cfg.vocab_hash, cfg.cell_size, cfg.vocab_size)

    def fix(self, snap: Snapshot) -> None:
        self.vocab_hash = self.vocab_hash or snap.vocab_hash
        if self.cell_size is None:
            self.cell_size = float(snap.cell_size)
        if self.vocab_size is None:
            self.vocab_size = int(snap.descriptor.topic_word.shape[1])

    def stated_misfit(self, vocab_hash: str, cell_size: float, V: int) -> tuple[str, str] | None:
        """(reason, detail) if a snapshot of this vocabulary, cell size and V cannot be fused with the mission's
        others (checked on the header, before decoding, and again on what a cache holds)."""
        return mission_misfit(vars(self), vocab_hash, cell_size, V)

    def misfit(self, snap: Snapshot) -> tuple[str, str] | None:
        """(reason, detail) if the snapshot cannot be fused with the mission's others; one such robot would
        otherwise make every later fusion fail."""
        bad = self.stated_misfit(snap.vocab_hash, snap.cell_size, snap.descriptor.topic_word.shape[1])
        if bad is None and len(snap.descriptor.used_topics(snap.local_map)) == 0:
            return "no_topics", f"frame {snap.frame_index}: no used topic (no weight on any cell's argmax)"
        return bad


@dataclass
class _Judged:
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

    def judge(self, key: str, payload: bytes, latest: dict[str, Snapshot]) -> _Judged:
        """What to do with one message, given the newest accepted snapshot per robot."""
        now = self.clock()
        try:
            signed = is_signed(payload)
            payload = self.authenticate(key, payload)
            h, arrays = unpack_message(payload, self.cfg.max_message_bytes, self.cfg.limits.max_body_bytes)
            check_snapshot_header(h, self.cfg.limits)   # types and stated sizes, before anything reads them
        except MessageError as e:
            return _Judged(Verdict(False, e.reason, robot_from_key(key), str(e)))
        robot = h["robot"]
        bad = self.belongs(key, h)
        if bad is not None:
            return _Judged(Verdict(False, bad[0], robot, bad[1]))
        verified = self.keys is not None and signed   # unsigned ones (auth.require false) never move replay state
        replay = self.replayed(robot, h) if verified else None
        if replay is not None:
            return _Judged(Verdict(False, "replayed", robot, replay))
        state = self.owner(robot, h["instance"], now)
        if state is None:
            return _Judged(Verdict(False, "duplicate_robot", robot,
                                  f"instance {h['instance']} while {self.robots[robot].instance} is live"))
        if verified:
            state.epoch, state.seq = h["epoch"], h["seq"]
        base = state.keyframes.get(h["base_seq"]) if h["kind"] == "delta" else None
        try:
            snap = decode_snapshot(h, arrays, base, self.cfg.limits)
        except MessageError as e:
            return _Judged(Verdict(False, e.reason, robot, str(e)))
        bad = self.mission.misfit(snap)
        if bad is not None:
            return _Judged(Verdict(False, bad[0], robot, bad[1]))
        state.last_seen = now
        keyframe = h["seq"] if h["kind"] == "key" else None
        cur = latest.get(robot)
        if cur is not None and snap.frame_index <= cur.frame_index:
            return _Judged(Verdict(False, "stale", robot, f"frame {snap.frame_index} <= held {cur.frame_index}"),
                          snap, keyframe, len(payload))
        return _Judged(Verdict(True, "accepted", robot), snap, keyframe, len(payload))

    def belongs(self, key: str, h: dict) -> tuple[str, str] | None:
        """(reason, detail) unless the header is of this mission, of the robot the key expression names, and
        states the mission's vocabulary, cell size and V (checked before anything is decoded)."""
        if h["mission"] != self.cfg.mission:
            return "wrong_mission", f"mission {h['mission']!r}"
        if robot_from_key(key) != h["robot"]:
            return "key_mismatch", f"key {key} carries robot {h['robot']}"
        return self.mission.stated_misfit(h["vocab_hash"], h["cell_size"], h["V"])

    def authenticate(self, key: str, payload: bytes) -> bytes:
        """The message without its tag, verified with the key of the robot named by the key expression (the
        header must then name the same robot: key_mismatch) as the key folder holds it now (a rotated key's
        predecessor no longer verifies; a revoked robot is refused, signed or not). Without keys a tag is dropped
        unchecked."""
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
        epoch, seq = h["epoch"], h["seq"]
        if h["instance"] == st.instance:
            return None if seq > st.seq else f"seq {seq} <= {st.seq} already seen from instance {st.instance}"
        return None if epoch > st.epoch else f"instance {h['instance']} started at {epoch}, not after {st.epoch}"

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
