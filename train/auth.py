"""Message authentication: HMAC-SHA256 (standard library `hmac`) with one secret key per robot and one for the
fusion node's downlink.

A signed message is the framed message (train/messages.py) with the `signed` flag set in its prefix, followed by
a 32-byte tag over everything before it (prefix, header, body), so no byte can change unnoticed. The node picks
the key by the robot id of the Zenoh key expression the message came on, before parsing anything else, so a
robot id is bound to its key: a message for robot A verifies only with A's key, and the header must then name A.
Keys never travel: each lives in a file (`<key_dir>/robots/<id>.key`, `<key_dir>/node.key`: 64 hex digits) that
the fleet config's `auth.key_dir` names; a robot needs its own key and the node's, the node every robot's.

Replay protection lives in the node (eval/fuse.py): each robot's instance (its process start, `epoch` in the
header) and sequence number must move forward, and the node keeps them in its cache across restarts.

python train/auth.py --key-dir DIR --robots r00 r01 ...   # writes a fresh random key per robot and the node's
"""
from __future__ import annotations

import argparse
import hashlib
import hmac
import os
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from data.config_dicts import known_fields
from train.messages import FLAG_SIGNED, MAGIC, PREFIX, MessageError

TAG_BYTES = 32
KEY_BYTES = 32
ROBOT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
NODE = "node"


@dataclass(frozen=True)
class AuthConfig:
    key_dir: str | None = None   # None: nothing is signed and nothing is checked (trusted network only)
    require: bool = True         # with keys: an unsigned message is rejected (False: accepted, to migrate a fleet)

    @classmethod
    def from_dict(cls, d: dict) -> "AuthConfig":
        return cls(**known_fields(cls, d, "auth"))

    @property
    def enabled(self) -> bool:
        return self.key_dir is not None


def key_path(key_dir: str | Path, owner: str) -> Path:
    """Where `owner`'s key lives ('node' is the fusion node; robots sit in their own folder, so no robot id can
    name the node's key)."""
    if owner == NODE:
        return Path(key_dir) / "node.key"
    if not ROBOT_ID.match(owner):
        raise ValueError(f"robot id {owner!r} cannot name a key file (letters, digits, '_', '.', '-')")
    return Path(key_dir) / "robots" / f"{owner}.key"


def load_key(path: str | Path) -> bytes:
    try:
        key = bytes.fromhex(Path(path).read_text().strip())
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read key {path}: {e}") from None
    if len(key) < KEY_BYTES:
        raise ValueError(f"key {path} holds {len(key)} bytes; HMAC-SHA256 keys need {KEY_BYTES}")
    return key


class Keyring:
    """Keys by owner, read from `key_dir` on first use; `get` gives None for an owner without a key file."""

    def __init__(self, cfg: AuthConfig):
        self.cfg, self._keys = cfg, {}

    def get(self, owner: str) -> bytes | None:
        if owner not in self._keys:
            try:
                p = key_path(self.cfg.key_dir, owner)
            except ValueError:
                return None
            self._keys[owner] = load_key(p) if p.is_file() else None
        return self._keys[owner]

    def require(self, owner: str) -> bytes:
        """The key this process signs or verifies with: a clear error at start-up when it is missing."""
        key = self.get(owner)
        if key is None:
            raise ValueError(f"auth: no key for {owner!r} at {key_path(self.cfg.key_dir, owner)} "
                             f"(python train/auth.py --key-dir {self.cfg.key_dir} --robots ...)")
        return key


def tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def sign(data: bytes, key: bytes) -> bytes:
    """The framed message with its `signed` flag set and the tag appended."""
    magic, version, flags, hlen, blen, crc = PREFIX.unpack_from(data)
    body = PREFIX.pack(magic, version, flags | FLAG_SIGNED, hlen, blen, crc) + data[PREFIX.size:]
    return body + tag(key, body)


def is_signed(data: bytes) -> bool:
    return len(data) >= PREFIX.size and data[:4] == MAGIC and bool(PREFIX.unpack_from(data)[2] & FLAG_SIGNED)


def verify(data: bytes, key: bytes | None, require: bool = True) -> bytes:
    """The message without its tag once the tag checks out with `key`; MessageError `unsigned`, `unknown_key`
    (no key for the claimed sender) or `bad_signature` otherwise. A message that is not even framed is passed
    on for unpack_message to name what is wrong with it."""
    if len(data) < PREFIX.size or data[:4] != MAGIC:
        if require:
            raise MessageError("unsigned", "not a signed shoal message")
        return data
    if not is_signed(data):
        if require:
            raise MessageError("unsigned", "message carries no signature")
        return data
    if key is None:
        raise MessageError("unknown_key", "no key for this sender")
    if len(data) < PREFIX.size + TAG_BYTES or not hmac.compare_digest(data[-TAG_BYTES:], tag(key, data[:-TAG_BYTES])):
        raise MessageError("bad_signature", "HMAC-SHA256 tag does not match")
    return data[:-TAG_BYTES]


def drop_tag(data: bytes) -> bytes:
    """A process without keys reads a signed message by dropping its tag, unchecked."""
    return data[:-TAG_BYTES] if is_signed(data) else data


def write_keys(key_dir: str | Path, owners: list[str], overwrite: bool = False) -> list[Path]:
    """A fresh random key per owner (and the node's), readable by this user only; existing keys are kept."""
    out = []
    for owner in dict.fromkeys([NODE, *owners]):
        p = key_path(key_dir, owner)
        if p.exists() and not overwrite:
            continue
        p.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(KEY_BYTES) + "\n")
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
