"""Onboard module: image + depth + pose + camera → (cell ids, per-cell topic distributions), saved as TorchScript and
as a torch.export program (`.pt2`) beside it, both with the same `shoal.json`.

It runs one frame's whole pipeline (backbone, words, back-projection, cell counts, neighbour counts,
encoder) with no project import at load time, so a robot needs only torch (and models/onboard.py) to run it.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import List, Tuple

import torch
from torch import nn

from models.backbone import BackboneConfig, load_backbone
from models.cells import _BITS, _OFF
from models.onboard import META_FILE, SCHEMA, load_onboard
from models.topic_model import TopicModel, encoder_input, refine_theta
from models.vocabulary import Vocabulary, backbone_input, cnn_input_mode
from models.words import WORD_KINDS, WordExtractor, WordsConfig, frame_words_tensor

__all__ = ["SCHEMA", "META_FILE", "OnboardTopicMap", "export_onboard", "export_program", "program_path",
           "onboard_metadata", "load_onboard", "frame_topics_eager"]
_B1, _B2 = 1 << _BITS, 1 << (2 * _BITS)   # models.cells packing as multipliers (ids = k0·B2 + k1·B1 + k2)


def _crop(t: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, C, ≥h, ≥w) → its top-left (B, C, h, w) as a copy. frame_words_tensor crops by a strided view, whose
    layout torch.export decides while tracing: that tied the program to sides that are multiples of the stride."""
    return t.index_select(2, torch.arange(h)).index_select(3, torch.arange(w))


class OnboardTopicMap(nn.Module):
    def __init__(self, model: TopicModel, vocab: Vocabulary, cell_size: float, neighbour_radius: int,
                 min_depth: float, max_depth: float, border_px: int,
                 kind_weights: Tuple[float, float, float] = (1.0, 1.0, 1.0)):
        super().__init__()
        self.backbone = load_backbone(BackboneConfig(cut=vocab.cfg.backbone_cut))
        mean, comps, centres = vocab.tensors()
        self.register_buffer("mean", mean)
        self.register_buffer("comps", comps)
        self.register_buffer("centres", centres)
        self.enc, self.mu = model.enc, model.mu
        # The cell count is data dependent (torch.export cannot branch on it), so an empty frame takes the same ops
        # and bn_mu is its eval-mode affine map: nn.BatchNorm1d's kernel tests the batch for emptiness.
        bn = model.bn_mu
        self.register_buffer("bn_shift", bn.running_mean.detach().clone())
        self.register_buffer("bn_scale", torch.rsqrt(bn.running_var.detach() + bn.eps))
        self.register_buffer("phi", model.topic_word().detach().clone())
        self.input_norm = model.cfg.input_norm
        self.doc_weight = model.cfg.document_weight
        self.refine_iters, self.border = model.cfg.refine_iters, border_px
        self.kind_weights: List[float] = [float(x) for x in kind_weights]   # WordsConfig.kind_weights
        self.stride = self.backbone.stride
        self.hue_bins, self.intensity_bins = vocab.cfg.hue_bins, vocab.cfg.intensity_bins
        self.sat_threshold = vocab.cfg.sat_threshold
        self.relative = vocab.cfg.colour_reference == "frame"
        self.cnn_input = cnn_input_mode(vocab.cfg)
        self.relative_range, self.chroma_threshold = vocab.cfg.relative_range, vocab.cfg.chroma_threshold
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
        x = (ui.double() - camera[2]) / camera[0] * z   # from the pixel the depth is read at (as backproject)
        y = (vi.double() - camera[3]) / camera[1] * z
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
        s = self.stride
        h, w = rgb.shape[0] // s, rgb.shape[1] // s
        feat = self.backbone(backbone_input(x, self.cnn_input))
        words = frame_words_tensor(_crop(feat, h, w), _crop(x, h * s, w * s), self.mean, self.comps,
                                   self.centres, s, self.hue_bins, self.intensity_bins,
                                   self.sat_threshold, self.relative, self.relative_range,
                                   self.chroma_threshold)[0]   # (3, h*w)
        cell, valid = self.cells_of_blocks(depth, pose, camera, h, w)
        keep = valid & (words[0] >= 0)
        cell_k = cell[keep]
        uniq, inv = torch.unique(cell_k, sorted=True, return_inverse=True)
        counts = torch.zeros(uniq.shape[0], self.V)
        ones = torch.ones(inv.shape[0])
        for r in range(3):
            counts.index_put_((inv, words[r][keep]), ones * self.kind_weights[r], accumulate=True)
        nb = self.neighbour_counts(uniq, counts) if self.radius > 0 else torch.zeros_like(counts)
        hid = self.enc(encoder_input(counts, nb, self.neighbour_input, self.input_norm))
        theta = torch.softmax((self.mu(hid) - self.bn_shift) * self.bn_scale, dim=1)
        docs = counts + self.doc_weight * nb if self.doc_weight != 0.0 else counts
        return uniq, refine_theta(self.phi, docs, theta, self.refine_iters)


def export_onboard(model: TopicModel, vocab: Vocabulary, cfg, path: str | Path, program: bool = True) -> Path:
    """Script and save the onboard module at `path` and, unless program=False, its torch.export program at
    program_path(path); cfg is a train.config.RobotConfig (cells settings). Returns `path`."""
    c = cfg.cells
    if tuple(cfg.words.kinds) != WORD_KINDS:
        raise ValueError(f"export: the onboard module counts every word kind; words.kinds={cfg.words.kinds} "
                         "is an evaluation switch only")
    model = copy.deepcopy(model).cpu().eval()   # shares layers with the onboard module, a CPU program: never flip
                                                # the caller's mode or device
    onboard = OnboardTopicMap(model, vocab, c.cell_size, c.neighbour_radius, c.min_depth, c.max_depth,
                              cfg.words.border_px, tuple(cfg.words.kind_weights))
    for p in onboard.parameters():
        p.requires_grad_(False)   # inference only: outputs are plain tensors
    mod = torch.jit.script(onboard)
    path = Path(path)
    if program and program_path(path) == path:
        raise ValueError(f"{path}: the TorchScript file must not end in .pt2, its program's suffix")
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {META_FILE: json.dumps(onboard_metadata(model, vocab, cfg, onboard.backbone))}
    mod.save(str(path), _extra_files=extra)
    if program:
        torch.export.save(export_program(onboard), program_path(path), extra_files=extra)
    return path


def program_path(path: str | Path) -> Path:
    """Where export_onboard writes the torch.export program of the TorchScript file `path`."""
    return Path(path).with_suffix(".pt2")


def export_program(onboard: OnboardTopicMap) -> torch.export.ExportedProgram:
    """torch.export of the module for any H×W of at least two blocks a side (depth float32 of the same size); the
    cell count stays symbolic (unbacked: torch.unique of the masked cells), as nothing branches on it."""
    s = onboard.stride
    H, W = torch.export.Dim("H", min=2 * s), torch.export.Dim("W", min=2 * s)
    example = (torch.zeros(3 * s, 4 * s, 3, dtype=torch.uint8), torch.zeros(3 * s, 4 * s),
               torch.eye(4, dtype=torch.float64), torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    return torch.export.export(onboard, example, dynamic_shapes=({0: H, 1: W}, {0: H, 1: W}, None, None))


def onboard_metadata(model: TopicModel, vocab: Vocabulary, cfg, backbone) -> dict:
    """What a user of the exported file must match: the vocabulary (its hash, as every descriptor carries), K, the
    cell grid and the backbone's input transform."""
    c = cfg.cells
    return {"schema": SCHEMA, "vocab_hash": vocab.hash, "vocab_size": vocab.size, "num_topics": model.cfg.num_topics,
            "cell_size": c.cell_size, "neighbour_radius": c.neighbour_radius, "min_depth": c.min_depth,
            "max_depth": c.max_depth, "border_px": cfg.words.border_px,
            "kind_weights": [float(x) for x in cfg.words.kind_weights],
            "backbone": {"cut": vocab.cfg.backbone_cut, "stride": backbone.stride,
                         "mean": (backbone.mean / 255).flatten().tolist(), "std": (backbone.std / 255).flatten().tolist()},
            "inputs": "rgb (H, W, 3) uint8, depth (H, W) metres, pose (4, 4) camera-to-world, camera (fx, fy, cx, cy)",
            "outputs": "packed cell ids (models.cells), theta (cells, K)"}


@torch.no_grad()
def frame_topics_eager(model: TopicModel, vocab: Vocabulary, cells, frame, backbone=None,
                       border_px: int = WordsConfig.border_px,
                       kind_weights: tuple = WordsConfig.kind_weights) -> Tuple:
    """The eager pipeline on one frame (what the onboard module must reproduce): (cell ids, θ) numpy."""
    from models.cell_counts import CellMap, count_frame_words
    words = WordExtractor(vocab, WordsConfig(cache_dir="", border_px=border_px, kind_weights=kind_weights), backbone)(frame)
    cm = CellMap(vocab.size, cells.cell_size, radius=cells.neighbour_radius)
    rows = cm.add(count_frame_words(words, frame, vocab.size, cells))
    was = model.training
    model.eval()
    x = torch.from_numpy(cm.dense(rows))
    nb = torch.from_numpy(cm.neighbour_counts(rows, cells.neighbour_radius))
    theta = model.map_theta(x, nb)
    model.train(was)
    return cm.ids[rows], theta.numpy()
