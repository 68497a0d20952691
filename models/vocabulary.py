"""Shared visual vocabulary: PCA-reduced CNN features quantised by a k-means codebook, plus colour words.

Word ids: [0, Vc) visual words, then hue bins (+1 'grey' bin for unsaturated blocks), then intensity bins.
The codebook is built deterministically from frames it is given — by default the mission's own first frames of
every stream, before mapping starts (train/vocab.py) — and identified by a content hash that every descriptor
carries. The quantisation functions are TorchScript-able so the onboard
export computes exactly the same words.
"""
from __future__ import annotations

import hashlib
import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from data.atomic_files import atomic_write_bytes, exclusive_lock
from data.types import Frame
from models.backbone import FEATURES_VERSION


COLOUR_REFERENCES = ("absolute", "frame")
CNN_INPUTS = ("raw", "grey-world", "standardised")


@dataclass(frozen=True)
class VocabConfig:
    num_visual_words: int = 256   # Vc, k-means codebook size: docs/decisions/codebook-size.md
    pca_dim: int = 16             # 0 = no reduction
    hue_bins: int = 12
    intensity_bins: int = 8
    sat_threshold: float = 0.12   # below it a block's hue is unreliable: it gets the 'grey' hue word
    max_samples: int = 30000      # feature vectors drawn from the training frames for k-means
    max_frames: int = 200
    seed: int = 0
    backbone_cut: int = 7
    colour_reference: str = "absolute"   # "frame": colour words of each block's log colour less the frame's median,
                                         # so a camera's per-channel gain and exposure cancel
                                         # (docs/decisions/camera-invariant-words.md)
    relative_range: float = 0.5          # "frame": the intensity bins span ± this many log units about the median
    chroma_threshold: float = 0.04       # "frame": below this relative chroma (log units) a block gets the grey word
    cnn_input: str = "raw"               # "grey-world": each frame's channels scaled to one mean before the CNN, so a
                                         # camera's per-channel gain and exposure cancel in the visual words too;
                                         # "standardised": also each channel's spread (a gamma, roughly)

    def __post_init__(self):
        if self.colour_reference not in COLOUR_REFERENCES:
            raise ValueError(f"VocabConfig.colour_reference must be one of {COLOUR_REFERENCES}, "
                             f"got {self.colour_reference!r}")
        if self.cnn_input not in CNN_INPUTS:
            raise ValueError(f"VocabConfig.cnn_input must be one of {CNN_INPUTS}, got {self.cnn_input!r}")
        if not (self.relative_range > 0 and self.chroma_threshold >= 0):
            raise ValueError("VocabConfig.relative_range must be > 0 and chroma_threshold ≥ 0, "
                             f"got {self.relative_range!r}, {self.chroma_threshold!r}")

    @property
    def colour_bins(self) -> tuple[int, int]:
        """The colour words' blocks, the vocabulary's last words in this order: hue + grey, intensity."""
        return self.hue_bins + 1, self.intensity_bins


# settings added after vocabularies were in use: at these values they stay out of the hash, so every earlier
# vocabulary, its cached words and runs and a mission file's vocab_hash keep their identity
_UNHASHED_DEFAULTS = {"colour_reference": "absolute", "relative_range": 0.5, "chroma_threshold": 0.04,
                      "cnn_input": "raw"}


def _hashed_settings(cfg: VocabConfig) -> dict:
    return {k: v for k, v in asdict(cfg).items() if _UNHASHED_DEFAULTS.get(k, object()) != v}


@dataclass
class Vocabulary:
    mean: np.ndarray         # (C,) feature mean
    components: np.ndarray   # (P, C) PCA rows (identity when no reduction)
    centres: np.ndarray      # (Vc, P) k-means centres in the reduced space
    cfg: VocabConfig

    @property
    def num_visual(self) -> int:
        return int(self.centres.shape[0])

    @property
    def size(self) -> int:
        """Total vocabulary size V (visual + hue + grey + intensity)."""
        return self.num_visual + sum(self.cfg.colour_bins)

    @property
    def hash(self) -> str:
        h = hashlib.sha256(json.dumps(_hashed_settings(self.cfg), sort_keys=True).encode())
        for a in (self.mean, self.components, self.centres):
            h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
        return h.hexdigest()[:16]

    def tensors(self) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (torch.from_numpy(self.mean.astype(np.float32)), torch.from_numpy(self.components.astype(np.float32)),
                torch.from_numpy(self.centres.astype(np.float32)))

    def save(self, path: str | Path) -> Path:
        buf = io.BytesIO()
        np.savez(buf, mean=self.mean, components=self.components, centres=self.centres,
                 cfg=np.frombuffer(json.dumps(asdict(self.cfg)).encode(), dtype=np.uint8),
                 hash=np.frombuffer(self.hash.encode(), dtype=np.uint8))
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, expect_hash: str | None = None) -> "Vocabulary":
        try:
            z = np.load(path, allow_pickle=False)
            voc = cls(z["mean"], z["components"], z["centres"], VocabConfig(**json.loads(bytes(z["cfg"]).decode())))
            stored = bytes(z["hash"]).decode()
        except Exception as e:
            raise ValueError(f"cannot read vocabulary {path}: {type(e).__name__}: {e}") from None
        if voc.hash != stored:
            raise ValueError(f"vocabulary {path}: content hash {voc.hash} does not match its stored hash {stored}")
        if expect_hash is not None and voc.hash != expect_hash:
            raise ValueError(f"vocabulary {path} has hash {voc.hash}, expected {expect_hash}")
        return voc


# --- word computation (TorchScript-able, shared by eager and export paths) ----------------------------------

def visual_word_ids(feat: torch.Tensor, mean: torch.Tensor, comps: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Nearest codebook centre of each feature vector (N, C) → (N,) int64; non-finite features → -1."""
    ok = torch.isfinite(feat).all(dim=1)
    z = torch.where(ok[:, None], feat, torch.zeros_like(feat)) - mean
    z = z @ comps.t()
    # argmin ||z - c||² = argmax (2 z·c − ||c||²)
    score = 2.0 * (z @ centres.t()) - (centres * centres).sum(dim=1)[None, :]
    ids = torch.argmax(score, dim=1)
    return torch.where(ok, ids, torch.full_like(ids, -1))


def backbone_input(x: torch.Tensor, mode: int) -> torch.Tensor:
    """(B, 3, H, W) 0..255 as the CNN sees it: as recorded (mode 0); each channel scaled so its frame mean is one
    fixed level (1, "grey-world": a per-channel gain multiplies every pixel of that channel, so it cancels); or
    each channel's frame mean and spread onto fixed ones (2, "standardised": a gamma's change of contrast too).
    The levels are literals (TorchScript takes no module floats): about the ideal simulated camera's."""
    if mode == 0:
        return x
    m = x.mean(dim=(2, 3), keepdim=True)
    if mode == 1:
        return torch.clamp(x * (96.0 / torch.clamp(m, min=1.0)), 0.0, 255.0)
    sd = x.std(dim=(2, 3), keepdim=True)
    return torch.clamp((x - m) * (40.0 / torch.clamp(sd, min=1.0)) + 96.0, 0.0, 255.0)


def cnn_input_mode(cfg: "VocabConfig") -> int:
    return CNN_INPUTS.index(cfg.cnn_input)


def block_hsv(rgb: torch.Tensor, stride: int) -> torch.Tensor:
    """Mean colour of each stride×stride block of (B, 3, H, W) 0..255 → HSV (B, 3, H/s, W/s), all in [0, 1]."""
    c = F.avg_pool2d(rgb / 255.0, stride)
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    mx = torch.maximum(torch.maximum(r, g), b)
    mn = torch.minimum(torch.minimum(r, g), b)
    delta = mx - mn + 1e-8
    h = torch.where(mx == r, torch.remainder((g - b) / delta, 6.0),
                    torch.where(mx == g, (b - r) / delta + 2.0, (r - g) / delta + 4.0)) / 6.0
    s = (mx - mn) / (mx + 1e-8)
    return torch.stack([h, s, mx], dim=1)


def colour_word_ids(hsv: torch.Tensor, num_visual: int, hue_bins: int, intensity_bins: int,
                    sat_threshold: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) HSV → hue word ids and intensity word ids (global ids, offset after the visual words)."""
    hue = torch.clamp(torch.floor(hsv[:, 0] * hue_bins), 0, hue_bins - 1).long()
    hue = torch.where(hsv[:, 1] < sat_threshold, torch.full_like(hue, hue_bins), hue)
    inten = torch.clamp(torch.floor(hsv[:, 2] * intensity_bins), 0, intensity_bins - 1).long()
    return hue + num_visual, inten + num_visual + hue_bins + 1


def relative_colour_ids(rgb: torch.Tensor, stride: int, num_visual: int, hue_bins: int, intensity_bins: int,
                        relative_range: float, chroma_threshold: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, H, W) 0..255 → hue and intensity word ids (N = B·H/s·W/s, row-major blocks) of each block's mean log
    colour less its frame's per-channel median: a camera's gain g_c and exposure scale a channel's pixels, so they
    add log g_c to every block and to the median alike and cancel; a gamma only scales the differences.
    Intensity: the mean over channels of that difference; hue: the angle of what is left (the chroma) in the
    plane of zero-sum log colours, grey below `chroma_threshold`."""
    lg = torch.log(F.avg_pool2d(rgb / 255.0, stride) + 1.0 / 512.0)     # (B, 3, h, w); +half a level: no log 0
    ref = torch.median(lg.reshape(lg.shape[0], 3, -1), dim=2).values      # (B, 3) the frame's median log colour
    d = (lg - ref[:, :, None, None]).permute(0, 2, 3, 1).reshape(-1, 3)
    y = d.mean(dim=1)
    q = d - y[:, None]
    a = (q[:, 0] - q[:, 1]) * 0.7071067811865476
    b = (q[:, 0] + q[:, 1] - 2.0 * q[:, 2]) * 0.4082482904638631
    frac = torch.remainder(torch.atan2(b, a) / 6.283185307179586, 1.0)
    hue = torch.clamp(torch.floor(frac * hue_bins), 0, hue_bins - 1).long()
    hue = torch.where(torch.sqrt(a * a + b * b) < chroma_threshold, torch.full_like(hue, hue_bins), hue)
    inten = torch.clamp(torch.floor((y + relative_range) / (2.0 * relative_range) * intensity_bins),
                        0, intensity_bins - 1).long()
    return hue + num_visual, inten + num_visual + hue_bins + 1


# --- building ---------------------------------------------------------------------------------------------

def _sample_training_features(frames: Iterable[Frame], backbone, cfg: VocabConfig) -> np.ndarray:
    """Backbone features of up to max_frames training frames, subsampled deterministically to max_samples."""
    feats = []
    with torch.inference_mode():
        for i, fr in enumerate(frames):
            if i >= cfg.max_frames:
                break
            x = torch.from_numpy(np.ascontiguousarray(fr.rgb)).permute(2, 0, 1)[None].float()
            f = backbone(backbone_input(x, cnn_input_mode(cfg)))[0]
            feats.append(f.reshape(f.shape[0], -1).t().numpy())
    if not feats:
        raise ValueError("vocabulary: the training frame source yielded no frames")
    X = np.concatenate(feats).astype(np.float64)
    X = X[np.isfinite(X).all(axis=1)]
    rng = np.random.default_rng(cfg.seed)
    if len(X) > cfg.max_samples:
        X = X[np.sort(rng.choice(len(X), cfg.max_samples, replace=False))]
    return X


def _fit_reduction(X: np.ndarray, cfg: VocabConfig) -> tuple[np.ndarray, np.ndarray]:
    """Mean and PCA rows (deterministic: full SVD, sign-fixed)."""
    mean = X.mean(axis=0)
    if cfg.pca_dim <= 0 or cfg.pca_dim >= X.shape[1]:
        return mean, np.eye(X.shape[1])
    _, _, vt = np.linalg.svd(X - mean, full_matrices=False)
    comps = vt[: cfg.pca_dim]
    comps *= np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(axis=1)])[:, None]
    return mean, comps


def _fit_codebook(Z: np.ndarray, cfg: VocabConfig) -> np.ndarray:
    from sklearn.cluster import KMeans
    if len(Z) < cfg.num_visual_words:
        raise ValueError(f"vocabulary: {len(Z)} training features < {cfg.num_visual_words} words")
    km = KMeans(n_clusters=cfg.num_visual_words, n_init=1, max_iter=100, random_state=cfg.seed)
    km.fit(Z)
    return km.cluster_centers_


def build_vocabulary(frames: Iterable[Frame], backbone, cfg: VocabConfig = VocabConfig()) -> Vocabulary:
    X = _sample_training_features(frames, backbone, cfg)
    mean, comps = _fit_reduction(X, cfg)
    centres = _fit_codebook((X - mean) @ comps.T, cfg)
    return Vocabulary(mean.astype(np.float32), comps.astype(np.float32), centres.astype(np.float32), cfg)


def cached_vocabulary(source_key: str, frames_fn, backbone, cfg: VocabConfig = VocabConfig(),
                      cache_dir: str | Path = "cache/vocab") -> Vocabulary:
    """Load the vocabulary built from training source `source_key` with `cfg`, building (and caching) it once.

    frames_fn() yields the training frames; it is only called on a cache miss. Concurrent callers (a fleet of
    robot processes) serialise on a lock file: the first builds, the others wait and load its result.
    """
    key = hashlib.sha256((source_key + json.dumps(asdict(cfg), sort_keys=True) + FEATURES_VERSION).encode()
                         ).hexdigest()[:16]
    path = Path(cache_dir) / f"vocab-{key}.npz"
    if path.is_file():
        return Vocabulary.load(path)
    with exclusive_lock(path):
        if path.is_file():   # built by another process while this one waited for the lock
            return Vocabulary.load(path)
        voc = build_vocabulary(frames_fn(), backbone, cfg)
        voc.save(path)
    return voc
