"""The robustness sweep's settings, variants, rows and table (its worlds and maps stubbed; measured in
docs/robustness.md)."""
import json

import pytest

import eval.robustness as robustness
from eval.robustness import VARIANTS, SweepConfig, World, photometric_for, run_sweep, table, variant_world
from eval.tools.robustness import main


def test_variants_are_the_documented_cameras_and_the_working_width_follows_the_lowest_camera():
    assert VARIANTS["none"].off and VARIANTS["strong+lowres"].low_res_share == 0.25
    w = variant_world(World(2, 1, "photo"), "strong", 1.0)
    assert (w.env, w.seed, w.imagery, w.cameras.gain) == (2, 1, "photo", 0.3) and not w.drift.off
    assert w.paths.overlap == 0.0 and variant_world(World(1, 1), "none", 0.0, 0.2).paths.overlap == 0.2
    cfg = SweepConfig()
    assert photometric_for("white-balance", VARIANTS["strong+lowres"], 320, cfg).working_width == 160
    assert photometric_for("none", VARIANTS["strong+lowres"], 320, cfg).off          # the baseline: no step
    assert photometric_for("white-balance", VARIANTS["strong"], 320, cfg).working_width == 0


def test_table_has_a_line_per_world_and_variant_and_a_column_per_mode():
    rows = [dict(world="env1-small-seed1", variant=v, drift_pct=0.0, photometric=m, flowback=a, single=None)
            for v, m, a in (("none", "none", 0.7), ("none", "white-balance", 0.69), ("strong", "none", 0.5))]
    md = table(rows).splitlines()
    assert md[0].count("flowback") == 2 and len(md) == 4
    assert "| env1-small-seed1 | strong | 0 | 0 | 0.500 | — |" in md[3]   # no overlap column: the disjoint layout


def test_bad_sweep_settings_are_clear_errors(capsys):
    with pytest.raises(ValueError, match="unknown variants"):
        SweepConfig(variants=("blurry",))
    with pytest.raises(ValueError, match="mode must be one of"):
        SweepConfig(photometric=("grey",))
    with pytest.raises(ValueError, match="drift must be in"):
        SweepConfig(drift_pct=(0.0, 60.0))
    with pytest.raises(ValueError, match="overlap must be in"):
        SweepConfig(overlap=(0.2, 0.9))
    for argv in (["--drift", "-2"], ["--drift", "0", "-1"], ["--overlap", "0.8"], ["--variants", "blurry"],
                 ["--set", "runs.robot.photometric.mode=x"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2


def test_the_sweep_has_a_row_per_layout_and_drift_level_and_resumes(tmp_path, monkeypatch):
    made, scored = [], []
    monkeypatch.setattr(robustness, "make_dataset", lambda cfg, out, frames, quiet: (
        made.append((cfg.paths.overlap, cfg.drift.off, out.name)), out.mkdir(parents=True),
        (out / "dataset.json").write_text("{}")))
    monkeypatch.setattr(robustness, "score_variant", lambda ds, p, runs, progress, single, fusion: (
        scored.append(ds.name), {"flowback": 0.8 - 0.01 * len(scored), "single": None})[1])
    cfg = SweepConfig(variants=("none",), drift_pct=1.0, overlap=(0.0, 0.2), photometric=("none",), frames=35)
    assert cfg.drift_pct == (1.0,)                        # one number is a sweep of one
    cfg = SweepConfig(variants=("none",), drift_pct=(0, 1), overlap=(0, 0.2), photometric=("none",), frames=35)
    run_sweep([World(1, 1)], cfg, tmp_path / "ds", tmp_path / "out", progress=lambda m: None)
    assert [m[2] for m in made] == ["env1-small-seed1-f35", "env1-small-seed1-f35-none-drift1",
                                    "env1-small-seed1-f35-overlap0.2", "env1-small-seed1-f35-none-drift1-overlap0.2"]
    assert [(m[0], m[1]) for m in made] == [(0.0, True), (0.0, False), (0.2, True), (0.2, False)]
    md = (tmp_path / "out" / "table.md").read_text().splitlines()
    assert md[0].startswith("| world | cameras | overlap | drift % |") and len(md) == 6
    assert "| env1-small-seed1 | none | 0.2 | 1 | 0.760 | — |" in md
    assert (tmp_path / "out" / "ami_vs_drift.png").stat().st_size > 1000
    run_sweep([World(1, 1)], cfg, tmp_path / "ds", tmp_path / "out", progress=lambda m: None)
    assert len(scored) == 4 and len(json.loads((tmp_path / "out" / "results.json").read_text())["rows"]) == 4


def test_the_sweep_reaches_the_camera_invariant_words():
    from data.config_dicts import apply_overrides
    cfg = apply_overrides(SweepConfig(), ["runs.vocab.codebook.colour_reference=frame",
                                          'runs.robot.words.kinds=["visual", "hue"]'])
    assert cfg.runs.vocab.codebook.colour_reference == "frame"
    assert cfg.runs.robot.words.kinds == ("visual", "hue")
    assert SweepConfig().runs.vocab.codebook.colour_reference == "absolute"   # off by default
    with pytest.raises(ValueError, match="colour_reference"):
        apply_overrides(SweepConfig(), ["runs.vocab.codebook.colour_reference=scene"])


def test_word_shift_refuses_what_is_not_a_dataset(tmp_path, capsys):
    from eval.tools.word_shift import main as word_shift
    with pytest.raises(SystemExit) as e:
        word_shift(["--ideal", str(tmp_path), "--other", str(tmp_path)])
    assert e.value.code == 2 and "not a shoal-rgbd dataset" in capsys.readouterr().err
