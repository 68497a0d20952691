"""Fleet configuration (one JSON file shared by robots and fusion node) and the robot-side snapshot publisher."""
from __future__ import annotations

import json
import logging
import threading
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from data.atomic_files import atomic_write
from data.config_dicts import config_from_dict
from train.auth import SIG_BYTES, AuthConfig, Keyring, drop_tag, sign, verify
from train.messages import DEFAULT_MAX_BYTES, CompressionConfig, Encoder, MessageError
from train.snapshot import Snapshot
from train.teamtopics import TeamTopics, decode_team
from train.transport import BudgetedPublisher, TransportConfig, open_session, snapshot_key, team_key

log = logging.getLogger("shoal.fleet")


@dataclass(frozen=True)
class FleetConfig:
    mission: str = "shoal"
    transport: TransportConfig = field(default_factory=TransportConfig)
    budget_bytes_per_s: float | None = None   # per robot; None = unlimited
    burst_bytes: int = 256 * 1024             # token-bucket depth
    budget_policy: str = "drop"               # drop | delay (then drop after max_delay_s) | latest (the newest
                                              # waiting snapshot goes out when the budget allows; no deltas)
    max_delay_s: float = 2.0
    max_message_bytes: int = DEFAULT_MAX_BYTES
    compression: CompressionConfig = field(default_factory=CompressionConfig)
    vocab_hash: str | None = None             # None: the first accepted message fixes the mission's vocabulary
    fuse_every_s: float = 2.0                 # 0 = fuse on every accepted update
    fusion_method: str = "clear-corr-0.65"   # eval.methods.RECOMMENDED (train/ cannot import eval/)
    fusion: dict = field(default_factory=dict)  # eval.methods.FusionConfig fields; the node refuses unknown ones
    takeover_after_s: float = 5.0             # a second instance of a robot id is a duplicate unless the first
                                              # has been silent this long (then it is a restart and takes over)
    ground_truth: str | None = None           # npz with cell_ids, classes → the node reports AMI
    team_topics: bool = True                  # the node sends the team topics back after each fusion; robots
                                              # label their cells with them (the flow-back, README)
    auth: AuthConfig = field(default_factory=AuthConfig)   # HMAC-signed messages (train/auth.py)
    downlink_bytes_per_s: float | None = None  # the node's budget for team topics (one broadcast); None = unlimited;
    downlink_burst_bytes: int = 64 * 1024      # the newest round waiting goes out when it allows (policy latest)

    @classmethod
    def from_dict(cls, d: dict) -> "FleetConfig":
        return config_from_dict(cls, d, "fleet config")   # nested transport/compression/auth objects too

    def __post_init__(self):
        if self.budget_policy not in ("drop", "delay", "latest"):
            raise ValueError(f"budget_policy must be drop, delay or latest, got {self.budget_policy!r}")
        if self.budget_policy == "latest" and self.compression.keyframe_every != 1:
            raise ValueError("budget_policy latest may drop any waiting message, so it needs keyframe_every = 1")
        for name in ("budget_bytes_per_s", "downlink_bytes_per_s"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 (null = unlimited), got {getattr(self, name)}")
        for name in ("burst_bytes", "max_message_bytes", "downlink_burst_bytes"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_delay_s", "fuse_every_s", "takeover_after_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def load(cls, path: str | Path) -> "FleetConfig":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read fleet config {path}: {e}") from None
        try:
            cfg = cls.from_dict(d)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
        if cfg.auth.key_dir is not None and not Path(cfg.auth.key_dir).is_absolute():   # beside the config
            cfg = replace(cfg, auth=replace(cfg.auth, key_dir=str(path.parent / cfg.auth.key_dir)))
        return cfg

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path


class FleetPublisher:
    """Robot side: encode each snapshot (keyframes/deltas), publish it under the budget, count every byte."""

    def __init__(self, cfg: FleetConfig, robot: str, session=None, state_dir: str | Path | None = None):
        """state_dir (the robot's run folder): where the last instance's epoch is kept, so a restart always
        starts a later instance, even when the robot's clock went backwards (the node's replay check)."""
        self.cfg, self.robot = cfg, robot
        key = snapshot_key(cfg.mission, robot)  # a bad robot id fails before any session is opened
        self.session = session if session is not None else open_session(cfg.transport, "robot")
        self._own_session = session is None
        try:
            self.pub = self.session.declare_publisher(key)
        except BaseException:
            self._close_session()
            raise
        self.encoder = Encoder(cfg.mission, cfg.compression)
        if state_dir is not None:
            self.encoder.epoch = next_epoch(Path(state_dir), self.encoder.epoch)
        keys = Keyring(cfg.auth) if cfg.auth.enabled else None   # missing keys fail here, before any traffic
        self.key = keys.require_robot(robot) if keys is not None else None
        self.node_key = keys.node_public() if keys is not None and cfg.team_topics else None   # verify only
        self.out = BudgetedPublisher(self._put, cfg.budget_bytes_per_s, cfg.burst_bytes, cfg.budget_policy,
                                     cfg.max_delay_s)
        self._team: TeamTopics | None = None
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
        """Keep the newest valid team topics (a bad or older message is counted and dropped)."""
        with self._team_lock:
            self.downlink["bytes"] += len(data)
            try:
                data = verify(data, self.node_key, self.cfg.auth.require) if self.cfg.auth.enabled \
                    else drop_tag(data, SIG_BYTES)
                team = decode_team(data, self.cfg.mission)
            except MessageError as e:
                self.downlink["rejected"] += 1
                log.warning("robot %s: team topics rejected (%s)", self.robot, e)
                return False
            if self._team is not None and team.round <= self._team.round:
                self.downlink["stale"] += 1
                return False
            self._team = team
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
        was_key_base = self.encoder.base_seq
        data = self.encoder.encode(snap)
        data = sign(data, self.key) if self.key is not None else data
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


def next_epoch(state_dir: Path, now_ms: int) -> int:
    """This instance's epoch: the clock, or one past the last instance's when the clock is behind it."""
    f = state_dir / "fleet_epoch"
    try:
        last = int(f.read_text().strip())
    except (OSError, ValueError):
        last = -1
    epoch = max(int(now_ms), last + 1)
    atomic_write(f, lambda p: p.write_text(f"{epoch}\n"))
    return epoch


def fleet_hook(config: str | Path | FleetConfig, robot_id: str, state_dir: str | Path | None = None) -> FleetPublisher:
    """What train/online.py calls for `--fleet CONFIG`: an object with on_snapshot(snapshot) and close()."""
    cfg = config if isinstance(config, FleetConfig) else FleetConfig.load(config)
    return FleetPublisher(cfg, robot_id, state_dir=state_dir)
