"""The fusion node's on-disk cache (OUT/cache): what it accepted, so a restarted node recovers the same fused map.

state.json (mission and per-robot instance, keyframe and replay counters), <robot>.npz (newest accepted snapshot),
<robot>.key.npz (newest keyframe, so deltas still decode), team-<round>.npz (team topics robots may refer to).
A file that no longer reads is logged and skipped, never fatal.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.atomic_files import atomic_write, atomic_write_bytes
from eval.node.admission import Mission, RobotState
from train.snapshot import Snapshot
from train.teamtopics import TeamTopics

log = logging.getLogger("shoal.fuse")


@dataclass
class _Recovered:
    """What a previous node run accepted (the mission's settings are restored into the Mission passed in)."""
    robots: dict[str, RobotState] = field(default_factory=dict)
    latest: dict[str, Snapshot] = field(default_factory=dict)
    teams: dict[int, TeamTopics] = field(default_factory=dict)


class NodeCache:
    def __init__(self, folder: Path):
        self.dir = Path(folder)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._encoded: tuple[Snapshot, bytes] | None = None

    def snapshot_bytes(self, snap: Snapshot) -> bytes:
        """A snapshot's file, compressed once when it is written both as a keyframe and as the newest."""
        if self._encoded is None or self._encoded[0] is not snap:
            self._encoded = (snap, snap.to_bytes())
        return self._encoded[1]

    def save_state(self, mission: Mission, robots: dict[str, RobotState]) -> None:
        state = {"vocab_hash": mission.vocab_hash, "cell_size": mission.cell_size, "vocab_size": mission.vocab_size,
                 "robots": {r: {"instance": s.instance, "key_seq": s.key_seq, "epoch": s.epoch, "seq": s.seq}
                            for r, s in robots.items()}}
        atomic_write(self.dir / "state.json", lambda p: p.write_text(json.dumps(state)))

    def save_snapshot(self, snap: Snapshot) -> None:
        atomic_write_bytes(self.dir / f"{snap.robot}.npz", self.snapshot_bytes(snap))

    def save_keyframe(self, robot: str, snap: Snapshot) -> None:
        atomic_write_bytes(self.dir / f"{robot}.key.npz", self.snapshot_bytes(snap))

    def save_team(self, team: TeamTopics) -> None:
        np.savez(self.dir / f"team-{team.round}.npz", topic_word=team.topic_word, vocab_hash=np.array(team.vocab_hash))

    def drop_team(self, round_: int) -> None:
        (self.dir / f"team-{round_}.npz").unlink(missing_ok=True)

    def recover(self, mission: Mission, now: float) -> _Recovered:
        """Everything a previous node run accepted (empty when there is no readable state.json)."""
        out = _Recovered()
        p = self.dir / "state.json"
        if not p.exists():
            return out
        try:
            state = json.loads(p.read_text())
            cell_size = None if state.get("cell_size") is None else float(state["cell_size"])
            vocab_size = None if state.get("vocab_size") is None else int(state["vocab_size"])
            robots = {str(r): (str(info["instance"]), int(info.get("key_seq", -1)), int(info.get("epoch", -1)),
                               int(info.get("seq", -1))) for r, info in state.get("robots", {}).items()}
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
            log.warning("cache state %s unreadable (%s); starting empty", p, e)
            return out
        # the config's parameters win; a node without them (unsigned) takes back what it had learnt
        mission.vocab_hash = mission.vocab_hash or state.get("vocab_hash")
        mission.cell_size = mission.cell_size if mission.cell_size is not None else cell_size
        mission.vocab_size = mission.vocab_size if mission.vocab_size is not None else vocab_size
        for robot, (instance, key_seq, epoch, seq) in robots.items():
            st = out.robots[robot] = RobotState(instance, now, epoch=epoch, seq=seq)
            self.recover_keyframe(robot, st, key_seq)
            snap = self.recover_snapshot(robot, mission)
            if snap is not None:
                out.latest[robot] = snap
                mission.fix(snap)  # caches written before cell size / V were kept in state.json
        out.teams = self.recover_teams()
        log.info("recovered %d robots from %s", len(out.latest), self.dir)
        return out

    def recover_snapshot(self, robot: str, mission: Mission) -> Snapshot | None:
        f = self.dir / f"{robot}.npz"
        if not f.exists():
            return None
        try:
            snap = Snapshot.load(f)
        except ValueError as e:
            log.warning("cache: skipping %s", e)
            return None
        bad = mission.misfit(snap)
        if bad is not None:
            log.warning("cache: skipping %s (%s: %s)", f, *bad)
            return None
        return snap

    def recover_keyframe(self, robot: str, st: RobotState, key_seq: int) -> None:
        f = self.dir / f"{robot}.key.npz"
        if key_seq < 0 or not f.exists():
            return
        try:
            st.keyframes[key_seq] = Snapshot.load(f)
            st.key_seq = key_seq
        except ValueError as e:
            log.warning("cache: skipping keyframe %s (later deltas wait for the next keyframe)", e)

    def recover_teams(self) -> dict[int, TeamTopics]:
        """The rounds robots' team labels may refer to."""
        teams = {}
        for f in sorted(self.dir.glob("team-*.npz")):
            try:
                z = np.load(f)
                r = int(f.stem.split("-", 1)[1])
                teams[r] = TeamTopics(r, str(z["vocab_hash"]), z["topic_word"])
            except (OSError, ValueError, KeyError) as e:
                log.warning("cache: skipping team topics %s (%s)", f, e)
        return teams
