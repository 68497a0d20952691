"""Signed fleets: forged, tampered, replayed and spoofed messages are refused; an honest fleet loses nothing."""
import numpy as np
import pytest

from eval.node.node import FusionNode
from fleet_helpers import MISSION, ROBOTS, Clock, FakeSession, make_snapshot, robot_keys, simple_fuse
from train.fleet.auth import TAG_BYTES, AuthConfig, Keyring, key_path, sign, verify
from train.fleet.config import FleetConfig
from train.fleet.publisher import FleetPublisher
from train.fleet.messages import Encoder
from train.fleet.framing import MessageError
from train.teamtopics import TeamTopics
from train.fleet.downlink import encode_team
from train.fleet.transport import snapshot_key

@pytest.fixture
def keys(tmp_path):
    return robot_keys(tmp_path)


def node_for(tmp_path, keys, clock=None, **kw):
    cfg = FleetConfig(mission="m", fuse_every_s=0.0, team_topics=False, auth=AuthConfig(keys), **{**MISSION, **kw})
    return FusionNode(cfg, tmp_path / "node", clock=clock or Clock(), fuse_fn=simple_fuse)


def signed(keys, robot, enc, frame, **kw):
    return sign(enc.encode(make_snapshot(robot, frame_index=frame, **kw)), Keyring(AuthConfig(keys)).require_robot(robot))


def test_an_honest_signed_fleet_loses_nothing(tmp_path, keys):
    node = node_for(tmp_path, keys)
    for r in ROBOTS:
        enc = Encoder("m")
        for f in (10, 20, 30):
            assert node.receive(snapshot_key("m", r), signed(keys, r, enc, f)).accepted
    assert node.counters["accepted"] == 9 and sum(node.counters.values()) == 9
    assert {r: s.frame_index for r, s in node.latest.items()} == {r: 30 for r in ROBOTS}


def test_forged_and_unsigned_messages_are_refused(tmp_path, keys):
    node = node_for(tmp_path, keys)
    rng = np.random.default_rng(0)
    msg = Encoder("m").encode(make_snapshot("r00"))
    for _ in range(1000):   # signed with keys the node never issued
        assert not node.receive(snapshot_key("m", "r00"), sign(msg, rng.bytes(32))).accepted
    assert not node.receive(snapshot_key("m", "r00"), msg).accepted
    assert not node.receive(snapshot_key("m", "r99"), signed(keys, "r00", Encoder("m"), 5)).accepted
    assert node.counters == {"bad_signature": 1000, "unsigned": 1, "unknown_key": 1}
    assert not node.latest


def test_every_tampered_byte_is_refused(tmp_path, keys):
    node = node_for(tmp_path, keys)
    good = signed(keys, "r00", Encoder("m"), 10, M=30)
    assert len(good) > 1000
    for i in range(len(good)):   # every byte position, flipped
        bad = bytearray(good)
        bad[i] ^= 0x5A
        assert not node.receive(snapshot_key("m", "r00"), bytes(bad)).accepted, i
    cut = [good[:-1], good[:-TAG_BYTES], good + b"\0"]
    assert not any(node.receive(snapshot_key("m", "r00"), c).accepted for c in cut)
    assert node.counters["accepted"] == 0 and set(node.counters) <= {"bad_signature", "unsigned"}
    assert node.receive(snapshot_key("m", "r00"), good).accepted   # the untouched message still goes through


def test_a_robot_id_is_bound_to_its_key(tmp_path, keys):
    node = node_for(tmp_path, keys)
    r01 = Keyring(AuthConfig(keys)).require_robot("r01")
    claims_r00 = Encoder("m").encode(make_snapshot("r00"))
    assert node.receive(snapshot_key("m", "r00"), sign(claims_r00, r01)).reason == "bad_signature"
    assert node.receive(snapshot_key("m", "r01"), sign(claims_r00, r01)).reason == "key_mismatch"
    assert not node.latest


def test_replays_are_refused_also_after_a_node_restart(tmp_path, keys):
    clock = Clock()
    node = node_for(tmp_path, keys, clock)
    old_run = Encoder("m", epoch=1_000)
    old = [signed(keys, "r00", old_run, f) for f in (10, 20)]
    new_run = Encoder("m", epoch=2_000)   # the robot restarted
    new = [signed(keys, "r00", new_run, f) for f in (30, 40, 50)]
    assert node.receive(snapshot_key("m", "r00"), old[0]).accepted
    clock.t += 60   # silent long enough for a restart to take over
    assert node.receive(snapshot_key("m", "r00"), new[0]).accepted
    assert node.receive(snapshot_key("m", "r00"), new[1]).accepted
    clock.t += 60
    assert node.receive(snapshot_key("m", "r00"), old[1]).reason == "replayed"   # an instance from before
    assert node.receive(snapshot_key("m", "r00"), new[1]).reason == "replayed"   # the same message again
    restarted = node_for(tmp_path, keys, Clock())
    for m in old + new[:2]:
        assert restarted.receive(snapshot_key("m", "r00"), m).reason == "replayed"
    assert restarted.receive(snapshot_key("m", "r00"), new[2]).accepted
    assert restarted.latest["r00"].frame_index == 50


def test_robots_sign_and_check_the_downlink(tmp_path, keys):
    cfg = FleetConfig(mission="m", auth=AuthConfig(keys))
    pub = FleetPublisher(cfg, "r00", session=FakeSession())
    pub.on_snapshot(make_snapshot("r00"))
    sent = pub.session.pub.sent[0]
    assert verify(sent, Keyring(AuthConfig(keys)).require_robot("r00"))   # the uplink carries r00's tag
    team = encode_team(TeamTopics(5, "vocab-A", np.full((2, 200), 1 / 200, np.float32)), "m")
    ring = Keyring(AuthConfig(keys))
    assert not pub.receive_team(team)                                 # unsigned
    assert not pub.receive_team(sign(team, b"\1" * 32))               # forged
    assert not pub.receive_team(sign(team, ring.require_robot("r00")))   # a robot's own key cannot sign team topics
    assert pub.receive_team(sign(team, ring.node_private())) and pub.latest_team().round == 5
    assert pub.downlink["rejected"] == 3


def test_missing_keys_fail_at_start_with_a_clear_error(tmp_path, keys):
    with pytest.raises(ValueError, match="no key for robot 'r07'"):
        FleetPublisher(FleetConfig(mission="m", auth=AuthConfig(keys)), "r07", session=FakeSession())
    with pytest.raises(ValueError, match="cannot name a key"):
        key_path(keys, "../node")
    assert not list((tmp_path / "keys" / "robots").glob("node*"))   # no robot id reaches the node's key
    with pytest.raises(MessageError, match="unsigned"):
        verify(b"garbage", None)


def test_fusion_settings_come_from_the_fleet_config(tmp_path):
    cfg = FleetConfig.from_dict({"mission": "m", "fusion": {"weighting": "none", "merge_own": False},
                                 "auth": {"mode": "none"}})
    node = FusionNode(cfg, tmp_path / "n", fuse_fn=simple_fuse)
    assert node.fusion.weighting == "none" and not node.fusion.merge_own
    with pytest.raises(ValueError, match="unknown fusion keys"):
        FusionNode(FleetConfig.from_dict({"fusion": {"tau": 0.3}, "auth": {"mode": "none"}}), tmp_path / "n2",
                   fuse_fn=simple_fuse)
    with pytest.raises(ValueError, match="unknown auth keys"):
        FleetConfig.from_dict({"auth": {"keys": "k"}})


def test_the_node_key_cannot_speak_for_a_robot_nor_can_a_robot_named_node(tmp_path, keys):
    node = node_for(tmp_path, keys)
    msg = Encoder("m").encode(make_snapshot("node"))
    assert node.receive(snapshot_key("m", "node"), sign(msg, Keyring(AuthConfig(keys)).node_private())).reason \
        == "unknown_key"


def test_unsigned_messages_never_move_the_replay_state(tmp_path, keys):
    cfg = FleetConfig(mission="m", fuse_every_s=0.0, team_topics=False, auth=AuthConfig(keys, require=False),
                      **MISSION)
    node = FusionNode(cfg, tmp_path / "node", clock=Clock(), fuse_fn=simple_fuse)
    enc = Encoder("m", epoch=1_000)
    assert node.receive(snapshot_key("m", "r00"), signed(keys, "r00", enc, 10)).accepted
    liar = Encoder("m", instance=enc.instance, epoch=10 ** 15, seq=10 ** 15)
    assert node.receive(snapshot_key("m", "r00"), liar.encode(make_snapshot("r00", frame_index=20))).accepted
    assert node.receive(snapshot_key("m", "r00"), signed(keys, "r00", enc, 30)).accepted   # not locked out
    assert node.robots["r00"].seq < 10 ** 15


def test_a_restart_gets_a_later_epoch_even_when_the_clock_went_back(tmp_path):
    from train.fleet.publisher import next_epoch
    first = next_epoch(tmp_path, 5_000)
    assert next_epoch(tmp_path, 4_000) == first + 1 and next_epoch(tmp_path, 9_000) == 9_000
