"""A fusion node facing every bomb of tests/fleet_bombs.py (not a test itself):

    python tests/fleet_bomb_proc.py OUT_DIR EXTRA_MIB

A signed node with one honest robot (r01) accepted; then its address space is capped at what it holds plus
EXTRA_MIB, and each bomb from a stolen r00 key goes through `receive`. One JSON line per message: its reason,
CPU seconds, the process's peak RSS, and whether the node's maps (its newest snapshots and its cache) changed.
Last, the largest message within every limit, which must be accepted.
"""
import hashlib
import json
import resource
import sys
import time
from pathlib import Path

from eval.node.node import FusionNode
from fleet_bombs import at_limits, bombs
from fleet_helpers import MISSION, make_snapshot, simple_fuse
from train.fleet.auth import AuthConfig, Keyring, sign
from train.fleet.config import FleetConfig
from train.fleet.keyfiles import write_keys
from train.fleet.messages import Encoder
from train.fleet.transport import snapshot_key


def maps(node: FusionNode) -> dict:
    """What a bomb must not change: the snapshots held and every cache file."""
    files = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted((node.out / "cache").iterdir())}
    return {"latest": {r: id(s) for r, s in node.latest.items()}, "cache": files}


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM): unlike getrusage's ru_maxrss, which Linux carries over execve, it
    does not count the parent's (a pytest process that has loaded the whole suite) from before the exec."""
    return int(Path("/proc/self/status").read_text().split("VmHWM:")[1].split()[0]) / 1024


def main():
    out, extra_mib = Path(sys.argv[1]), int(sys.argv[2])
    write_keys(out / "keys", ["r00", "r01"])
    ring = Keyring(AuthConfig(str(out / "keys")))
    cfg = FleetConfig(mission="m", fuse_every_s=1e9, team_topics=False, auth=AuthConfig(str(out / "keys")), **MISSION)
    node = FusionNode(cfg, out / "node", fuse_fn=simple_fuse)
    honest = sign(Encoder("m").encode(make_snapshot("r01", seed=1)), ring.require_robot("r01"))
    assert node.receive(snapshot_key("m", "r01"), honest).accepted
    messages = bombs(ring.require_robot("r00"))
    limit = at_limits(ring.require_robot("r00"))
    vm = int(Path("/proc/self/status").read_text().split("VmSize:")[1].split()[0]) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (vm + (extra_mib << 20),) * 2)   # a larger allocation fails loudly
    before = maps(node)
    for name, (payload, want) in [*messages.items(), ("at the limits", (limit, "accepted"))]:
        c0 = time.process_time()
        v = node.receive(snapshot_key("m", "r00"), payload)
        cpu = time.process_time() - c0
        print(json.dumps({"message": name, "bytes": len(payload), "want": want, "got": v.reason, "cpu_s": cpu,
                          "rss_mb": peak_rss_mb(),
                          "maps_unchanged": maps(node) == before, "detail": v.detail[:120]}), flush=True)


if __name__ == "__main__":
    main()
