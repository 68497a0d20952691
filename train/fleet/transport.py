"""Zenoh transport: sessions from a config, shoal key expressions, a bandwidth-budgeted publisher.

Tests run peer mode on loopback with multicast scouting off and explicit tcp/127.0.0.1:PORT endpoints, so no
packet leaves the machine; a real network only changes the endpoint strings in the fleet config.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import zenoh

from data.config_dicts import config_from_dict

log = logging.getLogger("shoal.transport")


@dataclass(frozen=True)
class TransportConfig:
    """`listen` endpoints are opened by the fusion node, robots `connect` to them (default: the same list)."""
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] | None = None
    multicast_scouting: bool = False
    # further Zenoh settings, path → value, e.g. TLS/mTLS for real networks (endpoints "tls/host:port"):
    # {"transport/link/tls/root_ca_certificate": "ca.pem", "transport/link/tls/enable_mtls": true,
    #  "transport/link/tls/connect_certificate": "robot.pem", "transport/link/tls/connect_private_key": "robot.key"}
    zenoh: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"transport mode must be peer, client or router, got {self.mode!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "TransportConfig":
        return config_from_dict(cls, d, "transport")


def _zenoh_config(cfg: TransportConfig, role: str) -> zenoh.Config:
    """role 'node' listens on cfg.listen; role 'robot' listens nowhere and connects to cfg.connect or cfg.listen."""
    if role not in ("node", "robot"):
        raise ValueError(f"role must be node or robot, got {role!r}")
    z = zenoh.Config()
    z.insert_json5("mode", json.dumps(cfg.mode))
    z.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    listen = cfg.listen if role == "node" else []
    connect = [] if role == "node" else (cfg.connect if cfg.connect is not None else cfg.listen)
    z.insert_json5("listen/endpoints", json.dumps(listen))
    z.insert_json5("connect/endpoints", json.dumps(connect))
    for path, value in cfg.zenoh.items():
        try:
            z.insert_json5(path, json.dumps(value))
        except Exception as e:   # zenoh's own error names the bad path or value
            raise ValueError(f"transport zenoh setting {path!r}: {e}") from None
    return z


def open_session(cfg: TransportConfig, role: str) -> zenoh.Session:
    return zenoh.open(_zenoh_config(cfg, role))


def snapshot_key(mission: str, robot: str) -> str:
    for part, what in ((mission, "mission"), (robot, "robot id")):
        if not part or any(c in part for c in "/*$?#"):
            raise ValueError(f"{what} {part!r} cannot be used in a key expression")
    return f"shoal/{mission}/robot/{robot}/snapshot"


def fleet_key(mission: str) -> str:
    return f"shoal/{mission}/robot/*/snapshot"


def team_key(mission: str) -> str:
    """Where the fusion node publishes the team topics (the downlink every robot subscribes to)."""
    snapshot_key(mission, "node")   # the same checks of the mission name
    return f"shoal/{mission}/team/topics"


def robot_from_key(key: str) -> str | None:
    parts = str(key).split("/")
    return parts[3] if len(parts) == 5 and parts[0] == "shoal" and parts[2] == "robot" else None


class TokenBucket:
    """`rate` bytes/s refill up to `burst` bytes. A message larger than the burst may go when the bucket is full
    (the debt is paid back by waiting), so the long-run rate stays at `rate` and large keyframes are not banned."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic):
        if rate <= 0 or burst <= 0:
            raise ValueError(f"token bucket needs positive rate and burst, got {rate}, {burst}")
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self.tokens, self.last = float(burst), clock()

    def _refill(self) -> None:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now

    def wait_time(self, n: int) -> float:
        """Seconds until `n` bytes may be sent (0 = now)."""
        self._refill()
        need = min(float(n), self.burst)
        return max(0.0, (need - self.tokens) / self.rate)

    def consume(self, n: int) -> None:
        self._refill()
        self.tokens -= n


@dataclass
class _PublishStats:
    sent: int = 0
    dropped: int = 0
    delayed: int = 0
    bytes_sent: int = 0
    delay_s: float = 0.0
    sizes: list[int] = field(default_factory=list)


class BudgetedPublisher:
    """Publishes payloads under a bytes/s budget. policy 'drop': skip what does not fit now; 'delay': wait up to
    max_delay_s for tokens, then drop; 'latest': keep only the newest payload waiting for tokens (an older one
    still waiting is dropped) and send it from a background thread as soon as the budget allows — what a slow
    acoustic link wants: the newest map goes out, none is stale on arrival; close() waits up to max_delay_s for it.
    Every outcome is counted; rate=None means no budget."""

    def __init__(self, put: Callable[[bytes], None], rate: float | None, burst: float, policy: str = "drop",
                 max_delay_s: float = 2.0, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if policy not in ("drop", "delay", "latest"):
            raise ValueError(f"budget policy must be drop, delay or latest, got {policy!r}")
        self.put, self.policy, self.max_delay_s, self.sleep = put, policy, max_delay_s, sleep
        self.bucket = TokenBucket(rate, burst, clock) if rate is not None else None  # rate <= 0 raises there
        self.stats = _PublishStats()
        self._pending: bytes | None = None
        self._cv = threading.Condition()
        self._closed = False
        self._sender = None
        if policy == "latest" and self.bucket is not None:
            self._sender = threading.Thread(target=self._send_latest, name="budgeted-sender", daemon=True)
            self._sender.start()

    def publish(self, payload: bytes) -> bool:
        """True when sent (or, policy 'latest', queued to be sent); False when dropped."""
        n = len(payload)
        if self._sender is not None:
            with self._cv:
                if self._closed:
                    self.stats.dropped += 1
                    return False
                if self._pending is not None:
                    self.stats.dropped += 1
                    log.info("budget: a newer message replaces a waiting %d-byte one", len(self._pending))
                self._pending = payload
                self._cv.notify_all()
            return True
        if self.bucket is not None:
            wait = self.bucket.wait_time(n)
            if wait > 0 and (self.policy == "drop" or wait > self.max_delay_s):
                self.stats.dropped += 1
                log.info("budget: dropped a %d-byte message (would wait %.2fs)", n, wait)
                return False
            if wait > 0:
                self.stats.delayed += 1
                self.stats.delay_s += wait
                self.sleep(wait)
            self.bucket.consume(n)
        self._put_counted(payload)
        return True

    def _put_counted(self, payload: bytes) -> None:
        self.put(payload)
        self.stats.sent += 1
        self.stats.bytes_sent += len(payload)
        self.stats.sizes.append(len(payload))

    def _send_latest(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                if self._pending is None:
                    return
                wait = self.bucket.wait_time(len(self._pending))
                if wait > 0:
                    self._cv.wait(timeout=wait)   # a newer payload may take its place meanwhile
                    continue
                payload, self._pending = self._pending, None
                self.bucket.consume(len(payload))
                self._cv.notify_all()
            try:
                self._put_counted(payload)
            except Exception:   # one failed put must not end the sender (later snapshots would vanish)
                log.exception("budget: sending a %d-byte message failed; dropped", len(payload))
                self.stats.dropped += 1

    def close(self) -> None:
        """Policy 'latest': wait up to max_delay_s for the waiting payload to go out (then drop it, counted)."""
        if self._sender is None:
            return
        t_end = time.monotonic() + self.max_delay_s
        with self._cv:
            while self._pending is not None and time.monotonic() < t_end:
                self._cv.wait(timeout=min(0.1, max(0.0, t_end - time.monotonic())))
            if self._pending is not None:
                self.stats.dropped += 1
                self._pending = None
            self._closed = True
            self._cv.notify_all()
        self._sender.join(timeout=10)
