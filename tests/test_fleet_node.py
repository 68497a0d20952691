"""Fusion-node logic fed raw bytes (no transport): ordering faults, bad messages, restart from cache."""
import json
import time

import numpy as np
import pytest

from eval.node.node import FusionNode
from eval.fusion import fuse_snapshots
from fleet_helpers import UNSIGNED, make_snapshot, simple_fuse
from train.fleet.config import FleetConfig
from train.fleet.compression import CompressionConfig
from train.fleet.messages import Encoder, encode_snapshot
from train.fleet.framing import pack_message, unpack_message
from train.fleet.transport import snapshot_key


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def node_for(tmp_path, clock=None, fuse_fn=simple_fuse, **kw):
    cfg = FleetConfig(mission="m", fuse_every_s=0.0, auth=UNSIGNED, **kw)
    return FusionNode(cfg, tmp_path / "node", clock=clock or Clock(), fuse_fn=fuse_fn)


def key(robot):
    return snapshot_key("m", robot)


def test_drop_duplicate_reorder_keeps_newest_never_backwards(tmp_path):
    node = node_for(tmp_path)
    enc = Encoder("m")
    msgs = [enc.encode(make_snapshot("r00", frame_index=f)) for f in (10, 20, 30, 40)]
    arrivals = [msgs[1], msgs[1], msgs[3], msgs[0], msgs[3]]  # msgs[2] dropped, dups, reordered
    held = []
    for m in arrivals:
        node.receive(key("r00"), m)
        held.append(node.latest["r00"].frame_index)
    assert held == [20, 20, 40, 40, 40]
    assert node.counters["accepted"] == 2 and node.counters["stale"] == 3
    assert all(b <= a for b, a in zip(held, held[1:]))


def test_deltas_survive_lost_delta_and_reordering(tmp_path):
    node = node_for(tmp_path)
    enc = Encoder("m", CompressionConfig(keyframe_every=3))
    msgs = [enc.encode(make_snapshot("r00", frame_index=f, grow=f)) for f in range(1, 7)]  # K d d K d d
    for i in (0, 2, 3, 1, 5):  # delta 1 arrives late (stale), delta 4 lost
        node.receive(key("r00"), msgs[i])
    assert node.latest["r00"].frame_index == 6
    assert len(node.latest["r00"].local_map.cell_ids) == len(make_snapshot(grow=6).local_map.cell_ids)
    assert node.counters["missing_base"] == 0


def bad_messages(good: bytes, nan: bytes) -> dict:
    h, a = unpack_message(good)
    h2 = dict(h)
    h2["snapshot_schema"] = "shoal-snapshot/0"
    return {"truncated": good[: len(good) // 2], "oversized": good + b"\0" * 50_000,
            "wrong_schema": pack_message(h2, a), "non_finite": nan,
            "unknown_vocab": Encoder("m").encode(make_snapshot("r01", vocab="vocab-B"))}


def test_bad_messages_rejected_with_reason_and_fleet_goes_on(tmp_path, caplog):
    node = node_for(tmp_path, max_message_bytes=40_000)
    good = Encoder("m").encode(make_snapshot("r01", frame_index=5))
    assert node.receive(key("r01"), good).accepted  # fixes the mission vocabulary
    nan_snap = make_snapshot("r02")
    nan_snap.descriptor.topic_word[0, 0] = np.nan
    nan = encode_snapshot(nan_snap, "m", "inst", 0, CompressionConfig())  # bypasses the encoder's check
    bad = bad_messages(good, nan)
    for reason, payload in bad.items():
        robot = "r02" if reason == "non_finite" else "r01"
        v = node.receive(key(robot), payload)
        assert (v.accepted, v.reason) == (False, reason)
        assert reason in caplog.text
    assert node.receive(key("r03"), good).reason == "key_mismatch"
    # the fleet goes on: a newer good message is accepted and fused
    assert node.receive(key("r01"), Encoder("m").encode(make_snapshot("r01", frame_index=6))).reason \
        == "duplicate_robot"  # a second process claiming r01 while the first is live
    node.clock.t += node.cfg.takeover_after_s + 1  # the first instance went silent: a restart takes over
    assert node.receive(key("r01"), Encoder("m").encode(make_snapshot("r01", frame_index=7))).accepted
    assert node.fuse()["robots"] == 1
    for reason in bad:
        assert node.counters[reason] == 1
    assert node.counters["duplicate_robot"] == 1


def test_config_vocab_hash_fixes_vocabulary(tmp_path):
    node = node_for(tmp_path, vocab_hash="vocab-B")
    assert node.receive(key("r00"), Encoder("m").encode(make_snapshot("r00"))).reason == "unknown_vocab"
    assert node.receive(key("r00"), Encoder("m").encode(make_snapshot("r00", vocab="vocab-B"))).accepted


def test_node_restart_recovers_cache_and_same_fused_map(tmp_path):
    node = node_for(tmp_path, fuse_fn=fuse_snapshots)  # the real CLEAR fusion
    encs = {}
    for r in range(3):
        enc = encs[r] = Encoder("m", CompressionConfig(dtype="float16", top_words=30))
        for f in (1, 2):
            node.receive(key(f"r{r:02d}"), enc.encode(make_snapshot(f"r{r:02d}", frame_index=f, seed=r, grow=f)))
    first = node.fuse()
    before = np.load(tmp_path / "node" / "fused.npz")
    ids, labels = before["cell_ids"].copy(), before["labels"].copy()
    del node  # the node dies; a new one starts on the same folder
    node2 = node_for(tmp_path, fuse_fn=fuse_snapshots)
    assert {r: s.frame_index for r, s in node2.latest.items()} == {"r00": 2, "r01": 2, "r02": 2}
    second = node2.fuse()
    after = np.load(tmp_path / "node" / "fused.npz")
    np.testing.assert_array_equal(after["cell_ids"], ids)
    np.testing.assert_array_equal(after["labels"], labels)
    assert (first["cells"], first["frames"]) == (second["cells"], second["frames"])
    # the still-running robots keep their identity, and the node still never goes backwards
    assert node2.receive(key("r00"), encs[0].encode(make_snapshot("r00", frame_index=1))).reason == "stale"
    assert node2.receive(key("r01"), Encoder("m").encode(make_snapshot("r01", frame_index=9))).reason \
        == "duplicate_robot"
    assert node2.vocab_hash == "vocab-A"
    report = json.loads((tmp_path / "node" / "report.json").read_text())
    assert report["last_fusion"]["robots"] == 3


def test_bytes_per_robot_per_exchange_is_reported(tmp_path):
    node = node_for(tmp_path)
    enc = Encoder("m")
    msgs = [enc.encode(make_snapshot("r00", frame_index=f)) for f in (1, 2)]
    for m in msgs:
        node.receive(key("r00"), m)
    rep = node.report()["bytes_per_robot"]["r00"]
    assert rep["messages"] == 2 and rep["bytes_per_exchange"] == pytest.approx(np.mean([len(m) for m in msgs]))


def test_snapshots_that_cannot_be_fused_are_rejected_and_fleet_goes_on(tmp_path, caplog):
    node = node_for(tmp_path, fuse_fn=fuse_snapshots)  # the real fusion: one misfit would make it raise every time
    assert node.receive(key("r00"), Encoder("m").encode(make_snapshot("r00"))).accepted  # fixes 0.8 m, V=200
    other_cell = make_snapshot("r01", seed=1)
    other_cell.cell_size = 0.5
    no_topics = make_snapshot("r03", seed=3)
    no_topics.descriptor.topic_weights[:] = 0.0
    for robot, snap, reason in [("r01", other_cell, "wrong_cell_size"),
                                ("r02", make_snapshot("r02", seed=2, V=150), "wrong_vocab_size"),
                                ("r03", no_topics, "no_topics")]:
        v = node.receive(key(robot), Encoder("m").encode(snap))
        assert (v.accepted, v.reason) == (False, reason)
        assert reason in caplog.text and node.counters[reason] == 1
    assert node.receive(key("r04"), Encoder("m").encode(make_snapshot("r04", seed=4))).accepted
    assert sorted(node.latest) == ["r00", "r04"]
    assert node.fuse()["robots"] == 2 and node.counters["fusion_errors"] == 0
    node2 = node_for(tmp_path)  # the mission's cell size and V survive a node restart
    assert (node2.mission.cell_size, node2.mission.vocab_size) == (0.8, 200)
    assert node2.receive(key("r05"), Encoder("m").encode(make_snapshot("r05", V=150))).reason == "wrong_vocab_size"


def test_any_fusion_exception_is_counted_and_the_node_goes_on(tmp_path, caplog):
    calls = []

    def flaky_fuse(snaps, method):
        calls.append(len(snaps))
        if len(calls) == 1:
            raise IndexError("boom inside fusion")
        return simple_fuse(snaps, method)

    node = node_for(tmp_path, fuse_fn=flaky_fuse)
    enc = Encoder("m")
    assert node.receive(key("r00"), enc.encode(make_snapshot("r00", frame_index=1))).accepted
    assert node.maybe_fuse() is None and node.counters["fusion_errors"] == 1 and "boom inside fusion" in caplog.text
    assert node.maybe_fuse() is None and calls == [1]  # same inputs are not retried until something new arrives
    assert node.receive(key("r00"), enc.encode(make_snapshot("r00", frame_index=2))).accepted
    assert node.maybe_fuse()["fusion"] == 1


def test_header_field_of_wrong_type_is_a_bad_header_not_a_crash(tmp_path):
    node = node_for(tmp_path)
    h, a = unpack_message(Encoder("m").encode(make_snapshot("r00")))
    payload = pack_message(dict(h, kind="delta", base_seq="not a number"), a)
    assert node.receive(key("r00"), payload).reason == "bad_header"   # its own reason since issue 35


def test_deltas_after_a_node_restart_decode_against_the_cached_keyframe(tmp_path):
    node = node_for(tmp_path)
    enc = Encoder("m", CompressionConfig(keyframe_every=10))
    msgs = [enc.encode(make_snapshot("r00", frame_index=f, grow=f)) for f in (1, 2, 3)]  # K d d
    assert [unpack_message(m)[0]["kind"] for m in msgs] == ["key", "delta", "delta"]
    for m in msgs[:2]:
        assert node.receive(key("r00"), m).accepted
    del node  # the node dies; the robot keeps sending deltas against its keyframe
    node2 = node_for(tmp_path)
    assert node2.receive(key("r00"), msgs[2]).accepted and node2.counters["missing_base"] == 0
    assert len(node2.latest["r00"].local_map.cell_ids) == len(make_snapshot(grow=3).local_map.cell_ids)


def test_the_downlink_budget_sends_the_newest_team_topics_it_can_afford(tmp_path):
    sent = []
    node = FusionNode(FleetConfig(mission="m", fuse_every_s=0.0, auth=UNSIGNED), tmp_path / "node", clock=Clock())
    node.attach_downlink(sent.append, rate=1.0, burst=1, max_delay_s=0.5)
    enc = [Encoder("m") for _ in range(2)]
    for f in (10, 20, 30):   # three fusions, three rounds of team topics
        for i, e in enumerate(enc):
            node.receive(key(f"r0{i}"), e.encode(make_snapshot(f"r0{i}", frame_index=f, seed=i)))
        assert node.fuse() is not None
    node.downlink.close()
    team = node.report()["team_topics"]
    assert team["rounds_sent"] == 3 and len(sent) == 1 == team["delivered"] and team["dropped"] == 2


def test_rounds_robots_hold_outlive_the_rounds_the_downlink_never_delivered(tmp_path):
    """At an acoustic rate most rounds are replaced before they leave; the one a robot received must stay known
    however many rounds were made since, or its team labels are lost."""
    from dataclasses import replace
    from train.fleet.downlink import decode_team
    sent = []
    node = FusionNode(FleetConfig(mission="m", fuse_every_s=0.0, auth=UNSIGNED), tmp_path / "node", clock=Clock())
    node.attach_downlink(sent.append, rate=1e-6, burst=4000, max_delay_s=0.1)   # one ~2.5 kB round, then none
    enc = [Encoder("m") for _ in range(2)]
    held = None
    for f in range(10, 10 + 3 * node.KEEP_TEAM_ROUNDS):
        for i, e in enumerate(enc):
            s = make_snapshot(f"r0{i}", frame_index=f, seed=i)
            if held is not None:   # robots label their cells with the one round that reached them
                s = replace(s, local_map=replace(s.local_map, team_labels=np.zeros(len(s.local_map.cell_ids),
                                                                                  np.uint16), team_round=held))
            node.receive(key(f"r0{i}"), e.encode(s))
        assert node.fuse() is not None
        for _ in range(200):   # the sender thread puts the first round on the wire
            if sent or held is not None:
                break
            time.sleep(0.01)
        if sent and held is None:
            held = decode_team(sent[0], "m").round
    node.downlink.close()
    assert len(sent) == 1 and held in node.teams
    assert node.report()["team_topics"]["robots_on_known_rounds"] == 2
    assert len(node.teams) <= 2   # the delivered round and the newest: undelivered ones are not kept


def test_a_node_with_colour_translation_sends_each_robot_its_channels(tmp_path):
    from train.fleet.downlink import TRANSLATED_SCHEMA, decode_team
    sent = []
    node = FusionNode(FleetConfig(mission="m", fuse_every_s=0.0, auth=UNSIGNED,
                                  fusion={"colour_translation": True}), tmp_path / "node", clock=Clock(),
                      publish_team=sent.append)
    for i in range(3):
        node.receive(key(f"r0{i}"), Encoder("m").encode(make_snapshot(f"r0{i}", seed=i)))
    assert node.fuse() is not None and len(sent) == 1
    assert unpack_message(sent[0], schemas=(TRANSLATED_SCHEMA, None))[0]["translated"] == ["r00", "r01", "r02"]
    team = decode_team(sent[0], "m")
    assert sorted(team.translations) == ["r00", "r01", "r02"] and team.colour_bins == (13, 8)
    for ts in team.translations.values():
        assert [T.shape for T in ts] == [(13, 13), (8, 8)] and all(np.allclose(T.sum(1), 1) for T in ts)
