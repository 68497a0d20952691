"""Fleet configuration: one JSON file shared by the robots and the fusion node."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from data.config_dicts import config_from_dict
from train.fleet.auth import AuthConfig
from train.fleet.compression import CompressionConfig
from train.fleet.framing import DEFAULT_MAX_BYTES, is_int
from train.fleet.limits import FleetLimits, is_number
from train.fleet.transport import TransportConfig


def mission_misfit(mission: dict, vocab_hash: str, cell_size: float, V: int) -> tuple[str, str] | None:
    """(reason, detail) if a snapshot of this vocabulary, cell size and V is not of the mission (`mission`:
    vocab_hash, vocab_size, cell_size, each None when unknown)."""
    if mission["vocab_hash"] is not None and vocab_hash != mission["vocab_hash"]:
        return "unknown_vocab", f"vocabulary {vocab_hash} is not {mission['vocab_hash']}"
    if mission["cell_size"] is not None and not math.isclose(cell_size, mission["cell_size"], rel_tol=1e-6):
        return "wrong_cell_size", f"cell size {cell_size} is not the mission's {mission['cell_size']}"
    if mission["vocab_size"] is not None and V != mission["vocab_size"]:
        return "wrong_vocab_size", f"V={V} words is not the mission's {mission['vocab_size']}"
    return None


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
    # the mission's parameters: every snapshot must match them (a signed node refuses to start without them; an
    # unsigned one learns what is unset from the first snapshot it accepts)
    vocab_hash: str | None = None             # the vocabulary's content hash (train/vocab.py prints it)
    vocab_size: int | None = None             # its V words
    cell_size: float | None = None            # metres (the robots' cells.cell_size)
    limits: FleetLimits = field(default_factory=FleetLimits)   # what one message may state (train/fleet/limits.py)
    fuse_every_s: float = 2.0                 # 0 = fuse on every accepted update
    fusion_method: str = "clear-corr-0.65"   # eval.methods.RECOMMENDED (train/ cannot import eval/)
    fusion: dict = field(default_factory=dict)  # eval.methods.FusionConfig fields; the node refuses unknown ones
    takeover_after_s: float = 5.0             # a second instance of a robot id is a duplicate unless the first
                                              # has been silent this long (then it is a restart and takes over)
    ground_truth: str | None = None           # npz with cell_ids, classes → the node reports AMI
    team_topics: bool = True                  # the node sends the team topics back after each fusion; robots
                                              # label their cells with them (docs/decisions/flowback.md)
    auth: AuthConfig = field(default_factory=AuthConfig)   # HMAC-signed messages (train/fleet/auth.py)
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
        self.check_mission_params()

    def check_mission_params(self) -> None:
        if self.vocab_hash is not None and not isinstance(self.vocab_hash, str):
            raise ValueError(f"vocab_hash must be a string or null, got {self.vocab_hash!r}")
        if self.vocab_size is not None and not (is_int(self.vocab_size) and self.vocab_size > 0):
            raise ValueError(f"vocab_size must be a positive integer or null, got {self.vocab_size!r}")
        if self.cell_size is not None:
            if not (is_number(self.cell_size) and self.cell_size > 0):
                raise ValueError(f"cell_size must be a positive number or null, got {self.cell_size!r}")
            object.__setattr__(self, "cell_size", float(self.cell_size))

    @property
    def mission_params(self) -> dict:
        return {"vocab_hash": self.vocab_hash, "vocab_size": self.vocab_size, "cell_size": self.cell_size}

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

    def allowing_insecure(self) -> "FleetConfig":
        """--insecure: a config that names no keys runs unsigned (as "auth": {"mode": "none"}); keys it names stay."""
        return self if self.auth.key_dir is not None else replace(self, auth=replace(self.auth, mode="none"))

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path
