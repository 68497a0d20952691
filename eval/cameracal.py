"""Team camera calibration: each robot's colour offset from the topics the matching put together and from the places
robots both saw, label-free.

A camera's white balance and exposure add a per-channel constant to every pixel's log intensity (its gamma, near
the mission's brightness, mostly another constant: data/cameras.py). Within one robot the words stay consistent,
so its topics still find their partners on other robots; the same terrain's mean log colour then differs between
them by the cameras' offsets. Given each robot's mean log colour per topic (models/topic_colours.py: 3 floats a
topic, no image leaves the robot), the node fits, per channel, a log colour per team label and an offset per robot
by weighted least squares. Where robots' maps overlap, each world cell both saw is one more "label" of one place
and one terrain, flat-fielded for where in the image it was seen; such cells outweigh the labels, which then only
link the robots the cells leave apart. Only linked robots are comparable, so each connected group of robots keeps
its own mean (offsets sum to zero within it) and a robot linked to no one keeps its camera. The robots then run
again with their frames corrected before the CNN (PhotometricConfig.camera_offsets), so the visual words agree
too, which no translation of the words can do (docs/decisions/colour-translation.md); why these settings:
docs/decisions/team-calibration.md.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Iterable, Mapping, Sequence, TypeVar

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from data.types import Frame
from eval.fusion import matched_tables
from models.photometric import PhotometricConfig, normalise_frames
from models.topic_colours import cell_log_colours, topic_means
from train.config import RobotConfig
from train.snapshot import Snapshot

T = TypeVar("T")


@dataclass(frozen=True)
class CalibrationConfig:
    passes: int = 2             # runs with corrected cameras after the first (0: off); each pass refits what is left
    tolerance: float = 0.15     # log units: a robot whose every channel's offset is within this keeps its camera
    min_pixels: int = 200       # a robot's label with fewer sampled pixels gives no evidence
    prior: float = 0.01         # ridge on each offset, as a share of the robot's pixels: keeps the fit defined
    cell_pixels: int = 50       # a robot's pixels in a world cell another robot saw too that compare them (0: off)

    def __post_init__(self):
        if not (isinstance(self.passes, int) and 0 <= self.passes <= 5):
            raise ValueError(f"CalibrationConfig.passes must be an int in [0, 5], got {self.passes!r}")
        if not (isinstance(self.tolerance, (int, float)) and 0.0 <= self.tolerance <= 1.0):
            raise ValueError(f"CalibrationConfig.tolerance must be in [0, 1] (log units), got {self.tolerance!r}")
        if not (isinstance(self.min_pixels, int) and self.min_pixels >= 1):
            raise ValueError(f"CalibrationConfig.min_pixels must be a positive int, got {self.min_pixels!r}")
        if not (isinstance(self.cell_pixels, int) and self.cell_pixels >= 0):
            raise ValueError(f"CalibrationConfig.cell_pixels must be an int >= 0, got {self.cell_pixels!r}")
        if not (isinstance(self.prior, (int, float)) and 0.0 < self.prior <= 10.0):
            raise ValueError(f"CalibrationConfig.prior must be in (0, 10], got {self.prior!r}")


def label_colours(colours: Sequence[np.ndarray], pixels: Sequence[np.ndarray], tables: Sequence[np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(R, m, 3) each robot's mean log colour per global label and (R, m) its pixels, from its topics' (K, 3) means,
    (K,) pixels and (K,) topic → label table (−1: no label)."""
    m = max((int(t.max()) + 1 for t in tables if len(t)), default=0)
    M, W = np.zeros((len(tables), m, 3)), np.zeros((len(tables), m))
    for i, (c, n, t) in enumerate(zip(colours, pixels, tables)):
        keep = (t >= 0) & (n > 0)
        np.add.at(M[i], t[keep], c[keep] * n[keep, None])
        np.add.at(W[i], t[keep], n[keep])
    return M / np.maximum(W, 1.0)[:, :, None], W


def linked_groups(W: np.ndarray) -> np.ndarray:
    """(R,) the connected group of each robot in the robots–labels graph of W > 0 (−1: a robot sharing no label)."""
    R, m = W.shape
    r, l = np.nonzero(W > 0)
    g = coo_matrix((np.ones(len(r)), (r, R + l)), shape=(R + m, R + m))
    _, comp = connected_components(g, directed=False)
    out = comp[:R].copy()
    linked = np.isin(np.arange(R), r)
    sizes = np.bincount(out[linked], minlength=comp.max() + 1)
    out[~linked | (sizes[out] < 2)] = -1
    return out


def fit_offsets(M: np.ndarray, W: np.ndarray, prior: float) -> np.ndarray:
    """(R, 3) per-robot log offsets minimising Σ W (M − μ_label − b_robot)² + prior Σ_r W_r b_r², each linked
    group re-centred to mean zero (the fit fixes only differences within it); 0 for unlinked robots. The labels'
    colours are eliminated first (their normal equations are diagonal), so the system is R × R however many
    labels and shared cells there are."""
    R, m = W.shape
    wl = W.sum(axis=0) + 1e-9
    V = W / wl                                              # each label's colour is its robots' weighted mean
    A = np.diag(W.sum(axis=1) * (1.0 + prior)) - V @ W.T
    rhs = np.einsum("rl,rlc->rc", W, M) - V @ np.einsum("rl,rlc->lc", W, M)
    b = np.linalg.lstsq(A, rhs, rcond=None)[0]
    groups = linked_groups(W)
    for g in np.unique(groups[groups >= 0]):
        b[groups == g] -= b[groups == g].mean(axis=0)
    b[groups < 0] = 0.0
    return b


def shared_cells(cell_ids: Sequence[np.ndarray], means: Sequence[np.ndarray], pixels: Sequence[np.ndarray],
                 min_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """(R, c, 3) each robot's mean log colour and (R, c) its pixels at the c world cells that at least two robots
    saw with `min_pixels` each: one place, one terrain, so the colours differ by the cameras alone. Per robot:
    its map's cell ids (M,), their (M, 3) mean log colours and (M,) pixels (models/topic_colours.py)."""
    R = len(cell_ids)
    if any(len(np.unique(c)) != len(c) for c in cell_ids):
        raise ValueError("camera calibration: a robot's map lists a cell twice")
    rows = [np.nonzero(np.asarray(p) >= max(min_pixels, 1))[0] for p in pixels]
    ids = np.concatenate([np.asarray(c, np.int64)[r] for c, r in zip(cell_ids, rows)] + [np.zeros(0, np.int64)])
    robot = np.repeat(np.arange(R), [len(r) for r in rows])
    colour = np.concatenate([np.asarray(m)[r] for m, r in zip(means, rows)] + [np.zeros((0, 3))])
    weight = np.concatenate([np.asarray(p)[r] for p, r in zip(pixels, rows)] + [np.zeros(0)])
    _, col, seen = np.unique(ids, return_inverse=True, return_counts=True)
    shared = seen >= 2
    keep = shared[col]
    at = (np.cumsum(shared) - 1)[col[keep]]
    M, W = np.zeros((R, int(shared.sum()), 3)), np.zeros((R, int(shared.sum())))
    M[robot[keep], at], W[robot[keep], at] = colour[keep], weight[keep]
    return M, W


# What a label's pixel weighs beside a shared cell's: a matched label's colour mixes whatever terrain each robot's
# topic holds, a shared cell is one place (fit error 0.03–0.06 from cells, 0.19–0.27 from labels, in brightness:
# docs/decisions/team-calibration.md).
LABELS_BESIDE_CELLS = 1e-3


def evidence(colours: Sequence[np.ndarray], pixels: Sequence[np.ndarray], tables: Sequence[np.ndarray],
             cfg: CalibrationConfig, cells: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """(R, m, 3) colours and (R, m) weights the fit compares: each robot's matched labels (min_pixels, held by two
    robots or more) and, given `cells` (shared_cells' (R, c, 3) colours and (R, c) pixels), the shared cells."""
    M, W = label_colours(colours, pixels, tables)
    W = np.where(W >= cfg.min_pixels, W, 0.0)
    W[:, (W > 0).sum(axis=0) < 2] = 0.0            # a label only one robot holds compares no cameras
    if cells is not None and cells[1].size:      # the labels then only link what the cells leave apart
        M, W = np.concatenate([M, cells[0]], axis=1), np.concatenate([W * LABELS_BESIDE_CELLS, cells[1]], axis=1)
    return M, W


def camera_offsets(M: np.ndarray, W: np.ndarray, cfg: CalibrationConfig) -> np.ndarray:
    """(R, 3) each robot's log colour offset against its linked robots, from the evidence (M, W): what to
    subtract; 0 for a robot whose every channel is within the tolerance."""
    b = fit_offsets(M, W, cfg.prior) if W.size else np.zeros((len(W), 3))
    b[np.abs(b).max(axis=1) <= cfg.tolerance] = 0.0
    return b


@dataclass(frozen=True)
class TeamFit:
    """One pass's fit: each robot's offset step (by name), its linked group (−1: compared with no one, so its
    camera is kept) and how many world cells two robots or more compared."""
    offsets: dict
    groups: dict
    shared_cells: int


def team_offsets(frames: Mapping[str, Callable[[], Iterable[Frame]]], snaps: Mapping[str, Snapshot],
                 robot: RobotConfig, cfg: CalibrationConfig) -> TeamFit:
    """Each robot's log colour offset left after a pass: its cells' and topics' colours from its own frames as it
    saw them (its photometric step), its topics matched as the fusion matches them, and the cells robots share
    (where their maps overlap). frames, snaps: by robot name."""
    names = sorted(snaps)
    maps = [snaps[n].local_map for n in names]
    per_cell = [cell_log_colours(normalise_frames(frames[n](), robot.photometric), m.cell_ids, robot.cells)
                for n, m in zip(names, maps)]
    per_topic = [topic_means(c, k, m.labels(), snaps[n].descriptor.num_topics)
                 for n, m, (c, k, _) in zip(names, maps, per_cell)]
    cells = shared_cells([m.cell_ids for m in maps], [c - f for c, _, f in per_cell], [k for _, k, _ in per_cell],
                         cfg.cell_pixels) if cfg.cell_pixels else None
    M, W = evidence([c for c, _ in per_topic], [k for _, k in per_topic], matched_tables([snaps[n] for n in names]),
                    cfg, cells)
    return TeamFit(dict(zip(names, camera_offsets(M, W, cfg))),
                   dict(zip(names, (int(g) for g in linked_groups(W)))), 0 if cells is None else cells[1].shape[1])


def with_offsets(ph: PhotometricConfig, offsets: Mapping[str, np.ndarray]) -> PhotometricConfig:
    """The photometric step with these streams' log colour offsets subtracted first (none: ph itself), each held
    within the step's bound on a correction (log max_gain): passes that add up never ask for more."""
    if not offsets:
        return ph
    bound = np.floor(np.log(ph.max_gain) * 1e4) / 1e4   # rounded to 4 places, still within the bound
    return replace(ph, camera_offsets=tuple((s, *(round(float(np.clip(x, -bound, bound)), 4) for x in d))
                                            for s, d in sorted(offsets.items())))


def calibration_passes(run_pass: Callable[[dict, int], T], fit: Callable[[T, dict], dict[str, np.ndarray]],
                       passes: int, progress: Callable[[str], None], name: str = "") -> tuple[T, dict]:
    """(the last pass's result, the offsets it ran with). run_pass(offsets, p) runs the robots of pass p with these
    offsets; fit(result, offsets) gives each camera's step left, by the same keys (0: nothing to correct). A pass
    fits what is left on frames already corrected, so the steps add up; it stops when no camera moves."""
    offsets: dict[str, np.ndarray] = {}
    for p in range(passes + 1):
        result = run_pass(offsets, p)
        if p == passes:
            break
        step = fit(result, offsets)
        moved = sorted(s for s, d in step.items() if np.any(d))
        progress(f"{name}team calibration pass {p + 1}: {len(moved)} of {len(step)} cameras to correct {moved or ''}")
        if not moved:
            break
        offsets = {s: offsets.get(s, np.zeros(3)) + d for s, d in step.items()}
    return result, offsets
