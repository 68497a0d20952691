"""Frame → visual words: one visual, one hue and one intensity word per stride×stride block of the image.

Words per frame are cached under cache/words/<features version>/<vocab hash>/, keyed by a hash of the image bytes, so reruns
and the single robot that replays every stream reuse them.
"""
from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import numpy as np
import torch

from data.atomic_files import atomic_write_bytes
from data.geometry import pixel_grid
from data.types import Frame
from models.backbone import FEATURES_VERSION, Backbone, BackboneConfig, load_backbone
from models.vocabulary import (Vocabulary, backbone_input, block_hsv, cnn_input_mode, colour_word_ids,
                               relative_colour_ids, visual_word_ids)


WORD_KINDS = ("visual", "hue", "intensity")   # the rows of a frame's word grid, in this order


@dataclass(frozen=True)
class WordsConfig:
    batch_frames: int = 4            # frames per backbone call (batching is ~2x cheaper per frame on CPU)
    cache_dir: str = "cache/words"   # "" disables the cache
    threads: int = 1                 # 2 threads only pay on a quiet machine: under load torch spin-waits (measured 20x slower)
    border_px: int = 24              # blocks whose centre is this close to the image edge give no words: there the CNN
                                     # sees zero padding and the view is most oblique (a per-robot viewing leak: docs/decisions/model-levers.md)
    kinds: tuple = WORD_KINDS        # which of each block's words the robot counts (an ablation switch:
                                     # docs/decisions/camera-invariant-words.md); the cache keeps all three
    kind_weights: tuple = (1.0, 1.0, 1.0)   # what one word of each kind (WORD_KINDS order) counts in a cell

    def __post_init__(self):
        bad = [k for k in self.kinds if k not in WORD_KINDS]
        if bad or not self.kinds or len(set(self.kinds)) != len(self.kinds):
            raise ValueError(f"WordsConfig.kinds must be distinct names from {WORD_KINDS}, got {self.kinds!r}")
        w = self.kind_weights
        if (len(w) != len(WORD_KINDS) or not all(isinstance(x, (int, float)) and 0.0 <= x <= 1e3 for x in w)
                or max(w) <= 0.0):
            raise ValueError(f"WordsConfig.kind_weights must be {len(WORD_KINDS)} weights in [0, 1000], not all "
                             f"zero, got {w!r}")

    @property
    def weighted(self) -> bool:
        return tuple(float(x) for x in self.kind_weights) != (1.0, 1.0, 1.0)


@dataclass
class Words:
    """Words of one frame: pixel centres (N, 2) (u, v) and word ids (N,) int64 in [0, V)."""
    pixels: np.ndarray
    ids: np.ndarray
    nan_skipped: int = 0     # feature locations dropped because the backbone gave non-finite values
    weights: Optional[np.ndarray] = None   # (N,) what each word counts (None: one each; WordsConfig.kind_weights)


def frame_words_tensor(feat: torch.Tensor, rgb: torch.Tensor, mean: torch.Tensor, comps: torch.Tensor,
                       centres: torch.Tensor, stride: int, hue_bins: int, intensity_bins: int,
                       sat_threshold: float, relative: bool = False, relative_range: float = 0.5,
                       chroma_threshold: float = 0.04) -> torch.Tensor:
    """(B, C, h, w) features + (B, 3, H, W) image → (B, 3, h*w) word ids (visual, hue, intensity); -1 = none.
    relative: colour words relative to the frame's median colour (VocabConfig.colour_reference "frame")."""
    B, C, h, w = feat.shape
    h = min(h, rgb.shape[2] // stride)
    w = min(w, rgb.shape[3] // stride)
    f = feat[:, :, :h, :w].permute(0, 2, 3, 1).reshape(-1, C)
    vis = visual_word_ids(f, mean, comps, centres)
    crop = rgb[:, :, : h * stride, : w * stride]
    if relative:
        hue, inten = relative_colour_ids(crop, stride, centres.shape[0], hue_bins, intensity_bins, relative_range,
                                         chroma_threshold)
    else:
        hsv = block_hsv(crop, stride).permute(0, 2, 3, 1).reshape(-1, 3)
        hue, inten = colour_word_ids(hsv, centres.shape[0], hue_bins, intensity_bins, sat_threshold)
    bad = vis < 0
    hue = torch.where(bad, torch.full_like(hue, -1), hue)
    inten = torch.where(bad, torch.full_like(inten, -1), inten)
    return torch.stack([vis, hue, inten], dim=1).reshape(B, h * w, 3).permute(0, 2, 1)


def inside_border(pixels: np.ndarray, width: int, height: int, border: int) -> np.ndarray:
    """Mask of pixel centres (N, 2) at least `border` pixels from every image edge."""
    u, v = pixels[:, 0], pixels[:, 1]
    return (u >= border) & (u < width - border) & (v >= border) & (v < height - border)


class WordExtractor:
    """Frames → Words with the shared vocabulary; batches backbone calls and caches results on disk."""

    def __init__(self, vocab: Vocabulary, cfg: WordsConfig = WordsConfig(), backbone: Optional[Backbone] = None,
                 device: torch.device | str = "cpu"):
        self.vocab, self.cfg = vocab, cfg
        self.device = torch.device(device)   # where the CNN and the codebook run (models/device.py resolves it)
        self._backbone = None if backbone is None else backbone.to(self.device)
        self.stride = BackboneConfig(cut=vocab.cfg.backbone_cut).stride
        self._mean, self._comps, self._centres = (t.to(self.device) for t in vocab.tensors())
        self.cache_hits = 0

    @property
    def backbone(self) -> Backbone:
        if self._backbone is None:  # lazy: a fully cached run never loads the CNN
            self._backbone = load_backbone(BackboneConfig(cut=self.vocab.cfg.backbone_cut)).to(self.device)
        return self._backbone

    @property
    def features_version(self) -> str:
        """The cache's name for this arithmetic: another device's kernels (a GPU's convolutions) round otherwise,
        so their words are cached apart; the CPU keeps the folder it always had."""
        return FEATURES_VERSION if self.device.type == "cpu" else f"{FEATURES_VERSION}-{self.device.type}"

    def _cache_path(self, frame: Frame) -> Optional[Path]:
        if not self.cfg.cache_dir:
            return None
        rgb = np.ascontiguousarray(frame.rgb)
        key = hashlib.blake2b(rgb.tobytes() + str(rgb.shape).encode(), digest_size=16).hexdigest()
        return Path(self.cfg.cache_dir) / self.features_version / self.vocab.hash / key[:2] / f"{key}.npy"

    def _compute(self, frames: Sequence[Frame]) -> List[np.ndarray]:
        for fr in frames:
            if fr.rgb.ndim != 3 or fr.rgb.shape[2] != 3 or fr.rgb.dtype != np.uint8:
                raise ValueError(f"frame {fr.stream}:{fr.index}: rgb must be (H, W, 3) uint8, got "
                                 f"{fr.rgb.shape} {fr.rgb.dtype}")
        shapes = {fr.rgb.shape for fr in frames}
        if len(shapes) > 1:  # mixed sizes: one call per frame
            return [a for fr in frames for a in self._compute([fr])]
        prev = torch.get_num_threads()
        torch.set_num_threads(self.cfg.threads)   # the CNN gains from 2 threads; the topic model does not
        rgb = torch.from_numpy(np.stack([np.ascontiguousarray(fr.rgb) for fr in frames])).to(self.device)
        x = rgb.permute(0, 3, 1, 2).float()   # bytes cross to the device, 4x fewer than floats
        c = self.vocab.cfg
        with torch.inference_mode():
            feat = self.backbone(backbone_input(x, cnn_input_mode(c)))
            ids = frame_words_tensor(feat, x, self._mean, self._comps, self._centres, self.stride,
                                     c.hue_bins, c.intensity_bins, c.sat_threshold, c.colour_reference == "frame",
                                     c.relative_range, c.chroma_threshold).to(torch.int16).cpu()
        torch.set_num_threads(prev)
        return [a.numpy() for a in ids]

    def grid_ids(self, frames: Sequence[Frame]) -> List[np.ndarray]:
        """(3, h*w) int16 word ids per frame (row-major blocks), from the cache where possible."""
        out: List[Optional[np.ndarray]] = [None] * len(frames)
        paths = [self._cache_path(fr) for fr in frames]
        todo = []
        for i, p in enumerate(paths):
            if p is not None and p.is_file():
                try:
                    out[i] = np.load(p)
                    self.cache_hits += 1
                    continue
                except (OSError, ValueError):
                    pass  # a broken cache file is recomputed
            todo.append(i)
        for s in range(0, len(todo), max(1, self.cfg.batch_frames)):
            chunk = todo[s: s + self.cfg.batch_frames]
            for i, ids in zip(chunk, self._compute([frames[i] for i in chunk])):
                out[i] = ids
                if paths[i] is not None:   # unique temp name: runs sharing cache/words may write the same key
                    buf = io.BytesIO()
                    np.save(buf, ids)
                    atomic_write_bytes(paths[i], buf.getvalue())
        return out  # type: ignore[return-value]

    def words_from_grid(self, frame: Frame, ids: np.ndarray) -> Words:
        cam = frame.camera
        if frame.rgb.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"frame {frame.stream}:{frame.index}: rgb {frame.rgb.shape[1]}x{frame.rgb.shape[0]} "
                             f"does not match its camera {cam.width}x{cam.height}")
        pix = np.tile(pixel_grid(cam, self.stride), (3, 1))   # row-major blocks, as the feature map
        flat = ids.reshape(-1).astype(np.int64)
        ok = (flat >= 0) & inside_border(pix, cam.width, cam.height, self.cfg.border_px)
        if len(self.cfg.kinds) < len(WORD_KINDS):
            ok &= np.repeat(np.isin(WORD_KINDS, self.cfg.kinds), ids.shape[-1])
        weights = (np.repeat(np.asarray(self.cfg.kind_weights, np.float32), ids.shape[-1])[ok]
                   if self.cfg.weighted else None)
        return Words(pix[ok].astype(np.float32), flat[ok], nan_skipped=int((flat < 0).sum() // 3), weights=weights)

    def extract_many(self, frames: Sequence[Frame]) -> List[Words]:
        return [self.words_from_grid(fr, g) for fr, g in zip(frames, self.grid_ids(frames))]

    def __call__(self, frame: Frame) -> Words:
        return self.extract_many([frame])[0]

    def iter_words(self, frames: Iterable[Frame]):
        """(frame, words) pairs, batching `batch_frames` frames per backbone call."""
        buf: List[Frame] = []
        for fr in frames:
            buf.append(fr)
            if len(buf) >= self.cfg.batch_frames:
                yield from zip(buf, self.extract_many(buf))
                buf = []
        if buf:
            yield from zip(buf, self.extract_many(buf))
