"""LightningModule: the topic model, its loss, the robot's cell map and the replay-buffer online updates."""
from __future__ import annotations

import logging
import warnings
from typing import Callable

import lightning as L
import numpy as np
import torch

from models.cell_counts import CellMap
from models.topic_model import TopicModel, expected_topic_word_counts, topics_used
from train.config import RobotConfig
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.teamtopics import TeamTopics, reinfer_with_team

# Lightning 2.6 builds torch pytree LeafSpecs, which torch 2.14 flags once per Trainer run: noise, not a fault of ours.
warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")

log = logging.getLogger(__name__)


class OnlineTopicModule(L.LightningModule):
    """Each training_step consumes one frame: accumulate its cells, then a few steps on a replay batch."""

    def __init__(self, vocab_size: int, vocab_hash: str, cfg: RobotConfig,
                 team_source: Callable[[], TeamTopics | None] | None = None):
        super().__init__()
        self.team_source = team_source   # the newest team topics a fusion sent back (fleet), or None
        self.automatic_optimization = False
        self.cfg, self.vocab_hash = cfg, vocab_hash
        torch.manual_seed(cfg.train.seed)
        self.model = TopicModel(vocab_size, cfg.model)
        self.cell_map = CellMap(vocab_size, cfg.cells.cell_size)
        self.rng = np.random.default_rng(cfg.train.seed)
        self.frames_seen = 0
        self.last_index, self.last_t = -1, 0.0
        self.stats = {"steps": 0, "nan_steps": 0, "no_depth_frames": 0, "bad_frames": 0,
                      "nan_feature_locations": 0, "resume_skipped": 0}
        self._good_state = None

    def configure_optimizers(self):
        t = self.cfg.train
        return torch.optim.Adam(self.model.parameters(), lr=t.lr, betas=(t.beta1, t.beta2))

    # --- one frame ---------------------------------------------------------------------------------------
    def training_step(self, batch: dict, batch_idx: int):
        if batch["position"] < self.frames_seen:  # replayed by a resumed loader: already in the map
            self.stats["resume_skipped"] += 1
            return None
        self.frames_seen = batch["position"] + 1
        self.last_index, self.last_t = batch["index"], batch["t"]
        self.stats["nan_feature_locations"] += int(batch["nan_skipped"])
        if batch["counts"] is None:
            self.stats["no_depth_frames" if batch["skip"] == "no_depth" else "bad_frames"] += 1
            return None
        rows = self.cell_map.add(batch["counts"])
        if len(self.cell_map) < self.cfg.train.min_cells:
            return None
        loss = None   # stays None with steps_per_frame=0 (mapping only) or when every step was rolled back
        for _ in range(self.cfg.train.steps_per_frame):
            loss = self.optimisation_step(self.sample_replay_batch(rows))
        if loss is not None:
            self.log("loss", loss, prog_bar=True, logger=False, on_step=True, batch_size=1)
        self.log("cells", float(len(self.cell_map)), prog_bar=True, logger=False, on_step=True, batch_size=1)
        return None

    def sample_replay_batch(self, newest_rows: np.ndarray) -> np.ndarray:
        """Rows mixing the newest frame's cells with uniformly drawn older cells."""
        t = self.cfg.train
        n_new = min(int(round(t.batch_cells * t.newest_fraction)), t.batch_cells)
        new = self.rng.choice(newest_rows, n_new, replace=len(newest_rows) < n_new)
        old = self.rng.integers(0, len(self.cell_map), t.batch_cells - n_new)
        return np.concatenate([new, old])

    def batch_tensors(self, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.from_numpy(self.cell_map.counts[rows])
        nb = torch.from_numpy(self.cell_map.neighbour_counts(rows, self.cfg.cells.neighbour_radius))
        return x, nb

    def model_state(self) -> list:
        """Copies of all weights and buffers (BatchNorm running stats change in a forward pass too)."""
        return [t.detach().clone() for t in self.model.state_dict().values()]

    def optimisation_step(self, rows: np.ndarray):
        """One Adam step; a non-finite loss or parameter rolls back to the state after the last good step."""
        opt = self.optimizers()
        if self._good_state is None:   # first step (or first after a resume): the current state is the good one
            self._good_state = self.model_state()
        self.model.train()
        x, nb = self.batch_tensors(rows)
        if not bool(self.model.decoder_ready):
            self.model.init_decoder(torch.from_numpy(self.cell_map.counts))
        out = self.model.loss(x, nb)
        if not torch.isfinite(out["loss"]):
            return self.rollback("loss", reset_optimiser=False)   # no update happened: Adam moments are intact
        opt.zero_grad()
        self.manual_backward(out["loss"])
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        opt.step()
        if not all(torch.isfinite(p).all() for p in self.model.parameters()):
            return self.rollback("parameters", reset_optimiser=True)   # the bad gradient is in the moments
        self._good_state = self.model_state()
        self.stats["steps"] += 1
        return out["loss"].detach()

    def rollback(self, what: str, reset_optimiser: bool):
        """Restore the weights and buffers of the last good step; count and log the skipped step."""
        self.stats["nan_steps"] += 1
        log.warning("robot %s: non-finite %s at frame %d; step skipped (%d so far)", self.cfg.robot, what,
                    self.frames_seen, self.stats["nan_steps"])
        for t, good in zip(self.model.state_dict().values(), self._good_state):
            t.copy_(good)
        if reset_optimiser:
            self.optimizers().optimizer.state.clear()
        return None

    # --- the local map and the snapshot ------------------------------------------------------------------
    @torch.no_grad()
    def cell_theta(self, chunk: int = 4096) -> torch.Tensor:
        """θ (M, K) of every mapped cell with the current encoder (eval mode: BN running stats)."""
        was = self.model.training
        self.model.eval()
        out = []
        for s in range(0, len(self.cell_map), chunk):
            rows = np.arange(s, min(s + chunk, len(self.cell_map)))
            out.append(self.model.map_theta(*self.batch_tensors(rows)))
        self.model.train(was)
        return torch.cat(out) if out else torch.zeros(0, self.model.K)

    @torch.no_grad()
    def make_snapshot(self) -> Snapshot:
        theta = self.cell_theta()
        counts = torch.from_numpy(self.cell_map.counts)
        tw = expected_topic_word_counts(self.model, counts, theta) if len(theta) else torch.zeros(self.model.K, self.model.V)
        extra = dict(self.stats, frames_seen=self.frames_seen, cells=len(self.cell_map),
                     topics_used=topics_used(theta), num_topics=self.model.K)
        team_labels, team_round = self.team_labels()
        return Snapshot(robot=self.cfg.robot, frame_index=int(self.last_index), t=float(self.last_t),
                        vocab_hash=self.vocab_hash, cell_size=self.cfg.cells.cell_size,
                        descriptor=TopicDescriptor(tw.numpy(), tw.sum(dim=1).numpy()),
                        local_map=LocalMap(self.cell_map.ids.copy(), self.cell_map.coords(),
                                           self.cell_map.counts.sum(axis=1), theta.numpy(), team_labels, team_round),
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
        m, c = self.cfg.model, self.cfg.cells
        docs = self.cell_map.documents(c.neighbour_radius, m.document_weight)
        return reinfer_with_team(docs, team).argmax(axis=1).astype(np.int64), int(team.round)

    # --- checkpoints: the cell map and counters travel with the Lightning checkpoint --------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        st = self.cell_map.state()
        checkpoint["shoal"] = {
            "vocab_hash": self.vocab_hash, "frames_seen": self.frames_seen, "last_index": self.last_index,
            "last_t": self.last_t, "stats": dict(self.stats), "rng": self.rng.bit_generator.state,
            "map_ids": torch.from_numpy(st["ids"]), "map_counts": torch.from_numpy(st["counts"]),
            "V": st["V"], "cell_size": st["cell_size"]}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        s = checkpoint.get("shoal")
        if s is None:
            raise ValueError("checkpoint has no shoal robot state (not written by train.online)")
        if s["vocab_hash"] != self.vocab_hash:
            raise ValueError(f"checkpoint vocabulary {s['vocab_hash']} does not match this run's {self.vocab_hash}")
        self.cell_map = CellMap.from_state({"ids": s["map_ids"].numpy(), "counts": s["map_counts"].numpy(),
                                            "V": s["V"], "cell_size": s["cell_size"]})
        self.frames_seen, self.last_index, self.last_t = s["frames_seen"], s["last_index"], s["last_t"]
        self.stats.update(s["stats"])
        self.rng.bit_generator.state = s["rng"]


def checkpoint_frames_seen(path) -> int:
    """Stream position a checkpoint resumes from (read before building the loader, to skip done frames)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return int(ck.get("shoal", {}).get("frames_seen", 0))
