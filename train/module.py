"""LightningModule: the topic model, its loss, the robot's cell map and the replay-buffer online updates."""
from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Callable

import lightning as L
import numpy as np
import torch

from models.cell_counts import CellMap
from models.topic_model import TopicModel, expected_topic_word_counts, topics_used
from train.config import RobotConfig, TrainConfig
from train.mapstore import MapJournal
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.teamtopics import TeamTopics, team_cell_labels

# Lightning 2.6 builds torch pytree LeafSpecs, which torch 2.14 flags once per Trainer run: noise, not a fault of ours.
warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")

log = logging.getLogger(__name__)
MAP_DIR = "map"   # the incremental cell-map files, beside the checkpoint


def sample_replay(rng: np.random.Generator, newest_rows: np.ndarray, num_cells: int, t: TrainConfig) -> np.ndarray:
    """A replay batch: rows mixing the newest frame's cells with uniformly drawn older cells."""
    n_new = min(int(round(t.batch_cells * t.newest_fraction)), t.batch_cells)
    new = rng.choice(newest_rows, n_new, replace=len(newest_rows) < n_new)
    old = rng.integers(0, num_cells, t.batch_cells - n_new)
    return np.concatenate([new, old])


class RobotAdam(torch.optim.Adam):
    """Adam without its per-step CUDA-graph capture check when every parameter is on the CPU (nothing can be
    captured there): with Lightning's NVML-based CUDA probe that check loads the NVML library at every step, ~0.2 ms
    of a ~4 ms step on a machine with a CUDA build of torch and no GPU."""

    def _accelerator_graph_capture_health_check(self) -> None:
        if any(p.device.type != "cpu" for g in self.param_groups for p in g["params"]):
            super()._accelerator_graph_capture_health_check()


class OnlineTopicModule(L.LightningModule):
    """Each training_step consumes one frame: accumulate its cells, then a few steps on a replay batch."""

    def __init__(self, vocab_size: int, vocab_hash: str, cfg: RobotConfig,
                 team_source: Callable[[], TeamTopics | None] | None = None, colour_bins: tuple[int, ...] = ()):
        super().__init__()
        self.team_source = team_source   # the newest team topics a fusion sent back (fleet), or None
        self.colour_bins = tuple(colour_bins)   # the vocabulary's colour words (hue + grey, intensity)
        self.automatic_optimization = False
        self.cfg, self.vocab_hash = cfg, vocab_hash
        torch.manual_seed(cfg.train.seed)
        self.model = TopicModel(vocab_size, cfg.model)
        self.cell_map = CellMap(vocab_size, cfg.cells.cell_size, radius=cfg.cells.neighbour_radius)
        self.journal: MapJournal | None = None   # set by train.online: incremental map checkpoints beside the ckpt
        self.rng = np.random.default_rng(cfg.train.seed)
        self._theta = np.zeros((0, cfg.model.num_topics), np.float32)   # every cell's θ as last re-inferred
        self._touched: list[np.ndarray] = []   # map rows the frames since the last snapshot touched
        self._next_refresh = 0                 # round-robin pointer over the map for bounded snapshots
        self._inferred = 0                     # rows [0, _inferred) hold a θ (cells come in row order)
        self.frames_seen = 0
        self.last_index, self.last_t = -1, 0.0
        self.stats = {"steps": 0, "nan_steps": 0, "no_depth_frames": 0, "bad_frames": 0,
                      "nan_feature_locations": 0, "resume_skipped": 0}
        self._good_state, self._state_refs = None, []   # last good step's weights and buffers; the live ones

    def configure_optimizers(self):
        t = self.cfg.train
        return RobotAdam(self.model.parameters(), lr=t.lr, betas=(t.beta1, t.beta2), foreach=True)

    # --- one frame ---------------------------------------------------------------------------------------
    def training_step(self, batch: dict, batch_idx: int):
        if batch.position < self.frames_seen:  # replayed by a resumed loader: already in the map
            self.stats["resume_skipped"] += 1
            return None
        self.frames_seen = batch.position + 1
        self.last_index, self.last_t = batch.index, batch.t
        self.stats["nan_feature_locations"] += int(batch.nan_skipped)
        if batch.counts is None:
            self.stats["no_depth_frames" if batch.skip == "no_depth" else "bad_frames"] += 1
            return None
        rows = self.cell_map.add(batch.counts)
        if self.journal is not None:
            self.journal.record(batch.counts)
        self._touched.append(rows)
        if len(self.cell_map) < self.cfg.train.min_cells:
            return None
        loss = None   # stays None with steps_per_frame=0 (mapping only) or when every step was rolled back
        for _ in range(self.cfg.train.steps_per_frame):
            loss = self.optimisation_step(self.sample_replay_batch(rows))
        if self.cfg.train.progress:   # only the progress bar reads these; a log call costs ~1 ms
            if loss is not None:
                self.log("loss", loss, prog_bar=True, logger=False, on_step=True, batch_size=1)
            self.log("cells", float(len(self.cell_map)), prog_bar=True, logger=False, on_step=True, batch_size=1)
        return None

    def sample_replay_batch(self, newest_rows: np.ndarray) -> np.ndarray:
        return sample_replay(self.rng, newest_rows, len(self.cell_map), self.cfg.train)

    def batch_tensors(self, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The rows' counts and neighbour counts, dense, on the model's device (the map itself stays in host
        memory: sparse, and as large as the mission)."""
        x = torch.from_numpy(self.cell_map.dense(rows)).to(self.device)
        nb = torch.from_numpy(self.cell_map.neighbour_counts(rows, self.cfg.cells.neighbour_radius)).to(self.device)
        return x, nb

    def keep_good_state(self) -> None:
        """Copy the weights and buffers (BatchNorm running stats change in a forward pass too) into the
        last-good-step buffers, allocated at the first step."""
        if self._good_state is None:
            self._state_refs = list(self.model.state_dict().values())   # the live tensors, by reference
            self._good_state = [t.detach().clone() for t in self._state_refs]
            return
        for good, t in zip(self._good_state, self._state_refs):
            good.copy_(t)

    def parameters_finite(self) -> bool:
        """One check over every parameter: the largest |value| of each tensor (NaN propagates) in one fused call,
        4× cheaper than concatenating them (a check per tensor cost ~5 % of a step)."""
        params = [p.detach() for p in self.model.parameters()]
        return bool(torch.isfinite(torch.stack(torch._foreach_norm(params, ord=float("inf")))).all())

    def optimisation_step(self, rows: np.ndarray):
        """One Adam step; a non-finite loss or parameter rolls back to the state after the last good step."""
        opt = self.optimizers()
        if self._good_state is None:   # first step (or first after a resume): the current state is the good one
            self.keep_good_state()
        if not self.model.training:   # train() walks every submodule: only after a snapshot's eval()
            self.model.train()
        x, nb = self.batch_tensors(rows)
        if not bool(self.model.decoder_ready):
            self.model.init_decoder(torch.from_numpy(self.cell_map.word_frequency())[None, :].to(self.device))
        out = self.model.loss(x, nb)
        if not torch.isfinite(out["loss"]):
            return self.rollback("loss", reset_optimiser=False)   # no update happened: Adam moments are intact
        opt.zero_grad()
        self.manual_backward(out["loss"])
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        opt.step()
        if not self.parameters_finite():
            return self.rollback("parameters", reset_optimiser=True)   # the bad gradient is in the moments
        self.keep_good_state()
        self.stats["steps"] += 1
        return out["loss"].detach()

    def rollback(self, what: str, reset_optimiser: bool):
        """Restore the weights and buffers of the last good step; count and log the skipped step."""
        self.stats["nan_steps"] += 1
        log.warning("robot %s: non-finite %s at frame %d; step skipped (%d so far)", self.cfg.robot, what,
                    self.frames_seen, self.stats["nan_steps"])
        for t, good in zip(self._state_refs, self._good_state):
            t.copy_(good)
        if reset_optimiser:
            self.optimizers().optimizer.state.clear()
        return None

    # --- the local map and the snapshot ------------------------------------------------------------------
    @torch.no_grad()
    def cell_theta(self, rows: np.ndarray | None = None, chunk: int = 4096) -> torch.Tensor:
        """θ (len(rows), K) of these mapped cells (default: all) with the current model (eval mode: BN running
        stats), on the CPU."""
        rows = np.arange(len(self.cell_map)) if rows is None else rows
        was = self.model.training
        self.model.eval()
        out = [self.model.map_theta(*self.batch_tensors(rows[s: s + chunk])).cpu()
               for s in range(0, len(rows), chunk)]
        self.model.train(was)
        return torch.cat(out) if out else torch.zeros(0, self.model.K)

    def rows_to_refresh(self, full: bool) -> np.ndarray:
        """Every row (final snapshot, or a map within the budget); else every never-inferred row (new cells, or
        all after a resume) plus rows touched since the last snapshot, topped up round-robin to `snapshot_cells`:
        a snapshot then costs what the frames since the last one brought, not what the map holds."""
        M, budget, done = len(self.cell_map), self.cfg.train.snapshot_cells, self._inferred
        if full or M <= budget:
            return np.arange(M)
        room = max(budget - (M - done), 0)
        touched = np.unique(np.concatenate(self._touched)) if self._touched else np.zeros(0, np.int64)
        touched = touched[touched < done][-room:] if room else touched[:0]
        extra = (self._next_refresh + np.arange(max(room - len(touched), 0))) % max(done, 1)
        self._next_refresh = int((self._next_refresh + len(extra)) % max(done, 1))
        return np.union1d(np.union1d(touched, extra), np.arange(done, M))

    def refresh_theta(self, full: bool) -> np.ndarray:
        M = len(self.cell_map)
        if len(self._theta) < M:
            grown = np.zeros((max(M, 2 * len(self._theta)), self.model.K), np.float32)
            grown[: len(self._theta)] = self._theta
            self._theta = grown
        rows = self.rows_to_refresh(full)
        self._theta[rows] = self.cell_theta(rows).numpy()
        self._touched, self._inferred = [], M
        return self._theta[:M]

    @torch.no_grad()
    def descriptor(self, theta: np.ndarray, full: bool) -> np.ndarray:
        """Expected topic-word counts (K, V) over the map; above the budget, over a uniform sample of cells scaled
        to the map's word total (its own RNG: snapshots never change training)."""
        M, budget = len(self.cell_map), self.cfg.train.snapshot_cells
        if M == 0:
            return np.zeros((self.model.K, self.model.V), np.float32)
        rows = np.arange(M)
        if not full and M > budget:
            rows = np.sort(np.random.default_rng([self.cfg.train.seed, self.frames_seen]).choice(M, budget, replace=False))
        counts = self.cell_map.csr(rows)
        tw = expected_topic_word_counts(self.model, counts, torch.from_numpy(theta[rows])).numpy()
        if len(rows) < M:
            tw *= self.cell_map.word_totals().sum() / max(float(counts.sum()), 1e-12)
        return tw

    @torch.no_grad()
    def make_snapshot(self, full: bool = True) -> Snapshot:
        """The robot's snapshot. full=False (periodic snapshots) bounds the work by `snapshot_cells` whatever the
        map's size: cells not refreshed keep the θ of their last inference."""
        theta = self.refresh_theta(full)
        tw = self.descriptor(theta, full)
        extra = dict(self.stats, frames_seen=self.frames_seen, cells=len(self.cell_map),
                     topics_used=topics_used(torch.from_numpy(theta)), num_topics=self.model.K)
        team_labels, team_round = self.team_labels()
        return Snapshot(robot=self.cfg.robot, frame_index=int(self.last_index), t=float(self.last_t),
                        vocab_hash=self.vocab_hash, cell_size=self.cfg.cells.cell_size,
                        descriptor=TopicDescriptor(tw, tw.sum(axis=1)),
                        local_map=LocalMap(self.cell_map.ids.copy(), self.cell_map.coords(),
                                           self.cell_map.word_totals(), theta.copy(), team_labels, team_round),
                        extra=extra).validate()

    def team_labels(self) -> tuple[np.ndarray | None, int]:
        """Every cell's team topic, re-inferred with the newest team topics a fusion sent (None, -1 without)."""
        team = self.team_source() if self.team_source is not None else None
        if team is None or len(self.cell_map) == 0:
            return None, -1
        if team.vocab_hash != self.vocab_hash or team.topic_word.shape[1] != self.model.V:
            log.warning("robot %s: team topics of round %d are for another vocabulary; ignored", self.cfg.robot,
                        team.round)
            return None, -1
        if self.cfg.robot in team.translations and team.colour_bins != self.colour_bins:
            log.warning("robot %s: team topics of round %d translate colour blocks %s, this vocabulary's are %s "
                        "(the node's fusion.colour_bins); ignored", self.cfg.robot, team.round, team.colour_bins,
                        self.colour_bins)
            return None, -1
        m, c = self.cfg.model, self.cfg.cells
        docs = team.documents_for(self.cfg.robot, self.cell_map.documents(c.neighbour_radius, m.team_document_weight))
        labels = team_cell_labels(docs, team, self.cell_map.ids, m.team_label_smoothing)
        return labels.astype(np.int64), int(team.round)

    # --- checkpoints: the cell map and counters travel with the Lightning checkpoint --------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        s = {"vocab_hash": self.vocab_hash, "frames_seen": self.frames_seen, "last_index": self.last_index,
             "last_t": self.last_t, "stats": dict(self.stats), "rng": self.rng.bit_generator.state,
             "V": self.cell_map.V, "cell_size": self.cell_map.cell_size}
        if self.journal is not None:   # only what changed since the last checkpoint is written
            s["map_files"] = self.journal.save(self.cell_map, self.frames_seen)
        else:
            s["map_state"] = self.cell_map.state()
        checkpoint["shoal"] = s

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        s = checkpoint.get("shoal")
        if s is None:
            raise ValueError("checkpoint has no shoal robot state (not written by train.online)")
        if s["vocab_hash"] != self.vocab_hash:
            raise ValueError(f"checkpoint vocabulary {s['vocab_hash']} does not match this run's {self.vocab_hash}")
        if "map_files" in s and self.journal is None:
            raise ValueError("checkpoint keeps its cell map in files beside it: load it through train.online")
        self.cell_map = checkpoint_cell_map(s, self.journal)
        self.frames_seen, self.last_index, self.last_t = s["frames_seen"], s["last_index"], s["last_t"]
        self.stats.update(s["stats"])
        self.rng.bit_generator.state = s["rng"]


def checkpoint_cell_map(s: dict, journal: MapJournal | None) -> CellMap:
    """The cell map of a checkpoint's shoal state: its files (through `journal`) or the state stored inline."""
    if "map_files" in s:
        return journal.load(s["map_files"], int(s["V"]), float(s["cell_size"]))
    if "map_ids" in s:   # written before the sparse map: dense counts inline
        return CellMap.from_state({"ids": s["map_ids"].numpy(), "counts": s["map_counts"].numpy(), "V": s["V"],
                                   "cell_size": s["cell_size"]})
    return CellMap.from_state(dict(s["map_state"], V=s["V"], cell_size=s["cell_size"]))


def load_robot_map(ckpt_path) -> CellMap:
    """A finished (or stopped) robot's cell map, from its checkpoint and the map files beside it."""
    ckpt_path = Path(ckpt_path)
    s = torch.load(ckpt_path, map_location="cpu", weights_only=False)["shoal"]
    return checkpoint_cell_map(s, MapJournal(ckpt_path.parent / MAP_DIR))


def checkpoint_frames_seen(path) -> int:
    """Stream position a checkpoint resumes from (read before building the loader, to skip done frames)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return int(ck.get("shoal", {}).get("frames_seen", 0))
