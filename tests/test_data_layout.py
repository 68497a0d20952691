"""Overlapping layouts (PathConfig.overlap, revisit): off is today's layout exactly; on, neighbours share ground."""
import hashlib
import json

import numpy as np
import pytest

from data.cameras import DriftConfig
from data.make_world import main as make_world_main
from data.paths import PathConfig, single_robot_plan, team_plan
from data.simulate import simulate_streams
from data.world import WorldConfig, make_world


@pytest.fixture(scope="module")
def world():
    return make_world(WorldConfig(env=2, preset="small", seed=3))


def _poses_digest(world, cfg: PathConfig) -> str:
    h = hashlib.sha256()
    for _, p in sorted(team_plan(world, 12, 20, cfg).items()):
        h.update(np.round(p.poses, 9).tobytes())
    h.update(np.round(single_robot_plan(world, 10, cfg=cfg).poses, 9).tobytes())
    return h.hexdigest()[:16]


def test_overlap_0_is_todays_layout_exactly(world):
    # the digest of main's plans (312e636, before the knob) for this world: 12 robots × 20 frames, the single robot
    assert _poses_digest(world, PathConfig()) == _poses_digest(world, PathConfig(overlap=0.0)) == "380b94d7a0f43b2e"
    assert WorldConfig().paths == PathConfig()


def _ground_seen(poses: np.ndarray, cell: float = 0.8) -> set:
    """Cells under the camera's footprint at each pose (flat floor, 4 m altitude, 70° × 54° field of view)."""
    half_across, half_along = 4.0 * np.tan(np.radians(35.0)), 4.0 * np.tan(np.radians(35.0)) * 0.75
    a, b = np.meshgrid(np.linspace(-half_across, half_across, 9), np.linspace(-half_along, half_along, 7))
    out = set()
    for p in poses:
        fwd = -p[:2, 1] / np.linalg.norm(p[:2, 1])
        pts = p[:2, 3] + a.reshape(-1, 1) * np.array([-fwd[1], fwd[0]]) + b.reshape(-1, 1) * fwd
        out |= set(map(tuple, np.floor(pts / cell).astype(int)))
    return out


def test_overlapping_parts_share_ground_within_and_across_quadrants(world):
    xy = {ov: {n: p.poses[:, :2, 3] for n, p in team_plan(world, 12, 35, PathConfig(overlap=ov)).items()}
          for ov in (0.0, 0.2)}
    lo, hi = (lambda ov, n: xy[ov][n].min(0)), (lambda ov, n: xy[ov][n].max(0))  # noqa: E731
    assert lo(0.2, "r00")[1] < lo(0.0, "r00")[1] + 0.5 and lo(0.2, "r00")[0] == lo(0.0, "r00")[0]  # world's edges
    assert hi(0.2, "r00")[0] > hi(0.0, "r00")[0] + 1.0 and hi(0.2, "r01")[1] > hi(0.0, "r01")[1] + 1.0  # lanes 2 m out
    for ov, share in ((0.0, 0.0), (0.2, 0.05)):
        seen = {n: _ground_seen(p.poses) for n, p in team_plan(world, 12, 35, PathConfig(overlap=ov)).items()}
        for a, b in (("r00", "r01"),     # strips of one quadrant
                     ("r02", "r06"),     # SW's north strip and NW's south strip: across the quadrant boundary
                     ("r01", "r04")):    # SW and SE side by side: across the east–west boundary
            common = len(seen[a] & seen[b]) / len(seen[a])
            assert common > share if ov else common == 0.0, (ov, a, b, common)
        assert all(len(s) > 300 for s in seen.values())


def test_revisit_crosses_the_lanes_and_single_robot_covers_the_same_parts(world):
    p = team_plan(world, 12, 30, PathConfig(revisit=True))["r04"].poses
    heading = np.arctan2(-p[:, 1, 1], -p[:, 0, 1])          # image up = direction of travel
    assert np.isclose(np.abs(np.sin(heading[-1])), 1.0)     # the last leg runs across the east–west lanes
    cfg = PathConfig(overlap=0.2)
    single = single_robot_plan(world, 10, cfg=cfg).poses[:, :2, 3]
    team = np.concatenate([q.poses[:, :2, 3] for q in team_plan(world, 12, 10, cfg).values()])
    assert np.allclose(single.min(0), team.min(0)) and np.allclose(single.max(0), team.max(0))
    with pytest.raises(ValueError, match="overlap must be in"):
        PathConfig(overlap=0.7)


def test_drift_with_overlap_believes_poses_off_the_true_ones():
    cfg = WorldConfig(env=1, preset="small", seed=2, drift=DriftConfig.percent(2.0), paths=PathConfig(overlap=0.2))
    streams = simulate_streams(cfg, 4, 6)
    plan = team_plan(make_world(cfg), 4, 6, PathConfig(overlap=0.2))
    for n, s in streams.items():
        assert np.array_equal(s.plan.poses, plan[n].poses)                   # rendered from the overlapping layout
        off = np.linalg.norm(s.believed[:, :2, 3] - s.plan.poses[:, :2, 3], axis=1)
        assert off[0] == 0.0 and off[-1] > 0.0                               # starts at a fix, then drifts


def test_make_world_sets_the_layout_and_records_it_only_when_on(tmp_path):
    make_world_main(["--robots", "4", "--frames", "2", "--set", "paths.overlap=0.2", "--out", str(tmp_path / "a")])
    assert json.loads((tmp_path / "a" / "world_config.json").read_text())["paths"]["overlap"] == 0.2
    make_world_main(["--robots", "4", "--frames", "2", "--out", str(tmp_path / "b")])
    assert "paths" not in json.loads((tmp_path / "b" / "world_config.json").read_text())   # today's file
    with pytest.raises(SystemExit) as e:
        make_world_main(["--set", "paths.overlap=2", "--out", str(tmp_path / "c")])
    assert e.value.code == 2
