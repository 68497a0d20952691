"""A robot's mean log colour per map cell and per topic, from its own frames: what the team calibration compares.

Pixels on a regular grid are placed in the robot's depth cells as its words are (the same depth limits), and each
pixel's log intensity per channel counts towards its cell (and so the cell's topic, the map's most likely one).
Log, because a camera's gain is then an offset the node can subtract (eval/cameracal.py). Per topic it is 3 floats
a topic; per cell it is what robots whose maps overlap compare directly, with no matching between them.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from data.geometry import pixel_grid, pixel_index
from data.types import Frame
from models.cell_counts import CellConfig, pixels_to_world
from models.cells import cell_keys, pack_cells
from models.photometric import LOG_LEVELS


def cell_log_colours(frames: Iterable[Frame], cell_ids: np.ndarray, cells: CellConfig = CellConfig(),
                     stride: int = 4, regions: tuple[int, int] = (6, 8)
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """((M, 3) mean log intensity per map cell, (M,) pixels counted, (M, 3) its flat field) over the frames' grid
    pixels that fall in the map's cells (cell_ids (M,)); a cell with no pixel has mean 0 and count 0. The flat
    field is the mean, over the cell's pixels, of the stream's own mean log intensity in each pixel's image region
    (`regions` rows × columns) less the stream's mean: mean − field is what one place looks like wherever in the
    image it was seen, so the light's fall-off (vignetting, an off-centre strobe) does not make it brighter to the
    robot that saw it at the image's centre (docs/decisions/team-calibration.md)."""
    cell_ids = np.asarray(cell_ids, np.int64)
    order = np.argsort(cell_ids)
    ids_sorted = cell_ids[order]
    n_reg = regions[0] * regions[1]
    sums = np.zeros((len(cell_ids), 3))
    at_region = np.zeros((len(cell_ids), n_reg))                     # each cell's pixels per image region
    reg_sums, reg_counts = np.zeros((n_reg, 3)), np.zeros(n_reg)
    for fr in frames:
        if fr.rgb is None or fr.depth is None or not len(ids_sorted):
            continue
        uv = pixel_grid(fr.camera, stride)
        xyz, valid = pixels_to_world(uv, fr, cells)
        u, v = pixel_index(uv, fr.camera)
        region = (np.minimum(v * regions[0] // fr.camera.height, regions[0] - 1) * regions[1] +
                  np.minimum(u * regions[1] // fr.camera.width, regions[1] - 1))[valid]
        lg = LOG_LEVELS[fr.rgb[v[valid], u[valid]]]
        np.add.at(reg_sums, region, lg)
        reg_counts += np.bincount(region, minlength=n_reg)
        ids = pack_cells(cell_keys(xyz[valid], cells.cell_size))
        at = np.minimum(np.searchsorted(ids_sorted, ids), len(ids_sorted) - 1)
        known = ids_sorted[at] == ids
        row = order[at[known]]
        np.add.at(sums, row, lg[known])
        np.add.at(at_region, (row, region[known]), 1.0)
    field = reg_sums / np.maximum(reg_counts, 1.0)[:, None]
    field = np.where(reg_counts[:, None] > 0, field - reg_sums.sum(0) / max(reg_counts.sum(), 1.0), 0.0)
    counts = at_region.sum(axis=1)
    n = np.maximum(counts, 1.0)[:, None]
    return sums / n, counts, at_region @ field / n


def topic_means(cell_means: np.ndarray, cell_pixels: np.ndarray, topics: np.ndarray, num_topics: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) mean log intensity per topic, (K,) pixels) pooled from each cell's (topics (M,) in [0, K))."""
    topics = np.asarray(topics, np.int64)
    if topics.shape != cell_pixels.shape or (len(topics) and (topics.min() < 0 or topics.max() >= num_topics)):
        raise ValueError(f"topic colours: {len(cell_pixels)} cells with topics outside [0, {num_topics}) or unequal")
    sums = np.zeros((num_topics, 3))
    np.add.at(sums, topics, cell_means * cell_pixels[:, None])
    counts = np.bincount(topics, weights=cell_pixels, minlength=num_topics)
    return sums / np.maximum(counts, 1.0)[:, None], counts
