"""World generation, paths and rendering of the simulated seafloor."""
import numpy as np
import pytest

from data.dataset import StreamDataset, read_info
from data.make_world import main as make_world_main
from data.paths import PathConfig, single_robot_plan, team_plan
from data.render import Renderer
from data.simulate import simulate_streams
from data.types import UNLABELLED
from data.world import ENV2_QUADRANT_CLASSES, SAND, WorldConfig, class_fractions, make_world


@pytest.fixture(scope="module")
def small1():
    return make_world(WorldConfig(env=1, preset="small", seed=3))


@pytest.mark.parametrize("env", [1, 2])
@pytest.mark.parametrize("preset", ["small", "paper"])
def test_worlds_build(env, preset):
    w = make_world(WorldConfig(env=env, preset=preset, seed=1))
    side = {"small": 60, "paper": 250}[preset]
    assert w.bounds == (0.0, 0.0, side, side)
    assert w.class_map.shape == w.height.shape == (side * 4, side * 4)
    frac = class_fractions(w)
    assert len(w.class_names) >= 8 and (frac > 0).sum() >= 8   # all the classes really occur
    assert np.isfinite(w.height).all()
    if preset == "paper":
        q = np.stack([class_fractions(w, k) for k in range(4)])
        if env == 1:   # sand dominates and classes recur in every quadrant
            assert frac[list(SAND)].sum() > 0.4
            assert ((q > 0.005).sum(axis=0) >= 3).sum() >= 8
        else:          # each quadrant mostly holds its own classes
            for k, own in enumerate(ENV2_QUADRANT_CLASSES):
                assert q[k, list(own)].sum() > 0.7


def test_determinism_by_seed():
    a = make_world(WorldConfig(env=2, preset="small", seed=5))
    b = make_world(WorldConfig(env=2, preset="small", seed=5))
    c = make_world(WorldConfig(env=2, preset="small", seed=6))
    assert np.array_equal(a.class_map, b.class_map) and np.array_equal(a.height, b.height)
    assert not np.array_equal(a.class_map, c.class_map)
    fa = simulate_streams(WorldConfig(env=2, preset="small", seed=5), 4, 3)["r01"].frame(2)
    fb = simulate_streams(WorldConfig(env=2, preset="small", seed=5), 4, 3)["r01"].frame(2)
    assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)


def test_bad_config():
    with pytest.raises(ValueError, match="env"):
        WorldConfig(env=3)
    with pytest.raises(ValueError, match="preset"):
        WorldConfig(preset="huge")


def test_render_shapes_and_ground_truth(small1):
    r = Renderer(small1)
    plan = team_plan(small1, 12, 10)
    cam = r.camera
    assert (cam.width, cam.height) == (320, 240)
    for name in ("r00", "r07"):
        pose = plan[name].poses[4]
        rgb, depth, labels = r.render(pose, seed=0)
        assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
        assert depth.shape == (240, 320) and depth.dtype == np.float32
        assert labels.shape == (240, 320) and labels.dtype == np.int32
        assert (labels != UNLABELLED).all() and (depth > 0).all()
        # centre pixel: depth ≈ camera height − floor height; label = class under it
        x, y, z = pose[:3, 3]
        v, u = 120, 160
        ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        hit = pose[:3, :3] @ ray * depth[v, u] + pose[:3, 3]
        assert abs(depth[v, u] - (z - small1.height_at(hit[0], hit[1]))) < 0.1
        assert labels[v, u] == small1.class_at(np.array([hit[0]]), np.array([hit[1]]))[0]
        assert 3.0 < np.median(depth) < 5.0   # 4 m altitude above the smoothed floor
        assert rgb.std() > 5                  # textured, not flat colour


@pytest.mark.parametrize("env", [1, 2])
def test_render_paper_preset(env):
    w = make_world(WorldConfig(env=env, preset="paper", seed=0))
    pose = team_plan(w, 12)["r07"].poses[125]   # the paper's plan: 12 robots × 250 frames; mid-mission
    rgb, depth, labels = Renderer(w).render(pose, seed=0)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
    assert depth.shape == (240, 320) and np.isfinite(depth).all() and (depth > 0).all()
    assert 3.0 < np.median(depth) < 5.0
    assert ((labels >= 0) & (labels < len(w.class_names))).all()   # in the world: no UNLABELLED pixel


def test_make_world_main(tmp_path, capsys):
    out = tmp_path / "ds"
    make_world_main(["--env", "2", "--preset", "small", "--robots", "4", "--frames", "3", "--out", str(out)])
    info = read_info(out)
    assert info.streams == ["r00", "r01", "r02", "r03"] and info.name == "env2-small-seed0"
    d = StreamDataset(out, "r03")
    frames = list(d)
    assert [f.index for f in frames] == [0, 1, 2] and not d.skipped
    assert all(f.labels is not None and f.labels.max() < len(info.classes) for f in frames)
    with pytest.raises(SystemExit):   # refuses to write over it
        make_world_main(["--out", str(out)])
    assert "already holds a dataset" in capsys.readouterr().err


def test_render_off_world_is_unlabelled(small1):
    r = Renderer(small1)
    pose = team_plan(small1, 4, 5)["r00"].poses[0].copy()
    pose[:2, 3] = (-1.0, 30.0)       # straddles the west edge
    _, depth, labels = r.render(pose)
    assert (labels == UNLABELLED).any() and (labels != UNLABELLED).any()
    assert (depth[labels == UNLABELLED] == 0).all()


def test_team_plan_layout(small1):
    plan = team_plan(small1, 12, 20)
    assert sorted(plan) == [f"r{i:02d}" for i in range(12)]
    for k, (name, p) in enumerate(plan.items()):
        assert p.poses.shape == (20, 4, 4) and np.all(np.diff(p.t) > 0)
        q = {small1.quadrant_of(*xy) for xy in p.poses[:, :2, 3]}
        assert q == {k // 3}                   # each robot stays in its own quadrant
        r = p.poses[0, :3, :3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert r[2, 2] < -0.99                 # camera z looks down (world −z)
    single = single_robot_plan(small1, 10)
    assert single.poses.shape == (120, 4, 4) and len(single.parts) == 12 and np.all(np.diff(single.t) > 0)
    with pytest.raises(ValueError):
        team_plan(small1, 5)


def test_simulated_streams_are_frames():
    streams = simulate_streams(WorldConfig(env=1, preset="small", seed=0), 4, 3, path_cfg=PathConfig(seed=1))
    assert len(streams) == 4
    frames = list(streams["r02"])
    assert [f.index for f in frames] == [0, 1, 2] and all(f.stream == "r02" for f in frames)
    assert frames[1].t > frames[0].t and frames[0].pose.shape == (4, 4)


@pytest.mark.parametrize("env", [1, 2])
def test_photo_worlds_use_real_photographs_drawn_by_seed(env):
    from data.photos import PHOTOS
    w = make_world(WorldConfig(env=env, preset="small", seed=11, imagery="photo"))
    assert len(w.class_names) == 8 and set(w.class_names) <= set(PHOTOS)
    frac = class_fractions(w)
    assert (frac > 0.01).sum() == 8                  # every photo class really occurs
    q = np.stack([class_fractions(w, k) for k in range(4)])
    if env == 1:   # no class dominates, each recurs in most quadrants
        assert frac.max() < 0.4 and ((q > 0.005).sum(axis=0) >= 2).all()
    else:          # two classes own each quadrant
        for k in range(4):
            assert q[k, [k, k + 4]].sum() > 0.6
    other = make_world(WorldConfig(env=env, preset="small", seed=12, imagery="photo"))
    assert other.class_names != w.class_names        # another seed, other imagery
    fr = simulate_streams(WorldConfig(env=env, preset="small", seed=11, imagery="photo"), 4, 2)["r00"].frame(1)
    assert fr.rgb.shape == (240, 320, 3) and fr.rgb.std() > 5 and (fr.labels >= 0).mean() > 0.9


def test_photo_tiles_are_seamless_and_textured():
    from data.photos import photo_tile
    tile, pattern = photo_tile("gravel", 256, 0.02, np.random.default_rng(0))
    assert tile.shape == (256, 256, 3) and 0 <= tile.min() and tile.max() <= 1 and pattern.std() > 0.5
    wrap = np.abs(tile[0] - tile[-1]).mean()          # across the seam where the tile repeats
    inside = np.abs(np.diff(tile, axis=0)).mean()     # between neighbouring rows inside the tile
    assert wrap < 2 * inside
    with pytest.raises(ValueError, match="imagery"):
        WorldConfig(imagery="cartoon")
