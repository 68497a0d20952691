"""The robustness sweep's settings, variants and table (the sweep itself is measured, not tested: docs/robustness.md)."""
import pytest

from eval.robustness import VARIANTS, SweepConfig, World, photometric_for, table, variant_world
from eval.tools.robustness import main


def test_variants_are_the_documented_cameras_and_the_working_width_follows_the_lowest_camera():
    assert VARIANTS["none"].off and VARIANTS["strong+lowres"].low_res_share == 0.25
    w = variant_world(World(2, 1, "photo"), "strong", 1.0)
    assert (w.env, w.seed, w.imagery, w.cameras.gain) == (2, 1, "photo", 0.3) and not w.drift.off
    cfg = SweepConfig()
    assert photometric_for("white-balance", VARIANTS["strong+lowres"], 320, cfg).working_width == 160
    assert photometric_for("none", VARIANTS["strong+lowres"], 320, cfg).off          # the baseline: no step
    assert photometric_for("white-balance", VARIANTS["strong"], 320, cfg).working_width == 0


def test_table_has_a_line_per_world_and_variant_and_a_column_per_mode():
    rows = [dict(world="env1-small-seed1", variant=v, drift_pct=0.0, photometric=m, flowback=a, single=None)
            for v, m, a in (("none", "none", 0.7), ("none", "white-balance", 0.69), ("strong", "none", 0.5))]
    md = table(rows).splitlines()
    assert md[0].count("flowback") == 2 and len(md) == 4
    assert "| env1-small-seed1 | strong | 0 | 0.500 | — |" in md[3]


def test_bad_sweep_settings_are_clear_errors(capsys):
    with pytest.raises(ValueError, match="unknown variants"):
        SweepConfig(variants=("blurry",))
    with pytest.raises(ValueError, match="mode must be one of"):
        SweepConfig(photometric=("grey",))
    for argv in (["--drift", "-2"], ["--variants", "blurry"], ["--set", "runs.robot.photometric.mode=x"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2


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
