"""The fusion node (its command: eval/node/serve.py, `shoal-fuse`).

Subscribes to every robot's snapshot messages, keeps the newest snapshot per robot (by frame index, never going
backwards), rejects bad messages with a logged reason and a counter, persists what it accepted under DIR/cache so
a restarted node recovers the same fused map, and fuses with CLEAR every `fuse_every_s` (or on each update),
writing DIR/fused.npz, DIR/fused.png, DIR/report.json and one line per fusion in DIR/timeline.jsonl (and, given a
recorder — eval/recording.py's MissionRecorder, `shoal-fuse --rerun PATH` — the fused map and metrics to a Rerun
recording at the node's clock, seconds since it started).
The transport-free core (FusionNode.receive/fuse) is what the fault tests drive byte by byte; admission, the cache
and the outputs are each their own module (admission.py, cache.py, outputs.py beside this file).
"""
from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections import Counter, defaultdict, deque
from pathlib import Path
from typing import Callable

import numpy as np

from eval.fusion import fuse_snapshots, fuse_with_reported_team_labels
from eval.methods import FusionConfig
from eval.metrics import load_ground_truth, score_map
from eval.node.admission import REJECT_REASONS, Admission, Mission, Verdict
from eval.node.cache import NodeCache
from eval.node.outputs import write_fusion, write_json
from models.device import resolve_device
from train.fleet.auth import check_keys, sign
from train.fleet.config import FleetConfig
from train.fleet.downlink import encode_team
from train.fleet.transport import BudgetedPublisher, fleet_key, open_session, robot_from_key, team_key
from train.snapshot import Snapshot

log = logging.getLogger("shoal.fuse")


class FusionNode:
    """Admission (eval/node/admission.py) → newest snapshot per robot, cached (eval/node/cache.py) → fusion every
    `fuse_every_s` → outputs (eval/node/outputs.py)."""
    KEEP_KEYFRAMES = 2  # per robot: a delta that arrives after the next keyframe can still be decoded
    KEEP_TEAM_ROUNDS = 8  # team topics of this many past delivered rounds: robots' team labels refer to one of them

    def __init__(self, cfg: FleetConfig, out_dir: str | Path, clock: Callable[[], float] = time.monotonic,
                 fuse_fn: Callable | None = None, ground_truth=None, publish_team: Callable[[bytes], None] | None = None,
                 recorder=None):
        """fuse_fn(snaps, method) → FusedMap replaces the default fusion (tests); the default, with
        cfg.team_topics, also makes each round's team topics and hands their message to publish_team.
        recorder (a MissionRecorder) gets every fusion's map and metrics; the node closes it (close_recording)."""
        self.cfg, self.out, self.clock, self.fuse_fn = cfg, Path(out_dir), clock, fuse_fn
        self.fusion = FusionConfig.from_dict(cfg.fusion)   # unknown or bad settings fail here, at start,
        resolve_device(self.fusion.device, "fusion.device")   # as does a GPU this machine lacks
        check_keys(cfg.auth, "the fusion node")             # so do missing keys and mission parameters
        self.mission = Mission.from_config(cfg)
        self.admission = Admission(cfg, self.mission, clock)
        self.keys = self.admission.keys
        if self.keys is not None and cfg.team_topics:
            self.keys.node_private()   # a missing node key fails here, at start; each round reads it anew
        self.publish_team = publish_team
        self.downlink: BudgetedPublisher | None = None   # run_node's budgeted team-topics sender (counted)
        self.bytes_out: list[int] = []
        self.cache = NodeCache(self.out / "cache")
        self.gt = ground_truth if ground_truth is not None else (
            load_ground_truth(cfg.ground_truth) if cfg.ground_truth else None)
        self.counters: Counter = Counter()
        self.bytes_in: dict[str, list[int]] = defaultdict(list)
        self.last_fuse, self.fusions = -np.inf, 0
        self.last_result: dict | None = None
        rec = self.cache.recover(self.mission, clock())
        self.admission.robots, self.latest, self.teams = rec.robots, rec.latest, rec.teams
        # Rounds that really went out. Under a downlink budget most rounds are replaced before they leave, so
        # keeping the last rounds *made* would evict the older ones that robots actually hold (seen in the fleet
        # demo at 1 kbit/s: every robot's team labels fell back to its own topics).
        self.delivered: deque[int] = deque(sorted(rec.teams)[-self.KEEP_TEAM_ROUNDS:], maxlen=self.KEEP_TEAM_ROUNDS)
        self._waiting: dict[bytes, int] = {}   # message → round, until the downlink puts it on the wire
        self._team_lock = threading.Lock()
        self.dirty = bool(self.latest)
        self.recorder, self.t0 = recorder, clock()
        self._recorded_bytes = (0, 0)   # bytes up / down already counted in the recording

    @property
    def robots(self):
        return self.admission.robots

    @property
    def vocab_hash(self) -> str | None:
        return self.mission.vocab_hash

    # --- receiving -----------------------------------------------------------------------------------------
    def receive(self, key: str, payload: bytes) -> Verdict:
        try:
            j = self.admission.judge(key, bytes(payload), self.latest)
            if j.snapshot is not None:
                self.store(j)
            v = j.verdict
        except Exception as e:  # a header field of the wrong type, say: one bad message, never a dead node
            v = Verdict(False, "malformed", robot_from_key(key), f"{type(e).__name__}: {e}")
        self.counters[v.reason] += 1
        if v.reason in REJECT_REASONS:
            log.warning("rejected message on %s: %s (%s)", key, v.reason, v.detail)
        return v

    def reload_keys(self) -> None:
        """Read every key file again at its next use (SIGHUP; a changed file is read again anyway)."""
        if self.keys is not None:
            self.keys.forget()
            self.counters["key_reloads"] += 1
            log.info("key files will be read again (SIGHUP)")

    def store(self, j) -> None:
        """A decoded message's keyframe (for later deltas) and, if accepted, its snapshot: in memory and on disk."""
        robot, snap = j.verdict.robot, j.snapshot
        state = self.robots[robot]
        if j.keyframe_seq is not None:
            state.keyframes[j.keyframe_seq] = snap
            for s in sorted(state.keyframes)[:-self.KEEP_KEYFRAMES]:
                del state.keyframes[s]
            if j.keyframe_seq > state.key_seq:
                self.cache.save_keyframe(robot, snap)
                state.key_seq = j.keyframe_seq
                self.cache.save_state(self.mission, self.robots)
        self.bytes_in[robot].append(j.size)
        if j.verdict.accepted:
            self.latest[robot] = snap
            self.mission.fix(snap)
            self.cache.save_snapshot(snap)
            self.cache.save_state(self.mission, self.robots)
            self.dirty = True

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
            return fuse_snapshots(snaps, self.cfg.fusion_method, self.fusion)   # the robots' own topics only
        round_ = max([int(time.time() * 1000), *(r + 1 for r in self.teams)])  # increasing, also over restarts
        fused, team = fuse_with_reported_team_labels(snaps, self.teams, round_, self.cfg.fusion_method, self.fusion)
        self.teams[round_] = team
        self.cache.save_team(team)
        if self.publish_team is not None:
            data = encode_team(team, self.cfg.mission)
            data = sign(data, self.keys.node_private()) if self.keys is not None else data   # the newest pair
            if self.downlink is None:
                self.delivered.append(round_)   # an unbudgeted publisher sends at once
            else:
                with self._team_lock:
                    self._waiting = {d: r for d, r in list(self._waiting.items())[-3:]}  # older ones were replaced
                    self._waiting[data] = round_
            self.publish_team(data)
            self.bytes_out.append(len(data))
        self.prune_team_rounds(snaps)
        return fused

    def attach_downlink(self, put: Callable[[bytes], None], rate: float | None, burst: float,
                        max_delay_s: float = 2.0) -> None:
        """Send team topics through a budgeted 'latest' sender that tells the node which rounds went out."""
        def put_and_record(data: bytes) -> None:
            put(data)
            with self._team_lock:
                r = self._waiting.pop(data, None)
                if r is not None:
                    self.delivered.append(r)
        self.downlink = BudgetedPublisher(put_and_record, rate, burst, "latest", max_delay_s=max_delay_s)
        self.publish_team = self.downlink.publish

    def prune_team_rounds(self, snaps: list[Snapshot]) -> None:
        """Keep the rounds a robot can still name: the newest, the last KEEP_TEAM_ROUNDS delivered, and every round
        a robot's latest snapshot is labelled with (at most one per robot, so memory stays bounded)."""
        named = {s.local_map.team_round for s in snaps if s.local_map.team_labels is not None}
        with self._team_lock:
            keep = set(self.delivered) | named | {max(self.teams)}
        for r in [r for r in self.teams if r not in keep]:
            del self.teams[r]
            self.cache.drop_team(r)

    def _fuse(self, snaps: list[Snapshot]) -> dict:
        fused = self.fuse_fn(snaps, self.cfg.fusion_method) if self.fuse_fn is not None else self._default_fuse(snaps)
        self.last_fuse, self.dirty, self.fusions = self.clock(), False, self.fusions + 1
        result = {"fusion": self.fusions, "robots": len(snaps), "cells": int(len(fused.cell_ids)),
                  "labels": int(len(np.unique(fused.labels))) if len(fused.labels) else 0,
                  "frames": {s.robot: int(s.frame_index) for s in snaps}}
        if self.gt is not None:
            score = score_map(fused.cell_ids, fused.labels, self.gt)
            result.update(ami=score.ami, nmi=score.nmi, scored_cells=score.n_cells)
        write_fusion(self.out, fused, result, self.report())
        self.record(fused, result, snaps[0].cell_size)
        self.last_result = result
        log.info("fused %s", {k: v for k, v in result.items() if k != "frames"})
        return result

    def record(self, fused, result: dict, cell_size: float) -> None:
        """This fusion in the recording: the map, cells, bytes up / down since the last fusion, team topics, AMI.
        A recording that fails is logged and counted, never fatal."""
        if self.recorder is None:
            return
        try:
            up, down = sum(sum(b) for b in self.bytes_in.values()), sum(self.bytes_out)
            t = self.clock() - self.t0
            self.recorder.log_fused(t, fused, cell_size)
            topics = self.teams[max(self.teams)].num_topics if self.cfg.team_topics and self.teams else result["labels"]
            metrics = {"cells_mapped": result["cells"], "bytes_up": up - self._recorded_bytes[0],
                       "bytes_down": down - self._recorded_bytes[1], "team_topics": topics,
                       **({"ami": result["ami"]} if "ami" in result else {})}
            for name, value in metrics.items():
                self.recorder.log_metric(t, name, value)
            self._recorded_bytes = (up, down)
        except Exception:
            log.exception("recording fusion %d failed", self.fusions)
            self.counters["recording_errors"] += 1

    def close_recording(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None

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
                                                             for s in self.latest.values()),
                                "robots_on_known_rounds": sum(s.local_map.team_labels is not None
                                                              and s.local_map.team_round in self.teams
                                                              for s in self.latest.values())},
                "last_fusion": self.last_result}


def _close_transport(session, sub) -> None:
    """Undeclare the subscriber (if any) and always close the session, even when undeclaring fails."""
    try:
        if sub is not None:
            sub.undeclare()
    finally:
        if session is not None:
            session.close()


def run_node(cfg: FleetConfig, out: str | Path, duration_s: float | None = None, ground_truth=None,
             ready_file: str | Path | None = None, fuse_fn: Callable | None = None,
             stop: threading.Event | None = None, recorder=None) -> FusionNode:
    """Serve until duration_s elapses, `stop` is set, or SIGINT/SIGTERM (main thread; SIGHUP re-reads the key
    files); a final fusion and the report always get written (and the recorder, if any, closed)."""
    node = FusionNode(cfg, out, ground_truth=ground_truth, fuse_fn=fuse_fn, recorder=recorder)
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

    handlers = {signal.SIGINT: on_signal, signal.SIGTERM: on_signal, signal.SIGHUP: lambda *_: node.reload_keys()}

    main_thread = threading.current_thread() is threading.main_thread()
    old: dict = {}
    session = sub = None
    try:
        for s, handler in handlers.items() if main_thread else ():
            old[s] = signal.signal(s, handler)
        session = open_session(cfg.transport, "node")
        sub = session.declare_subscriber(fleet_key(cfg.mission), on_sample)
        if cfg.team_topics:
            team_pub = session.declare_publisher(team_key(cfg.mission))
            node.attach_downlink(team_pub.put, cfg.downlink_bytes_per_s, cfg.downlink_burst_bytes)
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
                _close_transport(session, sub)
            while not inbox.empty():
                node.receive(*inbox.get_nowait())
            if node.dirty:
                node.fuse()
            write_json(node.out / "report.json", node.report())
        finally:
            node.close_recording()
            for s, h in old.items():
                signal.signal(s, h)
    return node
