"""Shared helpers for the fleet tests: tiny synthetic snapshots, free loopback ports, a key folder, the node's maps."""
from __future__ import annotations

import socket

import numpy as np

from models.cells import cell_centres, pack_cells
from train.fleet.auth import AuthConfig
from train.fleet.keyfiles import write_keys
from train.snapshot import LocalMap, Snapshot, TopicDescriptor


UNSIGNED = AuthConfig(mode="none")   # a test fleet without keys says so (a fleet never runs unsigned by default)
MISSION = {"vocab_hash": "vocab-A", "vocab_size": 200, "cell_size": 0.8}   # make_snapshot's, for signed nodes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_snapshot(robot="r00", frame_index=10, M=60, K=6, V=200, seed=0, vocab="vocab-A", grow=0) -> Snapshot:
    """A robot's snapshot: cells along a strip (later frames add `grow` cells), K peaked topics over V words."""
    rng = np.random.default_rng(seed)
    n = M + grow
    keys = np.stack([np.arange(n), np.full(n, seed), np.zeros(n, int)], 1)
    ids = pack_cells(keys)
    tw = rng.gamma(0.3, 20.0, (K, V)).astype(np.float32)
    tw[np.arange(K), np.arange(K) * 7] += 500.0
    # per-cell values drawn for a fixed maximum and sliced, so a grown map keeps its old cells unchanged
    theta = rng.dirichlet(np.full(K, 0.2), 1000)[:n].astype(np.float32)
    totals = rng.uniform(5, 50, 1000)[:n].astype(np.float32)
    lm = LocalMap(ids, cell_centres(ids, 0.8).astype(np.float32), totals, theta)
    return Snapshot(robot, frame_index, float(frame_index), vocab, 0.8, TopicDescriptor(tw, tw.sum(1)), lm)


class FakePublisher:
    def __init__(self):
        self.sent = []

    def put(self, data):
        self.sent.append(bytes(data))

    def undeclare(self):
        pass


class FakeSession:
    """A transport session stand-in: what a publisher puts is kept in `pub.sent`."""

    def __init__(self):
        self.pub = FakePublisher()

    def declare_publisher(self, key):
        return self.pub

    def declare_subscriber(self, key, cb):
        return FakePublisher()

    def close(self):
        pass


def simple_fuse(snaps, method):
    """Deterministic stand-in fusion for node-logic tests: global label = local argmax, robots concatenated."""
    from types import SimpleNamespace
    cat = lambda f: np.concatenate([f(s) for s in snaps])  # noqa: E731
    return SimpleNamespace(cell_ids=cat(lambda s: s.local_map.cell_ids), coords=cat(lambda s: s.local_map.coords),
                           labels=cat(lambda s: s.local_map.labels()),
                           robot=cat(lambda s: np.full(len(s.local_map.cell_ids), snaps.index(s))),
                           weights=cat(lambda s: s.local_map.word_totals), robots=[s.robot for s in snaps],
                           method=method)


ROBOTS = ["r00", "r01", "r02"]


class Clock:
    """A node's clock the test moves by hand."""
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def robot_keys(tmp_path, robots=ROBOTS) -> str:
    """A key folder for `robots` (and the node's pair) under tmp_path."""
    write_keys(tmp_path / "keys", robots)
    return str(tmp_path / "keys")


def held(node) -> dict:
    """The node's maps: each robot's newest frame, descriptor and cells, and the bytes of every cache file."""
    snaps = {r: (s.frame_index, s.descriptor.topic_word.copy(), s.local_map.cell_ids.copy())
             for r, s in node.latest.items()}
    return {"snaps": snaps, "cache": {f.name: f.read_bytes() for f in sorted((node.out / "cache").iterdir())}}


def same(a: dict, b: dict) -> bool:
    return a["cache"] == b["cache"] and a["snaps"].keys() == b["snaps"].keys() and all(
        x[0] == y[0] and np.array_equal(x[1], y[1]) and np.array_equal(x[2], y[2])
        for x, y in zip(a["snaps"].values(), b["snaps"].values()))
