"""Message authentication: HMAC-SHA256 (standard library `hmac`) with one secret key per robot for the uplink, and
an Ed25519 signature (`cryptography`) by the fusion node for the downlink.

A signed message is the framed message (train/fleet/messages.py) with the `signed` flag set in its prefix, followed by
a tag over everything before it (prefix, header, body), so no byte can change unnoticed. The node picks the key by
the robot id of the Zenoh key expression the message came on, before parsing anything else, so a robot id is bound
to its key: a message for robot A verifies only with A's key, and the header must then name A. The downlink is
signed with the node's private key and every robot holds only the public half, so a robot (or its stolen key) can
speak for itself and nobody else: it can neither sign team topics nor pass as another robot.
Keys never travel; they live in files under the fleet config's `auth.key_dir`: `robots/<id>.key` (64 hex digits,
shared by that robot and the node), `node.key` (the node's Ed25519 private key, hex) and `node.pub` (its public key).

Replay protection lives in the node (eval/node/serve.py): each robot's instance (its process start, `epoch` in the
header) and sequence number must move forward, and the node keeps them in its cache across restarts.

python train/fleet/auth.py --key-dir DIR --robots r00 r01 ...   # a fresh key per robot and the node's key pair
"""
from __future__ import annotations

import argparse
import hashlib
import hmac
import logging
import os
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from data.config_dicts import config_from_dict
from train.fleet.framing import FLAG_SIGNED, MAGIC, PREFIX, MessageError

TAG_BYTES = 32        # HMAC-SHA256 (uplink)
SIG_BYTES = 64        # Ed25519 (downlink)
KEY_BYTES = 32
ROBOT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
log = logging.getLogger("shoal.fleet")


@dataclass(frozen=True)
class AuthConfig:
    key_dir: str | None = None   # the keys shoal-keys wrote (relative to the fleet config)
    require: bool = True         # uplink only: False accepts unsigned snapshots too (to migrate a fleet); team
                                 # topics are always checked
    mode: str = "hmac"           # "hmac": every message signed and checked (needs key_dir); "none": nothing is
                                 # (a trusted network only; it must be asked for: a fleet without keys never starts)

    def __post_init__(self):
        if self.mode not in ("hmac", "none"):
            raise ValueError(f"auth mode must be hmac or none, got {self.mode!r}")
        if self.mode == "none" and self.key_dir is not None:
            raise ValueError("auth mode none signs nothing: drop its key_dir (or use mode hmac)")

    @classmethod
    def from_dict(cls, d: dict) -> "AuthConfig":
        return config_from_dict(cls, d, "auth")

    @property
    def enabled(self) -> bool:
        return self.mode == "hmac"


def check_keys(cfg: AuthConfig, who: str) -> None:
    """At the start of a node or robot: keys, or an explicit "auth": {"mode": "none"} (then a warning)."""
    if cfg.mode == "none":
        log.warning("%s: auth mode none: nothing is signed or checked, anyone on the network can speak for any "
                    "robot or the node (a trusted network only)", who)
    elif cfg.key_dir is None:
        raise ValueError(f"{who}: the fleet config names no keys: run `shoal-keys --key-dir keys --robots ...` and "
                         f'set "auth": {{"key_dir": "keys"}}, or say "auth": {{"mode": "none"}} (or --insecure) to '
                         "run unsigned on a trusted network")
    elif not cfg.require:
        log.warning("%s: auth.require false: unsigned snapshots are accepted (migrating a fleet only)", who)


def key_path(key_dir: str | Path, robot: str) -> Path:
    """Where robot `robot`'s key lives."""
    if not ROBOT_ID.match(robot):
        raise ValueError(f"robot id {robot!r} cannot name a key file (letters, digits, '_', '.', '-')")
    return Path(key_dir) / "robots" / f"{robot}.key"


def node_key_paths(key_dir: str | Path) -> tuple[Path, Path]:
    """(private, public) key files of the fusion node."""
    return Path(key_dir) / "node.key", Path(key_dir) / "node.pub"


def load_hex(path: str | Path, n: int = KEY_BYTES) -> bytes:
    try:
        key = bytes.fromhex(Path(path).read_text().strip())
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read key {path}: {e}") from None
    if len(key) < n:
        raise ValueError(f"key {path} holds {len(key)} bytes; it needs {n}")
    return key


class Keyring:
    """The keys under `key_dir`, read on first use. A robot key that is missing is looked up again next time (a
    robot added later needs no node restart), so only keys that exist are cached."""

    def __init__(self, cfg: AuthConfig):
        self.cfg, self._keys = cfg, {}

    def robot(self, robot: str) -> bytes | None:
        if robot not in self._keys:
            try:
                p = key_path(self.cfg.key_dir, robot)
            except ValueError:
                return None
            if not p.is_file():
                return None
            self._keys[robot] = load_hex(p)
        return self._keys[robot]

    def require_robot(self, robot: str) -> bytes:
        """The key this robot signs with: a clear error at start-up when it is missing."""
        key = self.robot(robot)
        if key is None:
            raise ValueError(f"auth: no key for robot {robot!r} at {key_path(self.cfg.key_dir, robot)} "
                             f"(python train/fleet/auth.py --key-dir {self.cfg.key_dir} --robots ...)")
        return key

    def node_private(self) -> Ed25519PrivateKey:
        return Ed25519PrivateKey.from_private_bytes(load_hex(node_key_paths(self.cfg.key_dir)[0])[:KEY_BYTES])

    def node_public(self) -> Ed25519PublicKey:
        return Ed25519PublicKey.from_public_bytes(load_hex(node_key_paths(self.cfg.key_dir)[1])[:KEY_BYTES])


def tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def sign(data: bytes, key: bytes | Ed25519PrivateKey) -> bytes:
    """The framed message with its `signed` flag set and the tag appended: HMAC-SHA256 with a robot's key (bytes),
    or an Ed25519 signature with the node's private key."""
    magic, version, flags, hlen, blen, crc = PREFIX.unpack_from(data)
    body = PREFIX.pack(magic, version, flags | FLAG_SIGNED, hlen, blen, crc) + data[PREFIX.size:]
    return body + (key.sign(body) if isinstance(key, Ed25519PrivateKey) else tag(key, body))


def is_signed(data: bytes) -> bool:
    return len(data) >= PREFIX.size and data[:4] == MAGIC and bool(PREFIX.unpack_from(data)[2] & FLAG_SIGNED)


def verify(data: bytes, key: bytes | Ed25519PublicKey | None, require: bool = True) -> bytes:
    """The message without its tag once the tag checks out with `key` (a robot's HMAC key, or the node's public
    key); MessageError `unsigned`, `unknown_key` (no key for the claimed sender) or `bad_signature` otherwise. A
    message that is not even framed is passed on for unpack_message to name what is wrong with it."""
    if not is_signed(data):
        if require:
            raise MessageError("unsigned", "message carries no signature")
        return data
    if key is None:
        raise MessageError("unknown_key", "no key for this sender")
    n = SIG_BYTES if isinstance(key, Ed25519PublicKey) else TAG_BYTES
    body, got = data[:-n], data[-n:]
    if len(data) < PREFIX.size + n:
        raise MessageError("bad_signature", "too short for its tag")
    if isinstance(key, Ed25519PublicKey):
        try:
            key.verify(got, body)
        except InvalidSignature:
            raise MessageError("bad_signature", "Ed25519 signature does not match") from None
    elif not hmac.compare_digest(got, tag(key, body)):
        raise MessageError("bad_signature", "HMAC-SHA256 tag does not match")
    return body


def drop_tag(data: bytes, n: int = TAG_BYTES) -> bytes:
    """A process without keys reads a signed message by dropping its (n-byte) tag, unchecked."""
    return data[:-n] if is_signed(data) else data


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text + "\n")


def write_keys(key_dir: str | Path, robots: list[str], overwrite: bool = False) -> list[Path]:
    """A fresh random key per robot and the node's key pair, readable by this user only; existing keys are kept."""
    out = []
    priv, pub = node_key_paths(key_dir)
    if overwrite or not priv.exists():
        k = Ed25519PrivateKey.generate()
        _write_private(priv, k.private_bytes_raw().hex())
        pub.write_text(k.public_key().public_bytes_raw().hex() + "\n")
        out += [priv, pub]
    for robot in dict.fromkeys(robots):
        p = key_path(key_dir, robot)
        if overwrite or not p.exists():
            _write_private(p, secrets.token_hex(KEY_BYTES))
            out.append(p)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write fleet keys: one per robot and the node's.")
    ap.add_argument("--key-dir", required=True, type=Path)
    ap.add_argument("--robots", nargs="+", required=True)
    ap.add_argument("--overwrite", action="store_true", help="replace existing keys (every holder needs the new one)")
    a = ap.parse_args(argv)
    try:
        written = write_keys(a.key_dir, a.robots, a.overwrite)
    except ValueError as e:
        ap.error(str(e))
    print(f"wrote {len(written)} keys under {a.key_dir} (existing ones kept)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
