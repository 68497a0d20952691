"""pixel_index is the pixel backproject reads depth from (so labels read there match the depth)."""
import numpy as np

from data.geometry import backproject, pixel_grid, pixel_index
from data.types import Camera

CAM = Camera(6, 4, fx=5.0, fy=5.0, cx=3.0, cy=2.0)


def test_pixel_index_rounds_and_clips():
    u, v = pixel_index(np.array([[0.4, 0.6], [2.5, 1.5], [-3.0, 9.0], [5.7, 3.2]]), CAM)
    assert u.tolist() == [0, 2, 0, 5] and v.tolist() == [1, 2, 3, 3]   # np.round: halves to even
    assert u.dtype == np.int64


def test_backproject_reads_depth_at_pixel_index():
    depth = (1.0 + np.arange(24, dtype=np.float32).reshape(4, 6))   # a distinct depth per pixel
    uv = np.vstack([pixel_grid(CAM, 2), [[-1.0, -1.0], [7.2, 4.9], [2.5, 0.5]]])
    xyz, valid = backproject(depth, CAM, np.eye(4), uv)
    u, v = pixel_index(uv, CAM)
    assert valid.all() and np.allclose(xyz[:, 2], depth[v, u])


def test_a_block_centre_is_projected_from_the_pixel_its_depth_is_read_at():
    # a 2x2 block's centre 2.5 reads pixel 2: its point is pixel 2's, not one half a pixel beside it
    depth = np.full((4, 6), 3.0, np.float32)
    xyz, _ = backproject(depth, CAM, np.eye(4), np.array([[2.5, 1.5], [2.0, 2.0]]))
    assert np.allclose(xyz[0], xyz[1]) and np.allclose(xyz[0], [(2 - CAM.cx) / CAM.fx * 3.0, 0.0, 3.0])
