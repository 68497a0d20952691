"""The robot-side snapshot publisher: signs, budgets and sends snapshots; receives the team topics."""
from __future__ import annotations

import logging
import threading
from pathlib import Path

from data.atomic_files import atomic_write
from train.fleet.auth import SIG_BYTES, Keyring, check_keys, drop_tag, sign, verify
from train.fleet.config import FleetConfig, mission_misfit
from train.fleet.downlink import decode_team
from train.fleet.framing import MessageError
from train.fleet.messages import Encoder
from train.fleet.transport import BudgetedPublisher, open_session, snapshot_key, team_key
from train.snapshot import Snapshot
from train.teamtopics import TeamTopics

log = logging.getLogger("shoal.fleet")
TEAM_ROUND = "fleet_team_round"   # in the run folder: the newest team round this robot accepted


class FleetPublisher:
    """Robot side: encode each snapshot (keyframes/deltas), publish it under the budget, count every byte."""

    def __init__(self, cfg: FleetConfig, robot: str, session=None, state_dir: str | Path | None = None):
        """state_dir (the robot's run folder): where the last instance's epoch is kept, so a restart always
        starts a later instance, even when the robot's clock went backwards (the node's replay check), and the
        newest team round seen, so a restarted robot still refuses older rounds (a replayed downlink)."""
        self.cfg, self.robot = cfg, robot
        key = snapshot_key(cfg.mission, robot)  # a bad robot id or missing keys fail before any session is opened
        check_keys(cfg.auth, f"robot {robot}")
        self.keys = Keyring(cfg.auth) if cfg.auth.enabled else None   # read again when a file changes (rotation)
        if self.keys is not None:
            self.keys.require_robot(robot)
            if cfg.team_topics:
                self.keys.node_public()   # verify only
        self.session = session if session is not None else open_session(cfg.transport, "robot")
        self._own_session = session is None
        try:
            self.pub = self.session.declare_publisher(key)
        except BaseException:
            self._close_session()
            raise
        self.encoder = Encoder(cfg.mission, cfg.compression, limits=cfg.limits)
        self.state_dir = Path(state_dir) if state_dir is not None else None
        if self.state_dir is not None:
            self.encoder.epoch = next_epoch(self.state_dir, self.encoder.epoch)
        self.out = BudgetedPublisher(self._put, cfg.budget_bytes_per_s, cfg.burst_bytes, cfg.budget_policy,
                                     cfg.max_delay_s)
        self._team: TeamTopics | None = None
        self._round = _read_int(self.state_dir / TEAM_ROUND) if self.state_dir is not None else -1   # newest seen
        self._team_lock = threading.Lock()
        self.downlink = {"received": 0, "bytes": 0, "rejected": 0, "stale": 0}
        self.sub = None
        if cfg.team_topics:
            try:
                self.sub = self.session.declare_subscriber(team_key(cfg.mission), self._on_team)
            except BaseException:
                self.pub.undeclare()
                self._close_session()
                raise

    def _on_team(self, sample) -> None:
        self.receive_team(sample.payload.to_bytes())

    def receive_team(self, data: bytes) -> bool:
        """Keep the newest valid team topics (a bad message, or a round not after the newest seen — also before
        a restart — is counted and dropped)."""
        with self._team_lock:
            self.downlink["bytes"] += len(data)
            try:
                data = verify(data, self.keys.node_public()) if self.keys is not None else drop_tag(data, SIG_BYTES)
                team = decode_team(data, self.cfg.mission, self.cfg.limits, self.cfg.vocab_size, robot=self.robot)
            except MessageError as e:
                self.downlink["rejected"] += 1
                log.warning("robot %s: team topics rejected (%s)", self.robot, e)
                return False
            if team.round <= self._round:
                self.downlink["stale"] += 1
                return False
            self._team, self._round = team, team.round
            if self.state_dir is not None:
                _write_int(self.state_dir / TEAM_ROUND, team.round)
            self.downlink["received"] += 1
            return True

    def latest_team(self) -> TeamTopics | None:
        with self._team_lock:
            return self._team

    def _put(self, payload: bytes) -> None:
        self.pub.put(payload)

    def on_snapshot(self, snap: Snapshot) -> bool:
        if snap.robot != self.robot:
            raise ValueError(f"fleet publisher for {self.robot} was handed a snapshot of robot {snap.robot}")
        bad = mission_misfit(self.cfg.mission_params, snap.vocab_hash, snap.cell_size,
                             snap.descriptor.topic_word.shape[1])
        if bad is not None:   # the node would refuse it: say so here, and spare the bandwidth
            log.warning("robot %s: snapshot not sent (%s: %s)", self.robot, *bad)
            self.out.stats.dropped += 1
            return False
        was_key_base = self.encoder.base_seq
        try:
            data = self.encoder.encode(snap)
        except MessageError as e:   # a snapshot over the fleet's limits: the node would refuse it
            log.warning("robot %s: snapshot not sent (%s)", self.robot, e)
            self.out.stats.dropped += 1
            return False
        data = sign(data, self.keys.require_robot(self.robot)) if self.keys is not None else data   # newest key
        if len(data) > self.cfg.max_message_bytes:
            log.warning("robot %s: %d-byte message over the %d limit, not sent (compress more)", self.robot,
                        len(data), self.cfg.max_message_bytes)
            self.out.stats.dropped += 1
            self.encoder.base, self.encoder.base_seq = None, -1
            return False
        ok = self.out.publish(data)
        if not ok and self.encoder.base_seq != was_key_base:  # a lost keyframe: make the next one a keyframe
            self.encoder.base, self.encoder.base_seq = None, -1
        return ok

    def report(self) -> dict:
        s = self.out.stats
        return {"robot": self.robot, "instance": self.encoder.instance, "sent": s.sent, "dropped": s.dropped,
                "delayed": s.delayed, "bytes_sent": s.bytes_sent,
                "bytes_per_exchange": s.bytes_sent / s.sent if s.sent else 0.0, "downlink": dict(self.downlink)}

    def close(self) -> None:
        self.out.close()   # policy 'latest': the last snapshot still waiting goes out first (up to max_delay_s)
        log.info("robot %s fleet traffic: %s", self.robot, self.report())
        try:
            if self.sub is not None:
                self.sub.undeclare()
            self.pub.undeclare()
        finally:
            self._close_session()

    def _close_session(self) -> None:
        if self._own_session:
            self.session.close()


def _read_int(f: Path) -> int:
    """The number a run-folder file holds; -1 when there is none (a first start)."""
    try:
        return int(f.read_text().strip())
    except (OSError, ValueError):
        return -1


def _write_int(f: Path, n: int) -> None:
    atomic_write(f, lambda p: p.write_text(f"{n}\n"))


def next_epoch(state_dir: Path, now_ms: int) -> int:
    """This instance's epoch: the clock, or one past the last instance's when the clock is behind it."""
    epoch = max(int(now_ms), _read_int(state_dir / "fleet_epoch") + 1)
    _write_int(state_dir / "fleet_epoch", epoch)
    return epoch


def fleet_hook(config: str | Path | FleetConfig, robot_id: str, state_dir: str | Path | None = None,
               insecure: bool = False) -> FleetPublisher:
    """What train/online.py calls for `--fleet CONFIG [--insecure]`: an object with on_snapshot(snapshot) and
    close(). insecure: a config that names no keys runs unsigned instead of refusing to start."""
    cfg = config if isinstance(config, FleetConfig) else FleetConfig.load(config)
    cfg = cfg.allowing_insecure() if insecure else cfg
    return FleetPublisher(cfg, robot_id, state_dir=state_dir)
