"""Message authentication: HMAC-SHA256 (standard library `hmac`) with one secret key per robot for the uplink, and
an Ed25519 signature (`cryptography`) by the fusion node for the downlink.

A signed message is the framed message (train/fleet/messages.py) with the `signed` flag set in its prefix, followed by
a tag over everything before it (prefix, header, body), so no byte can change unnoticed. The node picks the key by
the robot id of the Zenoh key expression the message came on, before parsing anything else, so a robot id is bound
to its key: a message for robot A verifies only with A's key, and the header must then name A. The downlink is
signed with the node's private key and every robot holds only the public half, so a robot (or its stolen key) can
speak for itself and nobody else: it can neither sign team topics nor pass as another robot.
Keys never travel; they live in files under the fleet config's `auth.key_dir`: `robots/<id>.key` (64 hex digits,
shared by that robot and the node), `node.key` (the node's Ed25519 private key, hex), `node.pub` (its public key) and
`revoked` (the robots whose messages the node refuses). train/fleet/keyfiles.py (`shoal-keys`) writes them; the
Keyring here reads each again once it changed, so rotation and revocation need no restart.

Replay protection lives in the node (eval/node/admission.py): each robot's instance (its process start, `epoch` in
the header) and sequence number must move forward, and the node keeps them in its cache across restarts; a robot
keeps the newest team round it accepted in its run folder (train/fleet/publisher.py).
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from data.config_dicts import config_from_dict
from train.fleet.framing import FLAG_SIGNED, MAGIC, PREFIX, MessageError

TAG_BYTES = 32        # HMAC-SHA256 (uplink)
SIG_BYTES = 64        # Ed25519 (downlink)
KEY_BYTES = 32
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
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
    if not _ROBOT_ID.match(robot):
        raise ValueError(f"robot id {robot!r} cannot name a key file (letters, digits, '_', '.', '-')")
    return Path(key_dir) / "robots" / f"{robot}.key"


def node_key_paths(key_dir: str | Path) -> tuple[Path, Path]:
    """(private, public) key files of the fusion node."""
    return Path(key_dir) / "node.key", Path(key_dir) / "node.pub"


def _load_hex(path: str | Path, n: int = KEY_BYTES) -> bytes:
    try:
        key = bytes.fromhex(Path(path).read_text().strip())
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read key {path}: {e}") from None
    if len(key) < n:
        raise ValueError(f"key {path} holds {len(key)} bytes; it needs {n}")
    return key


def revoked_path(key_dir: str | Path) -> Path:
    """The revocation list: one robot id a line, read by the node on every message (shoal-keys --revoke)."""
    return Path(key_dir) / "revoked"


def read_revoked(path: str | Path) -> frozenset[str]:
    try:
        text = Path(path).read_text(errors="replace")
    except OSError as e:
        raise ValueError(f"cannot read the revocation list {path}: {e}") from None
    return frozenset(x.split("#")[0].strip() for x in text.splitlines()) - {""}


def _file_stamp(path: str) -> tuple | None:
    """What changes when a file is replaced (another inode) or edited in place (size, mtime, ctime); None if gone."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


_KEEP = object()    # _read's `missing`: a file that has gone keeps the value read before
_UNREAD = object()  # a stamp no file has: the next use reads the file again (forget)


class Keyring:
    """The keys under `key_dir`, each read again at its next use once its file changed (a stat per use, a few µs:
    a rotated, deleted or revoked key takes effect at the next message, with no restart and no watcher thread;
    forget(), on SIGHUP, re-reads them all). The node's view of a robot is what the files say now: a key file that
    has gone is an unknown key, a robot on the revocation list is revoked. A robot's own key and the node's pair
    keep the last key read when their file goes missing or cannot be read (logged), so a botched copy stops
    neither a robot nor the downlink. Only files that exist are cached: robot ids sprayed by an attacker add
    nothing."""

    def __init__(self, cfg: AuthConfig):
        self.cfg = cfg
        root = str(cfg.key_dir)   # string paths: pathlib would cost more than the stat on every message
        self._robots = os.path.join(root, "robots")
        self._revoked = str(revoked_path(root))
        self._node = tuple(map(str, node_key_paths(root)))
        self._files: dict[str, tuple] = {}   # path → (stamp, value)

    def _read(self, path: str, parse, missing):
        """parse(path), cached until the file's stamp changes; `missing` when the file is gone (KEEP: the last
        value); ValueError when it cannot be parsed (KEEP: the last value, if any)."""
        stamp = _file_stamp(path)
        hit = self._files.get(path)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        if stamp is None and missing is not _KEEP:
            self._files.pop(path, None)
            return missing
        try:
            value = parse(path)   # a file that has gone (KEEP): parse's error names it
        except ValueError as e:
            if missing is not _KEEP or hit is None:
                self._files.pop(path, None)
                raise
            log.warning("%s: keeping the key read before", e)
            value = hit[1]
        else:
            if hit is not None:
                log.info("auth: %s changed: read again", path)
        self._files[path] = (stamp, value)
        return value

    def forget(self) -> None:
        """Read every file again at its next use (SIGHUP: an edit that a file system's timestamps did not show)."""
        self._files = {p: (_UNREAD, v) for p, (_, v) in self._files.items()}

    def revoked(self, robot: str) -> bool:
        try:
            return robot in self._read(self._revoked, read_revoked, frozenset())
        except ValueError as e:   # an unreadable list refuses every robot rather than let a revoked one in
            log.error("%s: every robot refused until it can be read", e)
            return True

    def robot(self, robot: str) -> bytes | None:
        """The node's key for `robot` now: None when it has no key file (or one that cannot be read); MessageError
        `revoked` when it is on the revocation list."""
        if self.revoked(robot):
            raise MessageError("revoked", f"robot {robot} is on the revocation list")
        if not _ROBOT_ID.match(robot):
            return None
        try:
            return self._read(os.path.join(self._robots, f"{robot}.key"), _load_hex, None)
        except ValueError as e:
            log.warning("auth: %s", e)
            return None

    def require_robot(self, robot: str) -> bytes:
        """The key this robot signs with (re-read when its file changes): a clear error at start-up when missing."""
        p = key_path(self.cfg.key_dir, robot)
        try:
            return self._read(str(p), _load_hex, _KEEP)
        except ValueError:
            raise ValueError(f"auth: no key for robot {robot!r} at {p} "
                             f"(shoal-keys --key-dir {self.cfg.key_dir} --robots {robot})") from None

    def node_private(self) -> Ed25519PrivateKey:
        return self._read(self._node[0], lambda p: Ed25519PrivateKey.from_private_bytes(_load_hex(p)[:KEY_BYTES]),
                          _KEEP)

    def node_public(self) -> Ed25519PublicKey:
        return self._read(self._node[1], lambda p: Ed25519PublicKey.from_public_bytes(_load_hex(p)[:KEY_BYTES]), _KEEP)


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
