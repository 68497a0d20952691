"""A hostile fleet: memory and CPU bombs under a memory cap, forged / tampered / replayed / wrong-key messages up-
and downlink, the first-speaker lock-out, a fleet without keys. Each is refused with its named reason and leaves the
node's maps (and a robot's team topics) as they were."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval.node.node import FusionNode
from eval.node.serve import main as serve_main
from fleet_helpers import (MISSION, UNSIGNED, Clock, FakeSession, held, make_snapshot, robot_keys, same,
                           simple_fuse)
from train.fleet.auth import AuthConfig, Keyring, sign
from train.fleet.config import FleetConfig
from train.fleet.downlink import encode_team
from train.fleet.framing import MessageError, pack_message
from train.fleet.limits import FleetLimits
from train.fleet.messages import Encoder
from train.fleet.publisher import FleetPublisher
from train.fleet.transport import snapshot_key
from train.teamtopics import TeamTopics

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def keys(tmp_path):
    return robot_keys(tmp_path)


def signed_node(tmp_path, keys, **kw):
    cfg = FleetConfig(mission="m", fuse_every_s=0.0, team_topics=False, auth=AuthConfig(keys), **{**MISSION, **kw})
    return FusionNode(cfg, tmp_path / "node", clock=Clock(), fuse_fn=simple_fuse)


def key_of(keys, robot):
    return Keyring(AuthConfig(keys)).require_robot(robot)


def test_every_bomb_is_refused_under_a_memory_cap_in_bounded_cpu(tmp_path):
    """Each bomb of fleet_bombs.py through a signed node whose address space may grow by 1 GiB at most: refused
    with its reason, its maps unchanged, under 2 s of CPU, the process under 1 GiB; the largest message within
    every limit is still accepted under the same bounds."""
    env = dict(os.environ, PYTHONWARNINGS="ignore",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "fleet_bomb_proc.py"), str(tmp_path), "1024"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = [json.loads(x) for x in run.stdout.splitlines()]
    assert len(lines) >= 20
    bad = [x for x in lines if x["got"] != x["want"] or x["cpu_s"] >= 2.0 or x["rss_mb"] >= 1024
           or x["maps_unchanged"] != (x["want"] != "accepted")]
    assert not bad, bad


def uplink_attacks(keys, enc: Encoder, accepted: bytes) -> dict[str, tuple[str, bytes, str]]:
    """name → (robot of the key expression, payload, reason), against a node that accepted `accepted` from r00."""
    r00, r01 = key_of(keys, "r00"), key_of(keys, "r01")
    fresh = enc.encode(make_snapshot("r00", frame_index=99))
    flipped = bytearray(sign(fresh, r00))
    flipped[len(flipped) // 2] ^= 0x01
    old_instance = Encoder("m", epoch=enc.epoch - 1).encode(make_snapshot("r00", frame_index=98))
    return {"forged": ("r00", sign(fresh, np.random.default_rng(0).bytes(32)), "bad_signature"),
            "tampered": ("r00", bytes(flipped), "bad_signature"),
            "tag cut short": ("r00", sign(fresh, r00)[:-5], "bad_signature"),
            "unsigned": ("r00", fresh, "unsigned"),
            "replayed": ("r00", accepted, "replayed"),
            "an older instance": ("r00", sign(old_instance, r00), "replayed"),
            "another robot's key": ("r00", sign(fresh, r01), "bad_signature"),
            "another robot's key and key expression": ("r01", sign(fresh, r01), "key_mismatch"),
            "a robot the fleet lacks": ("r99", sign(fresh, r00), "unknown_key"),
            "the node's key": ("node", sign(Encoder("m").encode(make_snapshot("node")),
                                            Keyring(AuthConfig(keys)).node_private()), "unknown_key")}


def test_forged_tampered_replayed_and_wrong_key_snapshots_leave_the_maps_unchanged(tmp_path, keys):
    node = signed_node(tmp_path, keys)
    enc = Encoder("m", epoch=5_000)
    first = sign(enc.encode(make_snapshot("r00", frame_index=10)), key_of(keys, "r00"))
    assert node.receive(snapshot_key("m", "r00"), first).accepted
    assert node.receive(snapshot_key("m", "r01"), sign(Encoder("m").encode(make_snapshot("r01", seed=1)),
                                                       key_of(keys, "r01"))).accepted
    before = held(node)
    for name, (robot, payload, reason) in uplink_attacks(keys, enc, first).items():
        assert node.receive(snapshot_key("m", robot), payload).reason == reason, name
        assert same(held(node), before), name
    assert node.counters["accepted"] == 2


def test_forged_tampered_replayed_and_wrong_key_team_topics_are_not_used(tmp_path, keys):
    pub = FleetPublisher(FleetConfig(mission="m", auth=AuthConfig(keys, require=False), **MISSION), "r00",
                         session=FakeSession())   # require false is for the uplink only
    ring = Keyring(AuthConfig(keys))
    topics = lambda r, V=200: TeamTopics(r, "vocab-A", np.full((2, V), 1 / V, np.float32))  # noqa: E731
    good = sign(encode_team(topics(5), "m"), ring.node_private())
    assert pub.receive_team(good)
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    flipped = bytearray(sign(encode_team(topics(6), "m"), ring.node_private()))
    flipped[30] ^= 0x01
    attacks = {"unsigned": encode_team(topics(7), "m"),
               "forged": sign(encode_team(topics(7), "m"), Ed25519PrivateKey.generate()),
               "tampered": bytes(flipped),
               "a robot's key": sign(encode_team(topics(7), "m"), ring.require_robot("r00")),
               "another mission": sign(encode_team(topics(7), "other"), ring.node_private()),
               "another vocabulary size": sign(encode_team(topics(7, V=150), "m"), ring.node_private())}
    for name, data in attacks.items():
        assert not pub.receive_team(data), name
        assert pub.latest_team().round == 5, name
    assert not pub.receive_team(good) and not pub.receive_team(sign(encode_team(topics(4), "m"), ring.node_private()))
    assert pub.downlink["rejected"] == len(attacks) and pub.downlink["stale"] == 2   # replays: never newer


def test_a_stolen_key_speaking_first_cannot_lock_out_the_mission(tmp_path, keys):
    node = signed_node(tmp_path, keys)
    thief = key_of(keys, "r01")
    other_cell = make_snapshot("r01", seed=1)
    other_cell.cell_size = 0.5
    for snap, reason in [(make_snapshot("r01", seed=1, V=150), "wrong_vocab_size"), (other_cell, "wrong_cell_size"),
                         (make_snapshot("r01", seed=1, vocab="vocab-B"), "unknown_vocab")]:
        assert node.receive(snapshot_key("m", "r01"), sign(Encoder("m").encode(snap), thief)).reason == reason
    assert (node.mission.vocab_hash, node.mission.vocab_size, node.mission.cell_size) == ("vocab-A", 200, 0.8)
    honest = {r: Encoder("m") for r in ("r00", "r02")}
    for r, enc in honest.items():
        assert node.receive(snapshot_key("m", r), sign(enc.encode(make_snapshot(r)), key_of(keys, r))).accepted
    restarted = signed_node(tmp_path, keys)   # what the cache holds never overrides the mission file
    assert restarted.receive(snapshot_key("m", "r01"), sign(Encoder("m").encode(make_snapshot("r01", V=150)),
                                                            thief)).reason == "wrong_vocab_size"
    for r, enc in honest.items():
        snap = make_snapshot(r, frame_index=20)
        assert restarted.receive(snapshot_key("m", r), sign(enc.encode(snap), key_of(keys, r))).accepted


def test_an_unsigned_cache_cannot_change_the_mission_file(tmp_path, keys):
    node = FusionNode(FleetConfig(mission="m", auth=UNSIGNED), tmp_path / "node", clock=Clock(), fuse_fn=simple_fuse)
    assert node.receive(snapshot_key("m", "r01"), Encoder("m").encode(make_snapshot("r01", V=150))).accepted
    signed = signed_node(tmp_path, keys)   # the same folder, now with the mission's parameters
    assert signed.mission.vocab_size == 200 and "r01" not in signed.latest   # the cached V=150 snapshot is skipped


def test_a_fleet_without_keys_refuses_to_start_unless_asked(tmp_path, caplog):
    session = FakeSession()
    with pytest.raises(ValueError, match="names no keys"):
        FusionNode(FleetConfig(mission="m"), tmp_path / "node", fuse_fn=simple_fuse)
    with pytest.raises(ValueError, match="names no keys"):
        FleetPublisher(FleetConfig(mission="m"), "r00", session=session)
    assert not session.pub.sent
    cfg = FleetConfig(mission="m", team_topics=False)
    FusionNode(cfg.allowing_insecure(), tmp_path / "node", fuse_fn=simple_fuse)
    FleetPublisher(cfg.allowing_insecure(), "r00", session=FakeSession())
    assert caplog.text.count("auth mode none") == 2 and "unset: the first snapshot accepted fixes them" in caplog.text
    path = FleetConfig(mission="m").save(tmp_path / "fleet.json")
    assert serve_main(["--fleet", str(path), "--out", str(tmp_path / "out")]) == 2
    with pytest.raises(ValueError, match="mode none signs nothing"):
        AuthConfig("keys", mode="none")
    with pytest.raises(ValueError, match="hmac or none"):
        FleetConfig.from_dict({"auth": {"mode": "off"}})


def test_a_signed_node_refuses_to_start_without_the_missions_parameters(tmp_path, keys):
    for unset in MISSION:
        params = {k: v for k, v in MISSION.items() if k != unset}
        with pytest.raises(ValueError, match=f"must state the mission's {unset}"):
            FusionNode(FleetConfig(mission="m", auth=AuthConfig(keys), **params), tmp_path / "n", fuse_fn=simple_fuse)
    assert FleetConfig.from_dict({"cell_size": 1}).cell_size == 1.0
    for bad in ({"vocab_size": "200"}, {"vocab_size": 0}, {"cell_size": -1}, {"limits": {"max_topics": 0}},
                {"limits": {"max_cells": True}}):
        with pytest.raises(ValueError):
            FleetConfig.from_dict(bad)


def test_limits_come_from_the_fleet_config(tmp_path, keys):
    node = signed_node(tmp_path, keys, limits=FleetLimits(max_topics=4))
    assert node.receive(snapshot_key("m", "r00"), sign(Encoder("m").encode(make_snapshot("r00")),
                                                       key_of(keys, "r00"))).reason == "oversized"   # K = 6 > 4
    small = FleetPublisher(FleetConfig(mission="m", auth=UNSIGNED, limits=FleetLimits(max_cells=10)), "r00",
                           session=FakeSession())
    assert not small.on_snapshot(make_snapshot("r00")) and small.out.stats.dropped == 1   # 60 cells: not sent
    assert node.counters["oversized"] == 1 and not node.latest


def test_team_header_fields_of_the_wrong_type_are_refused():
    from train.fleet.downlink import TEAM_SCHEMA, decode_team, team_codes
    codes = team_codes(TeamTopics(1, "v", np.full((2, 20), 0.05, np.float32)))
    for field, value in [("round", "1"), ("round", None), ("vocab_hash", 3), ("mission", ["m"])]:
        header = {"schema": TEAM_SCHEMA, "mission": "m", "round": 1, "vocab_hash": "v", field: value}
        with pytest.raises(MessageError, match="bad_header"):
            decode_team(pack_message(header, codes), "m")
    with pytest.raises(MessageError, match="oversized"):
        decode_team(pack_message({"schema": TEAM_SCHEMA, "mission": "m", "round": 1, "vocab_hash": "v"}, codes),
                    "m", FleetLimits(max_team_topics=1))


def test_a_robot_does_not_send_what_the_mission_refuses(caplog):
    pub = FleetPublisher(FleetConfig(mission="m", auth=UNSIGNED, **MISSION), "r00", session=FakeSession())
    assert not pub.on_snapshot(make_snapshot("r00", V=150)) and "wrong_vocab_size" in caplog.text
    assert not pub.on_snapshot(make_snapshot("r00", vocab="vocab-B")) and "unknown_vocab" in caplog.text
    assert pub.on_snapshot(make_snapshot("r00")) and len(pub.session.pub.sent) == 1
