"""The fleet's key files and their life cycle (`shoal-keys`): add robots, rotate one robot's key, revoke one, rotate
the node's key pair — each touching only its own files, each file written whole or not at all.

Every file is written to a temp file created with its final mode (0600 for a secret: never readable by others, not
even for a moment) in the same folder, then moved over the old one (os.replace), so a node reading the folder sees
the old key or the new one, never half of one, and a rewritten key is 0600 whatever mode the old file had. The
node and the robots read a changed file at its next use (train/fleet/auth.py's Keyring): no restart.

shoal-keys --key-dir DIR --robots r00 r01 ...   # a key per robot that has none, and the node's pair if missing
shoal-keys --key-dir DIR --rotate r03           # a fresh key for r03 only (reinstates it if it was revoked)
shoal-keys --key-dir DIR --revoke r03           # r03 refused as `revoked`; its key file removed
shoal-keys --key-dir DIR --rotate-node          # a fresh node key pair; robots need the new node.pub
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import secrets
import sys
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from data.atomic_files import atomic_write, exclusive_lock
from train.fleet.auth import KEY_BYTES, key_path, node_key_paths, read_revoked, revoked_path

SECRET, PUBLIC = 0o600, 0o644
log = logging.getLogger("shoal.fleet")


def _write_file(path: Path, text: str, mode: int = SECRET) -> Path:
    """`text` to `path` atomically, the file created with `mode` (the umask may only narrow it) and on disk
    before it replaces the old one."""
    def write(tmp: Path) -> None:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    return atomic_write(path, write)


def _tighten(path: Path) -> bool:
    """A kept secret that others may read is made 0600 again; True if it was."""
    if path.stat().st_mode & 0o077:
        os.chmod(path, SECRET)
        return True
    return False


def revoked(key_dir: Path) -> frozenset[str]:
    p = revoked_path(key_dir)
    return read_revoked(p) if p.exists() else frozenset()


def _write_revoked(key_dir: Path, robots: frozenset[str]) -> Path:
    return _write_file(revoked_path(key_dir), "\n".join(["# robots whose messages the node refuses (shoal-keys "
                                                        "--revoke)", *sorted(robots)]), PUBLIC)


def _rotate_node(key_dir: str | Path) -> list[Path]:
    """A fresh node key pair; the robots' keys are untouched (each robot needs the new node.pub)."""
    priv, pub = node_key_paths(key_dir)
    k = Ed25519PrivateKey.generate()
    return [_write_file(priv, k.private_bytes_raw().hex()),
            _write_file(pub, k.public_key().public_bytes_raw().hex(), PUBLIC)]


def write_keys(key_dir: str | Path, robots: list[str]) -> list[Path]:
    """A fresh random key for each robot that has none, and the node's key pair if it has none; existing keys are
    kept (made 0600 again if others could read them). A revoked robot is refused: rotate it to reinstate it."""
    key_dir = Path(key_dir)
    paths = [key_path(key_dir, r) for r in dict.fromkeys(robots)]   # a bad id fails before anything is written
    back = sorted(revoked(key_dir) & set(robots))
    if back:
        raise ValueError(f"revoked: {', '.join(back)} (shoal-keys --rotate ID gives a revoked robot a fresh key "
                         "and reinstates it)")
    priv, _ = node_key_paths(key_dir)
    out = _rotate_node(key_dir) if not priv.exists() else []
    out += [_write_file(p, secrets.token_hex(KEY_BYTES)) for p in paths if not p.exists()]
    for p in [priv, *paths]:
        if _tighten(p):
            log.warning("%s was readable by others: now 0600 (the key may have leaked: rotate it)", p)
    return out


def rotate(key_dir: str | Path, robots: list[str]) -> list[Path]:
    """A fresh key for each of `robots`; other robots' keys and the node's pair are untouched. A revoked robot is
    taken off the list after its new key is written (a crash in between leaves it revoked)."""
    key_dir = Path(key_dir)
    paths = [key_path(key_dir, r) for r in dict.fromkeys(robots)]
    out = [_write_file(p, secrets.token_hex(KEY_BYTES)) for p in paths]
    with exclusive_lock(revoked_path(key_dir)):   # two operators at once lose neither change
        was = revoked(key_dir)
        if was & set(robots):
            out.append(_write_revoked(key_dir, was - set(robots)))
    return out


def revoke(key_dir: str | Path, robots: list[str]) -> list[Path]:
    """Put `robots` on the revocation list, then remove their key files (in this order: a crash in between
    leaves them revoked)."""
    key_dir = Path(key_dir)
    paths = [key_path(key_dir, r) for r in robots]   # a bad id fails before anything is written
    with exclusive_lock(revoked_path(key_dir)):
        out = [_write_revoked(key_dir, revoked(key_dir) | set(robots))]
    for p in paths:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="shoal-keys", description="Write fleet keys and rotate or revoke them (one action a call).")
    ap.add_argument("--key-dir", required=True, type=Path)
    act = ap.add_mutually_exclusive_group(required=True)
    act.add_argument("--robots", nargs="+", metavar="ID", help="a key for each robot that has none (and the "
                     "node's pair if missing); existing keys kept")
    act.add_argument("--rotate", nargs="+", metavar="ID", help="a fresh key for these robots only (a revoked one "
                     "is reinstated); copy each to its robot")
    act.add_argument("--revoke", nargs="+", metavar="ID", help="the node refuses these robots' messages "
                     "(`revoked`) from the next one on; their key files are removed")
    act.add_argument("--rotate-node", action="store_true", help="a fresh node key pair; copy node.pub to every "
                     "robot")
    a = ap.parse_args(argv)
    try:
        if a.robots:
            written, what = write_keys(a.key_dir, a.robots), "new keys (existing ones kept)"
        elif a.rotate:
            written, what = rotate(a.key_dir, a.rotate), f"rotated {', '.join(a.rotate)}"
        elif a.revoke:
            written, what = revoke(a.key_dir, a.revoke), f"revoked {', '.join(a.revoke)}"
        else:
            written, what = _rotate_node(a.key_dir), "the node's new key pair"
    except (ValueError, OSError) as e:
        ap.error(str(e))
    print(f"shoal-keys: {what}: {', '.join(str(p) for p in written) or 'nothing to write'}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
