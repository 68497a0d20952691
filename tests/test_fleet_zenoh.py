"""Real Zenoh on loopback (peer mode, multicast scouting off, explicit tcp/127.0.0.1 endpoints, free ports)."""
import json
import threading
import time
from collections import Counter

import numpy as np
import pytest

from eval.node.node import run_node
from fleet_helpers import UNSIGNED, free_port, make_snapshot, simple_fuse
from train.fleet.config import FleetConfig
from train.fleet.publisher import FleetPublisher
from train.fleet.compression import CompressionConfig
from train.fleet.transport import BudgetedPublisher, TokenBucket, TransportConfig, fleet_key, open_session

pytestmark = pytest.mark.slow   # end to end: `pytest -m 'not slow'` skips it while iterating


def loopback_cfg(**kw) -> FleetConfig:
    port = free_port()
    return FleetConfig(mission="t", transport=TransportConfig(listen=[f"tcp/127.0.0.1:{port}"]), auth=UNSIGNED, **kw)


def wait_until(cond, timeout=10.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def test_token_bucket_drop_and_delay_are_counted():
    clock = {"t": 0.0}
    now = lambda: clock["t"]  # noqa: E731
    sent = []
    pub = BudgetedPublisher(sent.append, rate=1000, burst=1000, policy="drop", clock=now)
    assert pub.publish(b"x" * 800) and not pub.publish(b"x" * 800)  # 200 tokens left
    clock["t"] = 1.0
    assert pub.publish(b"x" * 800)
    slept = []
    dpub = BudgetedPublisher(sent.append, rate=1000, burst=1000, policy="delay", max_delay_s=1.0, clock=now,
                             sleep=lambda s: (slept.append(s), clock.__setitem__("t", clock["t"] + s)))
    assert dpub.publish(b"x" * 1000) and dpub.publish(b"x" * 500)
    assert slept == [pytest.approx(0.5)] and dpub.stats.delayed == 1
    assert dpub.publish(b"x" * 5000)  # larger than the burst: waits for a full bucket (1 s), then goes in debt
    assert slept[-1] == pytest.approx(1.0)
    assert not dpub.publish(b"x" * 100)  # the debt (4 s) exceeds max_delay_s: dropped, counted
    assert (dpub.stats.delayed, dpub.stats.dropped) == (2, 1)
    assert (pub.stats.sent, pub.stats.dropped, pub.stats.bytes_sent) == (2, 1, 1600)
    assert TokenBucket(10, 10, now).wait_time(20) == 0.0  # a full bucket lets an oversize message go


def test_pub_sub_roundtrip_over_loopback():
    cfg = loopback_cfg(compression=CompressionConfig(dtype="float16", top_words=20))
    node_session = open_session(cfg.transport, "node")
    got = []
    sub = node_session.declare_subscriber(fleet_key("t"), lambda s: got.append((str(s.key_expr),
                                                                              s.payload.to_bytes())))
    pub = FleetPublisher(cfg, "r00")
    try:
        snap = make_snapshot("r00", frame_index=3)
        assert wait_until(lambda: (pub.on_snapshot(snap), bool(got))[1], timeout=10)
        key, payload = got[0]
        assert key == "shoal/t/robot/r00/snapshot"
        assert len(payload) == pub.out.stats.sizes[0]
    finally:
        pub.close()
        sub.undeclare()
        node_session.close()


def test_node_over_zenoh_then_restart_recovers_same_map(tmp_path):
    cfg = loopback_cfg(fuse_every_s=0.2)
    out = tmp_path / "node"

    def start_node():
        stop = threading.Event()
        res = {}
        th = threading.Thread(target=lambda: res.setdefault("node", run_node(
            cfg, out, duration_s=30, fuse_fn=simple_fuse, stop=stop, ready_file=tmp_path / "ready")))
        th.start()
        assert wait_until(lambda: (tmp_path / "ready").exists())
        return stop, th, res

    stop, th, res = start_node()
    pubs = [FleetPublisher(cfg, f"r{i:02d}") for i in range(2)]
    try:
        for f in (1, 2, 3):
            for i, p in enumerate(pubs):
                p.on_snapshot(make_snapshot(p.robot, frame_index=f, seed=i, grow=f))
            time.sleep(0.15)
        assert wait_until(lambda: (out / "report.json").exists())
        # keep publishing the last frame until a fusion holds it for both robots (the first messages may be
        # lost while the link comes up; that is the fault model)
        def both_at_3():
            for i, p in enumerate(pubs):
                p.on_snapshot(make_snapshot(p.robot, frame_index=3, seed=i, grow=3))
            rep = json.loads((out / "report.json").read_text())
            return (rep.get("last_fusion") or {}).get("frames") == {"r00": 3, "r01": 3}
        assert wait_until(both_at_3)
    finally:
        stop.set()
        th.join(timeout=15)
    first = np.load(out / "fused.npz")
    ids, labels = first["cell_ids"].copy(), first["labels"].copy()
    node1 = res["node"]
    assert node1.counters["accepted"] >= 2 and set(node1.latest) == {"r00", "r01"}
    (tmp_path / "ready").unlink()
    stop, th, res = start_node()  # restart: nothing new is published, the cache alone rebuilds the map
    time.sleep(0.5)
    stop.set()
    th.join(timeout=15)
    for p in pubs:
        p.close()
    second = np.load(out / "fused.npz")
    np.testing.assert_array_equal(second["cell_ids"], ids)
    np.testing.assert_array_equal(second["labels"], labels)
    assert {r: s.frame_index for r, s in res["node"].latest.items()} == {"r00": 3, "r01": 3}


@pytest.mark.parametrize("budget", [0, -5])
def test_non_positive_budget_is_rejected_at_config_load(tmp_path, budget):
    path = tmp_path / "fleet.json"
    path.write_text(json.dumps({"budget_bytes_per_s": budget}))
    with pytest.raises(ValueError, match="budget_bytes_per_s must be > 0"):
        FleetConfig.load(path)
    path.write_text(json.dumps({"budget_bytes_per_s": None}))
    assert FleetConfig.load(path).budget_bytes_per_s is None  # null = unlimited
    assert BudgetedPublisher(lambda p: None, None, 1).bucket is None


class FailingSession:
    """A session whose declarations fail: whoever opened it must still close it."""

    def __init__(self):
        self.closed = False

    def declare_publisher(self, key, *callback):
        raise RuntimeError("declare failed")

    declare_subscriber = declare_publisher

    def close(self):
        self.closed = True


def test_failed_declare_still_closes_sessions_and_restores_signals(tmp_path, monkeypatch):
    import signal
    import eval.node.node as node
    import train.fleet.publisher as publisher
    sessions = []
    fake_open = lambda cfg, role: sessions.append(FailingSession()) or sessions[-1]  # noqa: E731
    monkeypatch.setattr(publisher, "open_session", fake_open)
    monkeypatch.setattr(node, "open_session", fake_open)
    with pytest.raises(RuntimeError):
        FleetPublisher(loopback_cfg(), "r00")
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(RuntimeError):
        run_node(loopback_cfg(), tmp_path / "node", duration_s=1, fuse_fn=simple_fuse)
    assert [s.closed for s in sessions] == [True, True]
    assert signal.getsignal(signal.SIGTERM) is handler
    assert (tmp_path / "node" / "report.json").exists()


# A second robot process claiming a live robot id: torch-free (zenoh + train.fleet.transport only), it puts the bytes it
# is handed once the node's subscriber matches, then holds its session open until the test closes its stdin.
DUPLICATE_PROC = """
import sys, time
from pathlib import Path
from train.fleet.transport import TransportConfig, open_session
listen, key, payload = sys.argv[1:4]
session = open_session(TransportConfig(listen=[listen]), "robot")
pub = session.declare_publisher(key)
t_end = time.monotonic() + 10
while not pub.matching_status.matching:
    if time.monotonic() > t_end:
        sys.exit(3)
    time.sleep(0.02)
pub.put(Path(payload).read_bytes())
sys.stdin.read()
pub.undeclare()
session.close()
"""


def test_every_fault_over_loopback_is_counted_and_the_fleet_goes_on(tmp_path, monkeypatch, caplog):
    """Drop, duplicate, reorder, then every bad message (truncated, oversized, wrong schema, unknown vocabulary,
    NaN descriptor, the same robot id from a second process) over real Zenoh into run_node."""
    import subprocess
    import sys
    from pathlib import Path

    import eval.node.node as node
    from eval.node.node import REJECT_REASONS, FusionNode
    from train.fleet.messages import Encoder, encode_snapshot
    from train.fleet.framing import pack_message, unpack_message
    from train.fleet.transport import snapshot_key

    nodes = []

    class RecordedNode(FusionNode):  # the real node; the test only keeps a handle to poll its counters
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            nodes.append(self)

    monkeypatch.setattr(node, "FusionNode", RecordedNode)
    cfg = loopback_cfg(fuse_every_s=0.1, max_message_bytes=40_000, takeover_after_s=60)
    out, key = tmp_path / "node", snapshot_key("t", "r00")
    stop = threading.Event()
    th = threading.Thread(target=run_node, kwargs=dict(cfg=cfg, out=out, duration_s=60, fuse_fn=simple_fuse,
                                                       stop=stop, ready_file=tmp_path / "ready"))
    th.start()
    session = open_session(cfg.transport, "robot")
    pub = session.declare_publisher(key)
    proc = None
    expected = Counter()

    def send(put, payload, reason):
        """Put one message, wait until the node has filed it under `reason`."""
        expected[reason] += 1
        put(payload)
        assert wait_until(lambda: node.counters[reason] == expected[reason]), \
            f"expected another {reason!r}, node counted {dict(node.counters)}"

    try:
        assert wait_until(lambda: (tmp_path / "ready").exists() and nodes)
        node = nodes[0]
        assert wait_until(lambda: pub.matching_status.matching)  # the route exists: nothing is lost to link-up
        enc = Encoder("t")
        msgs = {f: enc.encode(make_snapshot("r00", frame_index=f)) for f in (10, 20, 30, 40)}
        held = []
        for f, reason in [(20, "accepted"), (20, "stale"), (40, "accepted"), (10, "stale"), (40, "stale")]:
            send(pub.put, msgs[f], reason)  # frame 30 is dropped, 20 and 40 duplicated, 10 arrives late
            held.append(node.latest["r00"].frame_index)
        assert held == [20, 20, 40, 40, 40]

        good = msgs[40]
        h, arrays = unpack_message(good)
        nan_snap = make_snapshot("r00", frame_index=70)
        nan_snap.descriptor.topic_word[0, 0] = np.nan
        bad = {"truncated": good[: len(good) // 2],
               "oversized": good + b"\0" * cfg.max_message_bytes,
               "wrong_schema": pack_message(dict(h, snapshot_schema="shoal-snapshot/0"), arrays),
               "unknown_vocab": Encoder("t", instance=enc.instance).encode(
                   make_snapshot("r00", frame_index=60, vocab="vocab-B")),
               "non_finite": encode_snapshot(nan_snap, "t", enc.instance, 99, cfg.compression)}  # skips validate
        for reason, payload in bad.items():
            send((lambda p: session.put(key, p)) if reason == "truncated" else pub.put,  # bare session.put too
                 payload, reason)
        # the same robot id from a second process (another Zenoh session, another instance, a newer frame)
        dup = tmp_path / "dup.bin"
        dup.write_bytes(Encoder("t").encode(make_snapshot("r00", frame_index=80, seed=5)))
        proc = subprocess.Popen([sys.executable, "-c", DUPLICATE_PROC, cfg.transport.listen[0], key, str(dup)],
                                cwd=Path(__file__).resolve().parents[1], stdin=subprocess.PIPE)
        send(lambda payload: None, None, "duplicate_robot")
        for reason in (*bad, "duplicate_robot"):
            assert f"rejected message on {key}: {reason}" in caplog.text
        # the fleet goes on: the live r00 instance still speaks, and another robot is accepted and fused
        send(pub.put, enc.encode(make_snapshot("r00", frame_index=50)), "accepted")
        r01 = FleetPublisher(cfg, "r01")
        try:
            assert wait_until(lambda: r01.pub.matching_status.matching)
            send(lambda p: r01.on_snapshot(make_snapshot("r01", frame_index=5, seed=1)), None, "accepted")
        finally:
            r01.close()
        assert {r: s.frame_index for r, s in node.latest.items()} == {"r00": 50, "r01": 5}
        assert wait_until(lambda: (out / "report.json").exists() and (json.loads(
            (out / "report.json").read_text()).get("last_fusion") or {}).get("frames") == {"r00": 50, "r01": 5})
    finally:
        if proc is not None:
            proc.communicate(timeout=10)
        stop.set()
        th.join(timeout=15)
        pub.undeclare()
        session.close()
    assert proc.returncode == 0
    report = json.loads((out / "report.json").read_text())
    assert report["counters"] == dict(expected)
    assert set(expected) - {"accepted", "stale"} <= set(REJECT_REASONS)
    assert list(np.load(out / "fused.npz")["robots"]) == ["r00", "r01"]


def test_latest_policy_sends_the_newest_waiting_message_when_the_budget_allows():
    sent = []
    pub = BudgetedPublisher(sent.append, rate=2000, burst=1000, policy="latest", max_delay_s=5.0)
    first, second, third = b"a" * 800, b"b" * 800, b"c" * 800
    assert pub.publish(first)
    assert wait_until(lambda: sent == [first], timeout=2)
    assert pub.publish(second) and pub.publish(third)   # the bucket holds ~200 bytes: second waits, third replaces it
    pub.close()                                          # flushes: third goes out after ~0.3 s
    assert sent == [first, third] and (pub.stats.sent, pub.stats.dropped) == (2, 1)
    with pytest.raises(ValueError, match="keyframe_every = 1"):
        FleetConfig(budget_policy="latest", budget_bytes_per_s=100, compression=CompressionConfig(keyframe_every=5))


def test_latest_sender_survives_a_failed_put_and_refuses_after_close():
    sent, calls = [], []

    def flaky(p):
        calls.append(p)
        if len(calls) == 1:
            raise RuntimeError("link down")
        sent.append(p)
    pub = BudgetedPublisher(flaky, rate=1e6, burst=1e6, policy="latest", max_delay_s=2.0)
    assert pub.publish(b"a")
    assert wait_until(lambda: len(calls) == 1, timeout=2)
    assert pub.publish(b"b")
    assert wait_until(lambda: sent == [b"b"], timeout=2)
    pub.close()
    assert not pub.publish(b"c") and pub.stats.dropped == 2 and pub.stats.sent == 1
