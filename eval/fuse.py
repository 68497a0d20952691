"""Fusion node: `python eval/fuse.py --fleet CONFIG --out DIR [--duration S] [--gt GT.npz]`.

Subscribes to every robot's snapshot messages, keeps the newest snapshot per robot (by frame index, never going
backwards), rejects bad messages with a logged reason and a counter, persists what it accepted under DIR/cache so
a restarted node recovers the same fused map, and fuses with CLEAR every `fuse_every_s` (or on each update),
writing DIR/fused.npz, DIR/fused.png, DIR/report.json and one line per fusion in DIR/timeline.jsonl.
The transport-free core (FusionNode.receive/fuse) is what the fault tests drive byte by byte.
"""
from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from data.atomic_files import atomic_write
from eval.fusion import fuse_snapshots, fuse_with_reported_team_labels
from eval.methods import FusionConfig
from eval.metrics import load_ground_truth
from train.auth import TAG_BYTES, Keyring, drop_tag, is_signed, sign, verify
from train.fleet import FleetConfig
from train.messages import MessageError, decode_snapshot, unpack_message
from train.snapshot import Snapshot
from train.teamtopics import TeamTopics, encode_team
from train.transport import BudgetedPublisher, fleet_key, open_session, robot_from_key, team_key

log = logging.getLogger("shoal.fuse")
REJECT_REASONS = ("oversized", "truncated", "wrong_schema", "checksum", "malformed", "wrong_mission",
                  "key_mismatch", "unknown_vocab", "wrong_cell_size", "wrong_vocab_size", "no_topics",
                  "non_finite", "missing_base", "duplicate_robot", "unsigned", "bad_signature", "unknown_key",
                  "replayed")


@dataclass
class Verdict:
    accepted: bool
    reason: str          # "accepted", "stale" (older/duplicate, harmless) or one of REJECT_REASONS
    robot: str | None = None
    detail: str = ""


@dataclass
class RobotState:
    instance: str
    last_seen: float
    keyframes: dict[int, Snapshot] = field(default_factory=dict)  # seq → decoded keyframe, for deltas
    key_seq: int = -1    # the newest keyframe, also cached on disk so deltas still decode after a node restart
    epoch: int = -1      # signed fleets: the instance's start and its last sequence number (replay check,
    seq: int = -1        # kept in the cache across node restarts)


def fuse_map(snaps: list[Snapshot], method: str, cfg: FusionConfig = FusionConfig()):
    """Plain fusion of the robots' own topics (eval.fusion); the node's default adds the team topics."""
    return fuse_snapshots(snaps, method=method, cfg=cfg)


class FusionNode:
    KEEP_KEYFRAMES = 2  # per robot: a delta that arrives after the next keyframe can still be decoded
    KEEP_TEAM_ROUNDS = 8  # team topics of this many past fusions: robots' team labels refer to one of them

    def __init__(self, cfg: FleetConfig, out_dir: str | Path, clock: Callable[[], float] = time.monotonic,
                 fuse_fn: Callable | None = None, ground_truth=None, publish_team: Callable[[bytes], None] | None = None):
        """fuse_fn(snaps, method) → FusedMap replaces the default fusion (tests); the default, with
        cfg.team_topics, also makes each round's team topics and hands their message to publish_team."""
        self.cfg, self.out, self.clock, self.fuse_fn = cfg, Path(out_dir), clock, fuse_fn
        self.fusion = FusionConfig.from_dict(cfg.fusion)   # unknown or bad settings fail here, at start
        self.keys = Keyring(cfg.auth) if cfg.auth.enabled else None
        self.node_key = self.keys.node_private() if self.keys is not None and cfg.team_topics else None
        self.publish_team = publish_team
        self.downlink: BudgetedPublisher | None = None   # run_node's budgeted team-topics sender (counted)
        self.teams: dict[int, TeamTopics] = {}
        self.bytes_out: list[int] = []
        self.cache = self.out / "cache"
        self.cache.mkdir(parents=True, exist_ok=True)
        self.gt = ground_truth if ground_truth is not None else (
            load_ground_truth(cfg.ground_truth) if cfg.ground_truth else None)
        self.latest: dict[str, Snapshot] = {}
        self.robots: dict[str, RobotState] = {}
        self.vocab_hash = cfg.vocab_hash
        self.cell_size: float | None = None   # like the vocabulary (when the config leaves it open), the first
        self.vocab_size: int | None = None    # accepted snapshot fixes the mission's cell size and V
        self.counters: Counter = Counter()
        self.bytes_in: dict[str, list[int]] = defaultdict(list)
        self.dirty, self.last_fuse, self.fusions = False, -np.inf, 0
        self.last_result: dict | None = None
        self.recover()

    # --- receiving -----------------------------------------------------------------------------------------
    def receive(self, key: str, payload: bytes) -> Verdict:
        try:
            v = self._judge(key, bytes(payload))
        except Exception as e:  # a header field of the wrong type, say: one bad message, never a dead node
            v = Verdict(False, "malformed", robot_from_key(key), f"{type(e).__name__}: {e}")
        self.counters[v.reason] += 1
        if v.reason in REJECT_REASONS:
            log.warning("rejected message on %s: %s (%s)", key, v.reason, v.detail)
        return v

    def _judge(self, key: str, payload: bytes) -> Verdict:
        now = self.clock()
        try:
            signed = is_signed(payload)
            payload = self._authenticate(key, payload)
            h, arrays = unpack_message(payload, self.cfg.max_message_bytes)
        except MessageError as e:
            return Verdict(False, e.reason, robot_from_key(key), str(e))
        robot = str(h.get("robot"))
        if h.get("mission") != self.cfg.mission:
            return Verdict(False, "wrong_mission", robot, f"mission {h.get('mission')!r}")
        if robot_from_key(key) != robot:
            return Verdict(False, "key_mismatch", robot, f"key {key} carries robot {robot}")
        vocab = self.vocab_hash  # fixed by the config, or by the first accepted message
        if vocab is not None and h.get("vocab_hash") != vocab:
            return Verdict(False, "unknown_vocab", robot, f"vocabulary {h.get('vocab_hash')} is not {vocab}")
        verified = self.keys is not None and signed   # unsigned ones (auth.require false) never move replay state
        replay = self._replayed(robot, h) if verified else None
        if replay is not None:
            return Verdict(False, "replayed", robot, replay)
        state = self._owner(robot, str(h.get("instance")), now)
        if state is None:
            return Verdict(False, "duplicate_robot", robot,
                           f"instance {h.get('instance')} while {self.robots[robot].instance} is live")
        if verified:
            state.epoch, state.seq = int(h.get("epoch", -1)), int(h["seq"])
        base = state.keyframes.get(int(h.get("base_seq", -1))) if h.get("kind") == "delta" else None
        try:
            snap = decode_snapshot(h, arrays, base)
        except MessageError as e:
            return Verdict(False, e.reason, robot, str(e))
        bad = self._misfit(snap)
        if bad is not None:
            return Verdict(False, bad[0], robot, bad[1])
        state.last_seen = now
        if h["kind"] == "key":
            self._keep_keyframe(robot, state, int(h["seq"]), snap)
        self.bytes_in[robot].append(len(payload))
        cur = self.latest.get(robot)
        if cur is not None and snap.frame_index <= cur.frame_index:
            return Verdict(False, "stale", robot, f"frame {snap.frame_index} <= held {cur.frame_index}")
        self._accept(snap, state)
        return Verdict(True, "accepted", robot)

    def _authenticate(self, key: str, payload: bytes) -> bytes:
        """The message without its tag, verified with the key of the robot named by the key expression (the
        header must then name the same robot: key_mismatch). Without keys a tag is dropped unchecked."""
        if self.keys is None:
            return drop_tag(payload)
        if len(payload) > self.cfg.max_message_bytes + TAG_BYTES:   # before hashing it
            raise MessageError("oversized", f"{len(payload)} bytes > limit {self.cfg.max_message_bytes}")
        return verify(payload, self.keys.robot(robot_from_key(key) or ""), self.cfg.auth.require)

    def _replayed(self, robot: str, h: dict) -> str | None:
        """Why a verified message is an old one: an earlier sequence number of the current instance, or any
        message of an instance that started before it (a replay after a robot or node restart)."""
        st = self.robots.get(robot)
        if st is None or st.epoch < 0:
            return None
        epoch, seq = int(h.get("epoch", -1)), int(h["seq"])
        if str(h.get("instance")) == st.instance:
            return None if seq > st.seq else f"seq {seq} <= {st.seq} already seen from instance {st.instance}"
        return None if epoch > st.epoch else f"instance {h.get('instance')} started at {epoch}, not after {st.epoch}"

    def _misfit(self, snap: Snapshot) -> tuple[str, str] | None:
        """(reason, detail) if the snapshot cannot be fused with the mission's others; one such robot would
        otherwise make every later fusion fail."""
        V = snap.descriptor.topic_word.shape[1]
        if self.cell_size is not None and not np.isclose(snap.cell_size, self.cell_size, rtol=1e-6, atol=0):
            return "wrong_cell_size", f"cell size {snap.cell_size} is not the mission's {self.cell_size}"
        if self.vocab_size is not None and V != self.vocab_size:
            return "wrong_vocab_size", f"V={V} words is not the mission's {self.vocab_size}"
        if len(snap.descriptor.used_topics(snap.local_map)) == 0:
            return "no_topics", f"frame {snap.frame_index}: no used topic (no weight on any cell's argmax)"
        return None

    def _owner(self, robot: str, instance: str, now: float) -> RobotState | None:
        """The robot's state if `instance` may speak for it: same instance, first one, or a restart (takeover)."""
        st = self.robots.get(robot)
        if st is None or st.instance == instance:
            if st is None:
                st = self.robots[robot] = RobotState(instance, now)
            return st
        if now - st.last_seen < self.cfg.takeover_after_s:
            return None
        log.info("robot %s: instance %s takes over from silent %s (restart)", robot, instance, st.instance)
        st = self.robots[robot] = RobotState(instance, now)
        return st

    def _keep_keyframe(self, robot: str, state: RobotState, seq: int, snap: Snapshot) -> None:
        state.keyframes[seq] = snap
        for s in sorted(state.keyframes)[:-self.KEEP_KEYFRAMES]:
            del state.keyframes[s]
        if seq > state.key_seq:
            snap.save(self.cache / f"{robot}.key.npz")
            state.key_seq = seq
            self._save_state()

    def _accept(self, snap: Snapshot, state: RobotState) -> None:
        self.latest[snap.robot] = snap
        self.vocab_hash = self.vocab_hash or snap.vocab_hash
        self._fix_mission(snap)
        snap.save(self.cache / f"{snap.robot}.npz")
        self._save_state()
        self.dirty = True

    def _fix_mission(self, snap: Snapshot) -> None:
        if self.cell_size is None:
            self.cell_size = float(snap.cell_size)
        if self.vocab_size is None:
            self.vocab_size = int(snap.descriptor.topic_word.shape[1])

    # --- cache ---------------------------------------------------------------------------------------------
    def _save_state(self) -> None:
        state = {"vocab_hash": self.vocab_hash, "cell_size": self.cell_size, "vocab_size": self.vocab_size,
                 "robots": {r: {"instance": s.instance, "key_seq": s.key_seq, "epoch": s.epoch, "seq": s.seq}
                            for r, s in self.robots.items()}}
        atomic_write(self.cache / "state.json", lambda p: p.write_text(json.dumps(state)))

    def recover(self) -> None:
        """Reload accepted snapshots; a cached file that no longer reads is logged and skipped."""
        p = self.cache / "state.json"
        if not p.exists():
            return
        try:
            state = json.loads(p.read_text())
            cell_size = None if state.get("cell_size") is None else float(state["cell_size"])
            vocab_size = None if state.get("vocab_size") is None else int(state["vocab_size"])
            robots = {str(r): (str(info["instance"]), int(info.get("key_seq", -1)), int(info.get("epoch", -1)),
                               int(info.get("seq", -1))) for r, info in state.get("robots", {}).items()}
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
            log.warning("cache state %s unreadable (%s); starting empty", p, e)
            return
        self.vocab_hash = self.vocab_hash or state.get("vocab_hash")
        self.cell_size, self.vocab_size = cell_size, vocab_size
        now = self.clock()
        for robot, (instance, key_seq, epoch, seq) in robots.items():
            st = self.robots[robot] = RobotState(instance, now, epoch=epoch, seq=seq)
            self._recover_keyframe(robot, st, key_seq)
            f = self.cache / f"{robot}.npz"
            if f.exists():
                try:
                    snap = Snapshot.load(f)
                except ValueError as e:
                    log.warning("cache: skipping %s", e)
                    continue
                bad = self._misfit(snap)
                if bad is not None:
                    log.warning("cache: skipping %s (%s: %s)", f, *bad)
                    continue
                self.latest[robot] = snap
                self._fix_mission(snap)  # caches written before cell size / V were kept in state.json
        self.dirty = bool(self.latest)
        for f in sorted(self.cache.glob("team-*.npz")):   # the rounds robots' team labels may refer to
            try:
                z = np.load(f)
                self.teams[int(f.stem.split("-", 1)[1])] = TeamTopics(int(f.stem.split("-", 1)[1]),
                                                                       str(z["vocab_hash"]), z["topic_word"])
            except (OSError, ValueError, KeyError) as e:
                log.warning("cache: skipping team topics %s (%s)", f, e)
        log.info("recovered %d robots from %s", len(self.latest), self.cache)

    def _recover_keyframe(self, robot: str, st: RobotState, key_seq: int) -> None:
        f = self.cache / f"{robot}.key.npz"
        if key_seq < 0 or not f.exists():
            return
        try:
            st.keyframes[key_seq] = Snapshot.load(f)
            st.key_seq = key_seq
        except ValueError as e:
            log.warning("cache: skipping keyframe %s (later deltas wait for the next keyframe)", e)

    # --- fusing --------------------------------------------------------------------------------------------
    def maybe_fuse(self) -> dict | None:
        now = self.clock()
        if self.dirty and now - self.last_fuse >= self.cfg.fuse_every_s:
            return self.fuse()
        return None

    def fuse(self) -> dict | None:
        if not self.latest:
            return None
        snaps = [self.latest[r] for r in sorted(self.latest)]  # fixed order: same snapshots → same map
        try:
            return self._fuse(snaps)
        except Exception:  # whatever fusion, scoring or writing throws, the node goes on receiving
            log.exception("fusion of %s failed", {s.robot: s.frame_index for s in snaps})
            self.counters["fusion_errors"] += 1
            self.last_fuse, self.dirty = self.clock(), False  # same inputs would fail again: wait for news
            return None

    def _default_fuse(self, snaps: list[Snapshot]):
        if not self.cfg.team_topics:
            return fuse_map(snaps, self.cfg.fusion_method, self.fusion)
        round_ = max([int(time.time() * 1000), *(r + 1 for r in self.teams)])  # increasing, also over restarts
        fused, team = fuse_with_reported_team_labels(snaps, self.teams, round_, self.cfg.fusion_method, self.fusion)
        self.teams[round_] = team
        for r in sorted(self.teams)[:-self.KEEP_TEAM_ROUNDS]:
            del self.teams[r]
            (self.cache / f"team-{r}.npz").unlink(missing_ok=True)
        np.savez(self.cache / f"team-{round_}.npz", topic_word=team.topic_word, vocab_hash=np.array(team.vocab_hash))
        if self.publish_team is not None:
            data = encode_team(team, self.cfg.mission)
            data = sign(data, self.node_key) if self.node_key is not None else data
            self.publish_team(data)
            self.bytes_out.append(len(data))
        return fused

    def _fuse(self, snaps: list[Snapshot]) -> dict:
        fused = self.fuse_fn(snaps, self.cfg.fusion_method) if self.fuse_fn is not None else self._default_fuse(snaps)
        self.last_fuse, self.dirty, self.fusions = self.clock(), False, self.fusions + 1
        result = {"fusion": self.fusions, "robots": len(snaps), "cells": int(len(fused.cell_ids)),
                  "labels": int(len(np.unique(fused.labels))) if len(fused.labels) else 0,
                  "frames": {s.robot: int(s.frame_index) for s in snaps}}
        if self.gt is not None:
            from eval.metrics import score_map
            score = score_map(fused.cell_ids, fused.labels, self.gt)
            result.update(ami=score.ami, nmi=score.nmi, scored_cells=score.n_cells)
        self.write_outputs(fused, result)
        self.last_result = result
        log.info("fused %s", {k: v for k, v in result.items() if k != "frames"})
        return result

    def report(self) -> dict:
        return {"mission": self.cfg.mission, "vocab_hash": self.vocab_hash, "counters": dict(self.counters),
                "bytes_per_robot": {r: {"messages": len(b), "bytes": int(sum(b)),
                                        "bytes_per_exchange": float(np.mean(b))}
                                    for r, b in sorted(self.bytes_in.items())},
                "team_topics": {"rounds_sent": len(self.bytes_out), "bytes_per_round": float(np.mean(self.bytes_out))
                                if self.bytes_out else 0.0,
                                **({"delivered": self.downlink.stats.sent, "dropped": self.downlink.stats.dropped}
                                   if self.downlink is not None else {}),
                                "robots_on_team_labels": sum(s.local_map.team_labels is not None
                                                             for s in self.latest.values())},
                "last_fusion": self.last_result}

    def write_outputs(self, fused, result: dict) -> None:
        np.savez_compressed(self.out / "fused.npz", cell_ids=fused.cell_ids, coords=fused.coords,
                            labels=fused.labels, robot=fused.robot, weights=fused.weights,
                            robots=np.array(fused.robots), method=np.array(fused.method))
        with open(self.out / "timeline.jsonl", "a") as f:
            f.write(json.dumps(dict(result, wall=time.time())) + "\n")
        write_json(self.out / "report.json", dict(self.report(), last_fusion=result))
        plot_fused(fused, result, self.out / "fused.png")


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda p: p.write_text(json.dumps(obj, indent=2)))  # readers never see half a report


def plot_fused(fused, result: dict, path: Path) -> None:
    """Top view of the deduplicated fused map, one colour per global label."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = fused.deduplicated() if hasattr(fused, "deduplicated") else fused
    fig, ax = plt.subplots(figsize=(5, 5))
    if len(d.cell_ids):
        ax.scatter(d.coords[:, 0], d.coords[:, 1], c=np.asarray(d.labels) % 20, cmap="tab20", vmin=0, vmax=19,
                   s=4, marker="s", linewidths=0)
    ax.set_aspect("equal")
    ami = f", AMI {result['ami']:.3f}" if "ami" in result else ""
    ax.set_title(f"fused map #{result['fusion']}: {result['robots']} robots, {result['cells']} cells{ami}",
                 fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)


def close_transport(session, sub) -> None:
    """Undeclare the subscriber (if any) and always close the session, even when undeclaring fails."""
    try:
        if sub is not None:
            sub.undeclare()
    finally:
        if session is not None:
            session.close()


def run_node(cfg: FleetConfig, out: str | Path, duration_s: float | None = None, ground_truth=None,
             ready_file: str | Path | None = None, fuse_fn: Callable | None = None,
             stop: threading.Event | None = None) -> FusionNode:
    """Serve until duration_s elapses, `stop` is set, or SIGINT/SIGTERM (main thread); a final fusion and the
    report always get written."""
    node = FusionNode(cfg, out, ground_truth=ground_truth, fuse_fn=fuse_fn)
    team_pub = None
    inbox: queue.Queue = queue.Queue(maxsize=10000)
    stop = stop or threading.Event()

    def on_sample(sample):
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            node.counters["inbox_full"] += 1

    def on_signal(*_):
        stop.set()

    main_thread = threading.current_thread() is threading.main_thread()
    old: dict = {}
    session = sub = None
    try:
        for s in (signal.SIGINT, signal.SIGTERM) if main_thread else ():
            old[s] = signal.signal(s, on_signal)
        session = open_session(cfg.transport, "node")
        sub = session.declare_subscriber(fleet_key(cfg.mission), on_sample)
        if cfg.team_topics:
            team_pub = session.declare_publisher(team_key(cfg.mission))
            node.downlink = BudgetedPublisher(team_pub.put, cfg.downlink_bytes_per_s, cfg.downlink_burst_bytes,
                                              "latest", max_delay_s=2.0)
            node.publish_team = node.downlink.publish
        if ready_file:
            Path(ready_file).write_text("ready\n")
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                key, payload = inbox.get(timeout=0.1)
                node.receive(key, payload)
            except queue.Empty:
                pass
            node.maybe_fuse()
    finally:
        try:
            node.publish_team = None   # the final fusion after the transport closes sends nothing
            try:
                if node.downlink is not None:
                    node.downlink.close()   # the newest round still waiting for the budget: up to 2 s
                if team_pub is not None:
                    team_pub.undeclare()
            finally:
                close_transport(session, sub)
            while not inbox.empty():
                node.receive(*inbox.get_nowait())
            if node.dirty:
                node.fuse()
            write_json(node.out / "report.json", node.report())
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    return node


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", required=True, help="fleet config JSON")
    ap.add_argument("--out", required=True, help="output folder (fused map, report, cache)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--gt", default=None, help="ground truth npz (cell_ids, classes); overrides the config")
    ap.add_argument("--ready-file", default=None, help="touched once subscribed (for scripts and tests)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s fuse %(levelname)s %(message)s")
    try:
        cfg = FleetConfig.load(args.fleet)
        gt = load_ground_truth(args.gt) if args.gt else None
    except ValueError as e:
        print(f"fuse.py: {e}", file=sys.stderr)
        return 2
    node = run_node(cfg, args.out, args.duration, gt, args.ready_file)
    print(json.dumps(node.report(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
