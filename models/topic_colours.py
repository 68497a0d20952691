"""A robot's mean log colour per topic, from its own frames: what the team calibration compares (3 floats a topic).

Pixels on a regular grid are placed in the robot's depth cells as its words are (the same depth limits), and each
pixel's log intensity per channel counts towards its cell's topic (the map's most likely one). Log, because a
camera's gain is then an offset the node can subtract (eval/cameracal.py).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from data.geometry import pixel_grid, pixel_index
from data.types import Frame
from models.cell_counts import CellConfig, pixels_to_world
from models.cells import cell_keys, pack_cells
from models.photometric import LOG_LEVELS


def topic_log_colours(frames: Iterable[Frame], cell_ids: np.ndarray, topics: np.ndarray, num_topics: int,
                      cells: CellConfig = CellConfig(), stride: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) mean log intensity per topic, (K,) pixels counted) over the frames' grid pixels whose cell is in the
    map (cell_ids (M,), topics (M,) in [0, K)); a topic with no pixel has mean 0 and count 0."""
    cell_ids, topics = np.asarray(cell_ids, np.int64), np.asarray(topics, np.int64)
    if cell_ids.shape != topics.shape or (len(topics) and (topics.min() < 0 or topics.max() >= num_topics)):
        raise ValueError(f"topic colours: {len(cell_ids)} cells with topics outside [0, {num_topics}) or unequal")
    order = np.argsort(cell_ids)
    ids_sorted, topic_sorted = cell_ids[order], topics[order]
    sums, counts = np.zeros((num_topics, 3)), np.zeros(num_topics)
    for fr in frames:
        if fr.rgb is None or fr.depth is None:
            continue
        uv = pixel_grid(fr.camera, stride)
        xyz, valid = pixels_to_world(uv, fr, cells)
        u, v = pixel_index(uv, fr.camera)
        ids = pack_cells(cell_keys(xyz[valid], cells.cell_size))
        at = np.minimum(np.searchsorted(ids_sorted, ids), max(len(ids_sorted) - 1, 0))
        known = (ids_sorted[at] == ids) if len(ids_sorted) else np.zeros(len(ids), bool)
        k = topic_sorted[at[known]]
        lg = LOG_LEVELS[fr.rgb[v[valid][known], u[valid][known]]]
        np.add.at(sums, k, lg)
        counts += np.bincount(k, minlength=num_topics)
    return sums / np.maximum(counts, 1.0)[:, None], counts
