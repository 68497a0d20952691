"""Overrides from the command line (`--set a.b=value`): nested, typed, strict."""
from pathlib import Path

import pytest

from data.config_dicts import apply_overrides, config_json
from eval.experiment import ExperimentConfig
from train.config import RobotConfig


def test_nested_overrides_replace_without_mutating():
    base = RobotConfig()
    cfg = apply_overrides(base, ["model.num_topics=8", "cells.cell_size=0.5", "train.progress=false", "robot=r07"])
    assert (cfg.model.num_topics, cfg.cells.cell_size, cfg.train.progress, cfg.robot) == (8, 0.5, False, "r07")
    assert base.model.num_topics == 16 and base.robot == "r00"   # the default is untouched


def test_overrides_reach_mutable_configs_paths_and_objects():
    cfg = apply_overrides(ExperimentConfig(), ["runs.robot.model.num_topics=12", "runs.run_root=/tmp/x",
                                               'protocol.fusion={"merge_own": false}', "protocol.trials=3"])
    assert cfg.runs.robot.model.num_topics == 12 and cfg.runs.run_root == Path("/tmp/x")
    assert cfg.protocol.fusion.merge_own is False and cfg.protocol.fusion.weighting == "lift"
    assert '"num_topics": 12' in config_json(cfg)


@pytest.mark.parametrize("bad,message", [
    ("model.num_topic=8", "unknown setting 'model.num_topic'"),
    ("model.num_topics=eight", "expected int"),
    ("train.progress=1", "expected bool"),
    ("model=3", "expected an object"),
    ("num_topics", "not key=value"),
    ("model.num_topics.x=1", "has no settings"),
])
def test_bad_overrides_say_what_is_wrong(bad, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(RobotConfig(), [bad])


def test_overrides_run_the_configs_own_checks():
    with pytest.raises(ValueError, match="weighting"):
        apply_overrides(ExperimentConfig(), ["protocol.fusion.weighting=square"])
