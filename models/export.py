"""TorchScript onboard module: image + depth + pose + camera → (cell ids, per-cell topic distributions).

It runs one frame's whole pipeline (backbone, words, back-projection, cell counts, neighbour counts,
encoder) with no project import at load time, so a robot needs only torch to run it.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Tuple

import torch
from torch import nn

from models.backbone import BackboneConfig, load_backbone
from models.cells import _BITS, _OFF
from models.topic_model import TopicModel, encoder_input, refine_theta
from models.vocabulary import Vocabulary
from models.words import WordExtractor, WordsConfig, frame_words_tensor

SCHEMA, META_FILE = "shoal-onboard/1", "shoal.json"   # metadata stored inside the TorchScript archive
_B1, _B2 = 1 << _BITS, 1 << (2 * _BITS)   # models.cells packing as multipliers (ids = k0·B2 + k1·B1 + k2)


class OnboardTopicMap(nn.Module):
    def __init__(self, model: TopicModel, vocab: Vocabulary, cell_size: float, neighbour_radius: int,
                 min_depth: float, max_depth: float, border_px: int):
        super().__init__()
        self.backbone = load_backbone(BackboneConfig(cut=vocab.cfg.backbone_cut))
        mean, comps, centres = vocab.tensors()
        self.register_buffer("mean", mean)
        self.register_buffer("comps", comps)
        self.register_buffer("centres", centres)
        self.enc, self.mu, self.bn_mu = model.enc, model.mu, model.bn_mu
        self.register_buffer("phi", model.topic_word().detach().clone())
        self.input_norm = model.cfg.input_norm
        self.doc_weight = model.cfg.document_weight
        self.refine_iters, self.border = model.cfg.refine_iters, border_px
        self.stride = self.backbone.stride
        self.hue_bins, self.intensity_bins = vocab.cfg.hue_bins, vocab.cfg.intensity_bins
        self.sat_threshold = vocab.cfg.sat_threshold
        self.V, self.neighbour_input = vocab.size, model.cfg.neighbour_input
        self.cell_size, self.radius = cell_size, neighbour_radius
        self.min_depth, self.max_depth = min_depth, max_depth
        self.off, self.b1, self.b2 = _OFF, _B1, _B2
        self.eval()

    def cells_of_blocks(self, depth: torch.Tensor, pose: torch.Tensor, camera: torch.Tensor, h: int, w: int
                        ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Packed cell id of every block centre and its depth-valid mask (as data.geometry.backproject)."""
        off = (self.stride - 1) / 2.0
        us = torch.arange(w, dtype=torch.float64) * self.stride + off
        vs = torch.arange(h, dtype=torch.float64) * self.stride + off
        vv, uu = torch.meshgrid(vs, us, indexing="ij")
        u, v = uu.reshape(-1), vv.reshape(-1)
        ui = torch.clamp(torch.round(u).long(), 0, depth.shape[1] - 1)
        vi = torch.clamp(torch.round(v).long(), 0, depth.shape[0] - 1)
        z = depth[vi, ui].double()
        valid = torch.isfinite(z) & (z > 0) & (z >= self.min_depth) & (z <= self.max_depth)
        valid &= (u >= self.border) & (u < depth.shape[1] - self.border) & (v >= self.border) & \
            (v < depth.shape[0] - self.border)   # as models.words.inside_border
        z = torch.where(valid, z, torch.zeros_like(z))
        x = (u - camera[2]) / camera[0] * z
        y = (v - camera[3]) / camera[1] * z
        pts = torch.stack([x, y, z, torch.ones_like(z)], dim=1) @ pose.double().t()
        keys = torch.floor(pts[:, :3] / self.cell_size).long() + self.off
        return keys[:, 0] * self.b2 + keys[:, 1] * self.b1 + keys[:, 2], valid

    def neighbour_counts(self, uniq: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(counts)
        k0, k1, k2 = uniq // self.b2, (uniq // self.b1) % self.b1, uniq % self.b1
        for axis in range(3):
            for d in range(1, self.radius + 1):
                for s in [-1, 1]:
                    a0 = k0 + s * d if axis == 0 else k0
                    a1 = k1 + s * d if axis == 1 else k1
                    a2 = k2 + s * d if axis == 2 else k2
                    nid = a0 * self.b2 + a1 * self.b1 + a2
                    pos = torch.clamp(torch.searchsorted(uniq, nid), 0, uniq.shape[0] - 1)
                    hit = uniq[pos] == nid
                    out += torch.where(hit[:, None], counts[pos], torch.zeros_like(counts))
        return out

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor, pose: torch.Tensor, camera: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        """rgb (H, W, 3) uint8, depth (H, W) float metres, pose (4, 4) camera-to-world, camera (fx, fy, cx, cy)."""
        x = rgb.permute(2, 0, 1).unsqueeze(0).float()
        feat = self.backbone(x)
        words = frame_words_tensor(feat, x, self.mean, self.comps, self.centres, self.stride, self.hue_bins,
                                   self.intensity_bins, self.sat_threshold)[0]          # (3, h*w)
        h, w = rgb.shape[0] // self.stride, rgb.shape[1] // self.stride
        cell, valid = self.cells_of_blocks(depth, pose, camera, h, w)
        keep = valid & (words[0] >= 0)
        cell_k = cell[keep]
        uniq, inv = torch.unique(cell_k, sorted=True, return_inverse=True)
        counts = torch.zeros(uniq.shape[0], self.V)
        ones = torch.ones(inv.shape[0])
        for r in range(3):
            counts.index_put_((inv, words[r][keep]), ones, accumulate=True)
        nb = self.neighbour_counts(uniq, counts) if self.radius > 0 else torch.zeros_like(counts)
        if uniq.shape[0] == 0:
            return uniq, torch.zeros(0, self.mu.out_features)
        hid = self.enc(encoder_input(counts, nb, self.neighbour_input, self.input_norm))
        theta = torch.softmax(self.bn_mu(self.mu(hid)), dim=1)
        docs = counts + self.doc_weight * nb if self.doc_weight != 0.0 else counts
        return uniq, refine_theta(self.phi, docs, theta, self.refine_iters)


def export_onboard(model: TopicModel, vocab: Vocabulary, cfg, path: str | Path) -> Path:
    """Script and save the onboard module; cfg is a train.config.RobotConfig (cells settings)."""
    c = cfg.cells
    model = copy.deepcopy(model).eval()   # the onboard module shares layers with it: never flip the caller's mode
    onboard = OnboardTopicMap(model, vocab, c.cell_size, c.neighbour_radius, c.min_depth, c.max_depth,
                              cfg.words.border_px)
    for p in onboard.parameters():
        p.requires_grad_(False)   # inference only: outputs are plain tensors
    mod = torch.jit.script(onboard)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = onboard_metadata(model, vocab, cfg, onboard.backbone)
    mod.save(str(path), _extra_files={META_FILE: json.dumps(meta)})
    return path


def onboard_metadata(model: TopicModel, vocab: Vocabulary, cfg, backbone) -> dict:
    """What a user of the exported file must match: the vocabulary (its hash, as every descriptor carries), K, the
    cell grid and the backbone's input transform."""
    c = cfg.cells
    return {"schema": SCHEMA, "vocab_hash": vocab.hash, "vocab_size": vocab.size, "num_topics": model.cfg.num_topics,
            "cell_size": c.cell_size, "neighbour_radius": c.neighbour_radius, "min_depth": c.min_depth,
            "max_depth": c.max_depth, "border_px": cfg.words.border_px,
            "backbone": {"cut": vocab.cfg.backbone_cut, "stride": backbone.stride,
                         "mean": (backbone.mean / 255).flatten().tolist(), "std": (backbone.std / 255).flatten().tolist()},
            "inputs": "rgb (H, W, 3) uint8, depth (H, W) metres, pose (4, 4) camera-to-world, camera (fx, fy, cx, cy)",
            "outputs": "packed cell ids (models.cells), theta (cells, K)"}


def load_onboard(path: str | Path, expect_vocab_hash: str | None = None):
    """(scripted module, metadata) of an exported file; refuses a file of another schema or vocabulary."""
    extra = {META_FILE: ""}
    mod = torch.jit.load(str(path), _extra_files=extra)
    if not extra[META_FILE]:
        raise ValueError(f"{path}: no {META_FILE} inside — not a shoal onboard export (or one older than {SCHEMA})")
    meta = json.loads(extra[META_FILE])
    if meta.get("schema") != SCHEMA:
        raise ValueError(f"{path}: schema {meta.get('schema')!r}, this shoal reads {SCHEMA!r}")
    if expect_vocab_hash is not None and meta["vocab_hash"] != expect_vocab_hash:
        raise ValueError(f"{path}: vocabulary {meta['vocab_hash']}, expected {expect_vocab_hash}")
    return mod, meta


@torch.no_grad()
def frame_topics_eager(model: TopicModel, vocab: Vocabulary, cells, frame, backbone=None,
                       border_px: int = WordsConfig.border_px) -> Tuple:
    """The eager pipeline on one frame (what the onboard module must reproduce): (cell ids, θ) numpy."""
    from models.cell_counts import CellMap, count_frame_words
    words = WordExtractor(vocab, WordsConfig(cache_dir="", border_px=border_px), backbone)(frame)
    cm = CellMap(vocab.size, cells.cell_size, radius=cells.neighbour_radius)
    rows = cm.add(count_frame_words(words, frame, vocab.size, cells))
    was = model.training
    model.eval()
    x = torch.from_numpy(cm.dense(rows))
    nb = torch.from_numpy(cm.neighbour_counts(rows, cells.neighbour_radius))
    theta = model.map_theta(x, nb)
    model.train(was)
    return cm.ids[rows], theta.numpy()
