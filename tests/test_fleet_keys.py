"""The key life cycle with the node and the robots running: revoke one robot, rotate one robot's key, rotate the
node's pair, each taking effect at the next message with no restart; key files written atomically with mode 0600;
a restarted robot still refuses an older team round."""
import os
import signal
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import eval.node.node as node_module
from eval.node.node import FusionNode, run_node
from fleet_helpers import MISSION, Clock, FakeSession, held, make_snapshot, robot_keys, same, simple_fuse
from train.fleet import keyfiles
from train.fleet.auth import AuthConfig, Keyring, key_path, node_key_paths, revoked_path, sign
from train.fleet.config import FleetConfig
from train.fleet.downlink import encode_team
from train.fleet.messages import Encoder
from train.fleet.publisher import TEAM_ROUND, FleetPublisher
from train.fleet.transport import snapshot_key
from train.teamtopics import TeamTopics


@pytest.fixture
def keys(tmp_path):
    return robot_keys(tmp_path)


def cfg_for(keys, **kw) -> FleetConfig:
    return FleetConfig(mission="m", auth=AuthConfig(keys), **{"fuse_every_s": 0.0, "team_topics": False, **MISSION, **kw})


def node_for(tmp_path, keys) -> FusionNode:
    return FusionNode(cfg_for(keys), tmp_path / "node", clock=Clock(), fuse_fn=simple_fuse)


def key_now(keys, robot) -> bytes:
    """The robot's key as its file holds it now (a robot handed the rotated file)."""
    return Keyring(AuthConfig(keys)).require_robot(robot)


class Robot:
    """One robot's encoder: each message a newer frame, signed with the key it is given."""
    def __init__(self, robot):
        self.robot, self.enc, self.frame = robot, Encoder("m"), 10

    def message(self, key: bytes) -> bytes:
        self.frame += 1
        return sign(self.enc.encode(make_snapshot(self.robot, frame_index=self.frame)), key)


def shoal_keys(keys, *args) -> None:
    assert keyfiles.main(["--key-dir", keys, *args]) == 0


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_a_revoked_robot_is_refused_without_a_node_restart(tmp_path, keys):
    node = node_for(tmp_path, keys)
    r00, r01 = Robot("r00"), Robot("r01")
    old = key_now(keys, "r00")
    assert node.receive(snapshot_key("m", "r00"), r00.message(old)).accepted
    assert node.receive(snapshot_key("m", "r01"), r01.message(key_now(keys, "r01"))).accepted
    before = held(node)
    shoal_keys(keys, "--revoke", "r00")
    assert not key_path(keys, "r00").exists() and "r00" in revoked_path(keys).read_text()
    for payload in (r00.message(old), r00.enc.encode(make_snapshot("r00", frame_index=99))):   # signed or not
        assert node.receive(snapshot_key("m", "r00"), payload).reason == "revoked"
    assert same(held(node), before) and node.counters["revoked"] == 2
    assert node.receive(snapshot_key("m", "r01"), r01.message(key_now(keys, "r01"))).accepted   # others go on
    with pytest.raises(SystemExit):   # adding it back as a new robot is refused: rotation reinstates it
        keyfiles.main(["--key-dir", keys, "--robots", "r00"])
    shoal_keys(keys, "--rotate", "r00")
    assert "r00" not in revoked_path(keys).read_text()
    assert node.receive(snapshot_key("m", "r00"), r00.message(old)).reason == "bad_signature"
    assert node.receive(snapshot_key("m", "r00"), r00.message(key_now(keys, "r00"))).accepted


def test_a_rotated_key_replaces_the_old_one_at_the_next_message(tmp_path, keys):
    node = node_for(tmp_path, keys)
    pub = FleetPublisher(cfg_for(keys), "r00", session=FakeSession())   # a robot running through the rotation
    others = {p: p.read_bytes() for p in [key_path(keys, "r01"), key_path(keys, "r02"), *node_key_paths(keys)]}
    old = key_now(keys, "r00")
    assert pub.on_snapshot(make_snapshot("r00", frame_index=10))
    assert node.receive(snapshot_key("m", "r00"), pub.session.pub.sent[-1]).accepted
    for frame in (20, 30):   # twice in a row: each rotation is seen
        shoal_keys(keys, "--rotate", "r00")
        new = key_now(keys, "r00")
        assert new != old
        before = held(node)
        assert node.receive(snapshot_key("m", "r00"), Robot("r00").message(old)).reason == "bad_signature"
        assert same(held(node), before)
        assert pub.on_snapshot(make_snapshot("r00", frame_index=frame))   # the robot re-reads its key file
        assert node.receive(snapshot_key("m", "r00"), pub.session.pub.sent[-1]).accepted
        old = new
    assert {p: p.read_bytes() for p in others} == others   # one robot's rotation touches nobody else's key
    key_path(keys, "r00").unlink()   # a key deleted by hand: unknown from the next message on
    assert node.receive(snapshot_key("m", "r00"), Robot("r00").message(old)).reason == "unknown_key"


def test_rotation_writes_0600_files_atomically_whatever_the_old_mode(tmp_path, keys, monkeypatch):
    loose = [key_path(keys, "r00"), node_key_paths(keys)[0]]
    for p in loose:
        os.chmod(p, 0o644)
    shoal_keys(keys, "--robots", "r00", "r01")   # kept keys are tightened
    assert [mode(p) for p in loose] == [0o600, 0o600]
    os.chmod(loose[0], 0o644)
    ino = os.stat(loose[0]).st_ino
    shoal_keys(keys, "--rotate", "r00")
    assert mode(loose[0]) == 0o600 and os.stat(loose[0]).st_ino != ino   # a new file moved in, not a rewrite
    os.chmod(loose[1], 0o644)
    shoal_keys(keys, "--rotate-node")
    assert mode(node_key_paths(keys)[0]) == 0o600 and mode(node_key_paths(keys)[1]) == 0o644   # .pub is public
    assert mode(Path(keys)) == mode(Path(keys) / "robots") == 0o700
    key = key_path(keys, "r01").read_bytes()

    def crash(fd):
        raise OSError("disk full")
    monkeypatch.setattr(keyfiles.os, "fsync", crash)
    with pytest.raises(SystemExit):
        keyfiles.main(["--key-dir", keys, "--rotate", "r01"])
    assert key_path(keys, "r01").read_bytes() == key   # a failed write leaves the old key whole
    assert not [f for f in Path(keys).rglob("*") if f.name.endswith(".tmp")]


def test_the_node_key_pair_rotates_alone_and_the_node_signs_with_the_new_one(tmp_path, keys):
    robots = {r: key_path(keys, r).read_bytes() for r in ("r00", "r01", "r02")}
    node = FusionNode(cfg_for(keys, team_topics=True), tmp_path / "node", clock=Clock(), fuse_fn=simple_fuse)
    pub = FleetPublisher(cfg_for(keys, team_topics=True), "r00", session=FakeSession())
    team = lambda r: encode_team(TeamTopics(r, "vocab-A", np.full((2, 200), 1 / 200, np.float32)), "m")  # noqa: E731
    old = node.keys.node_private()
    assert pub.receive_team(sign(team(5), old))
    shoal_keys(keys, "--rotate-node")
    assert {r: key_path(keys, r).read_bytes() for r in robots} == robots
    new = node.keys.node_private()   # what the running node signs its next round with
    assert new.public_key().public_bytes_raw().hex() == node_key_paths(keys)[1].read_text().strip()
    assert not pub.receive_team(sign(team(6), old)) and pub.downlink["rejected"] == 1   # the old key: refused
    assert pub.receive_team(sign(team(7), new)) and pub.latest_team().round == 7


def test_a_restarted_robot_refuses_an_older_team_round(tmp_path, keys):
    ring = Keyring(AuthConfig(keys))
    team = lambda r: sign(encode_team(TeamTopics(r, "vocab-A", np.full((2, 200), 1 / 200, np.float32)), "m"),  # noqa: E731
                          ring.node_private())
    run = tmp_path / "run"
    first = FleetPublisher(cfg_for(keys, team_topics=True), "r00", session=FakeSession(), state_dir=run)
    assert first.receive_team(team(5)) and (run / TEAM_ROUND).read_text().strip() == "5"
    first.close()
    again = FleetPublisher(cfg_for(keys, team_topics=True), "r00", session=FakeSession(), state_dir=run)
    assert not again.receive_team(team(5)) and not again.receive_team(team(4))   # replays of older rounds
    assert again.latest_team() is None and again.downlink["stale"] == 2
    assert again.receive_team(team(6)) and again.latest_team().round == 6
    assert (run / TEAM_ROUND).read_text().strip() == "6"


def test_an_unreadable_revocation_list_refuses_every_robot(tmp_path, keys):
    node = node_for(tmp_path, keys)
    revoked_path(keys).mkdir()   # a list the node cannot read: nobody in rather than a revoked robot
    assert node.receive(snapshot_key("m", "r01"), Robot("r01").message(key_now(keys, "r01"))).reason == "revoked"
    revoked_path(keys).rmdir()
    assert node.receive(snapshot_key("m", "r01"), Robot("r01").message(key_now(keys, "r01"))).accepted


def test_sighup_makes_a_running_node_read_its_keys_again(tmp_path, keys, monkeypatch):
    monkeypatch.setattr(node_module, "open_session", lambda cfg, role: FakeSession())
    ready, unhandled = tmp_path / "ready", []
    mine = lambda *_: unhandled.append(1)  # noqa: E731   the node's handler must replace this one while it runs

    def hup_once_ready():
        while not ready.exists():
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGHUP)
    old = signal.signal(signal.SIGHUP, mine)
    try:
        th = threading.Thread(target=hup_once_ready)
        th.start()
        node = run_node(cfg_for(keys), tmp_path / "node", duration_s=1.0, ready_file=ready, fuse_fn=simple_fuse)
        th.join()
        assert node.counters["key_reloads"] == 1 and not unhandled
        assert signal.getsignal(signal.SIGHUP) is mine   # and gives it back
    finally:
        signal.signal(signal.SIGHUP, old)
