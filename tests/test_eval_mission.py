"""shoal-map on a tiny labelled world: the fused map, its files, the report, the recording, a resumed rerun."""
import json
import shutil

import numpy as np
import pytest

from data.make_world import make_dataset
from data.world import WorldConfig
from eval.tools import shoal_map
from models.cells import cell_centres

pytestmark = pytest.mark.slow   # trains robots


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    root = tmp_path_factory.mktemp("mission")
    make_dataset(WorldConfig(env=2, preset="small", seed=7), root / "ds", n_robots=4, frames=8, quiet=True)
    argv = ["--dataset", str(root / "ds"), "--out", str(root / "out"), "--workers", "1"]
    assert shoal_map.main(argv) == 0
    return root, argv


def test_the_fused_map_and_its_files(mission):
    root, _ = mission
    out = root / "out"
    with np.load(out / "fused.npz") as f:
        ids, labels, centres = f["cell_ids"], f["labels"], f["centres"]
    assert ids.dtype == np.int64 and len(np.unique(ids)) == len(ids) == len(labels) > 100   # one row per world cell
    assert np.allclose(centres, cell_centres(ids, 0.8))
    report = json.loads((out / "report.json").read_text())
    assert set(report["robots"]) == {"r00", "r01", "r02", "r03"} and report["cells"] == len(ids)
    r = report["robots"]["r00"]
    assert r["frames_used"] == 8 and r["frames_skipped"] == {} and r["cells"] > 0 and r["topics"] > 0
    assert r["median_words_per_cell"] > 0   # the evidence a cell holds (docs/decisions/neighbour-radius.md)
    assert report["team_topics"] >= report["global_labels"] > 1
    assert report["bytes_per_exchange"]["up_per_robot"] > 0 and report["bytes_per_exchange"]["down_per_robot"] > 0
    assert set(report["seconds"]) == {"vocabulary", "robots", "calibration", "fusion", "outputs"}
    assert set(report["camera_offsets"]) == set(report["robots"])   # the team calibration's (on by default)
    assert set(report["calibration_groups"]) == set(report["robots"]) and report["calibration_shared_cells"] >= 0
    assert 0.2 < report["ami"] <= 1.0            # the world has labels, so the map is scored
    assert (out / "fused.png").stat().st_size > 5000
    with np.load(out / "robots" / "r01" / "map.npz") as m:
        assert len(m["cell_ids"]) == len(m["own_labels"]) == len(m["team_labels"]) and (m["team_labels"] >= 0).all()


def test_the_recording_holds_the_fused_map_and_every_robot(mission):
    pytest.importorskip("rerun")
    from eval.recording import recorded_entities
    got = recorded_entities(mission[0] / "out" / "mission.rrd")
    assert {"world", "world/fused/cells", "world/fused/top", "metrics/ami", "metrics/cells_mapped"} <= set(got)
    for r in ("r00", "r01", "r02"):
        assert {f"world/robots/{r}/{e}" for e in ("trajectory", "camera", "cells/own", "cells/team")} <= set(got)


def test_a_rerun_resumes_and_unlabelled_data_is_not_scored(mission, capsys, monkeypatch):
    from eval import mission as lib
    root, argv = mission
    bare = root / "bare"
    shutil.copytree(root / "ds", bare, ignore=shutil.ignore_patterns("rgb", "depth"))
    for labels in bare.glob("*/labels"):
        shutil.rmtree(labels)
    assert lib.is_labelled(root / "ds") and not lib.is_labelled(bare)
    monkeypatch.setattr(lib, "is_labelled", lambda d: False)   # the same robots, as if the data had no labels
    assert shoal_map.main(argv) == 0
    assert "robot r00 done" not in capsys.readouterr().out   # every run cached
    assert "ami" not in json.loads((root / "out" / "report.json").read_text())


def test_bad_input_is_a_message_not_a_traceback(tmp_path, capsys):
    assert shoal_map.main(["--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        shoal_map.main(["--bag", "r00=x.bag", "--out", str(tmp_path / "o")])   # --bag needs its topics
    with pytest.raises(SystemExit):
        shoal_map.main(["--bag", "bad name=x.bag", "--rgb", "a", "--depth", "b", "--pose", "c", "--camera-info", "d",
                        "--out", str(tmp_path / "o")])


def test_a_robot_failing_on_a_worker_is_a_message_naming_it(mission, tmp_path, capsys):
    root, _ = mission
    shutil.copytree(root / "ds", tmp_path / "ds")
    for f in (tmp_path / "ds" / "r01" / "rgb").iterdir():
        f.write_bytes(b"not a png")   # every frame a counted skip: the robot has nothing to learn from
    argv = ["--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "out"), "--workers", "2", "--max-frames", "3"]
    assert shoal_map.main(argv) == 2   # on a 2-worker LocalCluster
    err = capsys.readouterr().err
    assert "robot r01" in err and "no frames" in err and "Traceback" not in err


def test_the_team_calibration_corrects_a_mismatched_camera_in_a_second_pass(tmp_path, capsys):
    """Two robots over the same floor, one camera 35 % stronger in red: their topics match none of each other's,
    and the cells they share give the offset between them."""
    from dataclasses import replace
    from data.dataset import write_dataset
    from data.simulate import simulate_streams
    s = simulate_streams(WorldConfig(env=1, preset="small", seed=5, size_m=24.0), 4, 10)["r00"]
    frames = [s.frame(i) for i in range(10)]
    red = [replace(f, stream="r01", rgb=np.clip(f.rgb * np.array([1.35, 1.0, 1.0]), 0, 255).astype(np.uint8))
           for f in frames]
    write_dataset(tmp_path / "ds", {"r00": frames, "r01": red}, classes=["c"] * 8)
    argv = ["--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "out"), "--workers", "1",
            "--set", "runs.calibration.passes=1", "--set", "runs.calibration.tolerance=0.03"]
    assert shoal_map.main(argv) == 0
    off = json.loads((tmp_path / "out" / "report.json").read_text())["camera_offsets"]
    gap = np.subtract(off["r01"], off["r00"])
    assert abs(gap[0] - np.log(1.35)) < 0.03 and np.abs(gap[1:]).max() < 0.03, off
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["calibration_groups"] == {"r00": 0, "r01": 0} and report["calibration_shared_cells"] > 100
    assert (tmp_path / "out" / "robots-pass1" / "r01" / "DONE").is_file()
    assert "team calibration pass 1: 2 of 2 cameras" in capsys.readouterr().out
    shutil.copytree(tmp_path / "ds", tmp_path / "ds2")
    twice = ["--dataset", str(tmp_path / "ds"), str(tmp_path / "ds2"), "--out", str(tmp_path / "o2"),
             "--set", "runs.calibration.passes=1"]
    assert shoal_map.main(twice) == 0                      # two datasets' streams share names: corrected by name,
    assert "team calibration skipped" in capsys.readouterr().out   # so the mission maps without it
    assert json.loads((tmp_path / "o2" / "report.json").read_text())["calibration_passes"] == 0
