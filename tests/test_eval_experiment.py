"""End to end on a tiny world: dataset on disk → robots trained → every method fused and scored → report files."""
import json

import pytest

from data.make_world import make_dataset
from data.world import WorldConfig
from eval import experiment
from eval.fusion import METHODS


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    ds = root / "env2-tiny"
    make_dataset(WorldConfig(env=2, preset="small", seed=7), ds, n_robots=4, frames=12, quiet=True)
    argv = ["--dataset", str(ds), "--trials", "2", "--out", str(root / "report"), "--runs", str(root / "runs")]
    assert experiment.main(argv) == 0
    return root, ds, argv


def test_experiment_writes_results_table_and_figures(tiny_report):
    root, _, _ = tiny_report
    out = root / "report"
    res = json.loads((out / "results.json").read_text())
    assert res["recommended"] in METHODS
    d = res["datasets"]["env2-small-seed7"]
    for m in METHODS:
        per_n = d["ami"][m]
        assert sorted(per_n, key=int) == ["1", "2", "3", "4"]
        assert len(per_n["4"]["trials"]) == 2 and -1.0 <= per_n["4"]["mean"] <= 1.0
        assert d["bytes_per_exchange"][m] > 0
    assert d["bytes_per_exchange"]["id"] < d["bytes_per_exchange"]["clear-cos-0.75"]  # no descriptor needed
    assert {"single", "single-merged"} <= set(d)
    table = (out / "table1.md").read_text()
    assert "CLEAR, τ = 0.75 (paper)" in table and "Single robot" in table
    for fig in ("fig4", "fig5"):  # fig6 needs periodic snapshots (every 50 frames): none in 12 frames
        assert (out / f"{fig}_env2-small-seed7.png").stat().st_size > 1000


def test_rerun_reuses_runs_and_trials(tiny_report, capsys):
    _, _, argv = tiny_report
    assert experiment.main(argv) == 0
    assert "fused in" not in capsys.readouterr().out  # every trial came from the partial results


def test_a_corrupt_partial_file_is_set_aside_not_trusted(tmp_path):
    p = tmp_path / ".partial-x.json"
    p.write_text('{"0": {"id": {"1": 0.5}')  # cut short, as by a kill mid-write before writes were atomic
    assert experiment.load_partial(p) == {} and not p.exists() and p.with_suffix(".corrupt").exists()


def test_unknown_method_is_refused_before_training(tmp_path):
    with pytest.raises(SystemExit):
        experiment.main(["--dataset", str(tmp_path), "--out", str(tmp_path / "r"), "--methods", "clear-xx-1"])


def test_oracle_matching_sends_each_topic_to_its_majority_class():
    import numpy as np
    from eval.diagnose_fusion import oracle_labels
    from eval.metrics import CellGroundTruth
    gt = CellGroundTruth(np.array([1, 2, 3, 4]), np.array([0, 0, 1, 1]))
    ids = np.array([1, 2, 3, 4, 9])            # cell 9 has no ground truth
    topics = np.array([5, 5, 6, 5, 7])         # topic 5 is mostly class 0; topic 7 has no labelled cell
    assert oracle_labels(ids, topics, gt).tolist() == [0, 0, 1, 0, 9]


def test_tuning_script_scores_candidates_on_cached_runs(tiny_report, capsys):
    from eval import tune_fusion
    root, ds, _ = tiny_report
    argv = ["--dataset", str(ds), "--runs", str(root / "runs"), "--taus", "0.75", "0.8", "--only-default-kind",
            "--robots", "2", "4", "--trials", "1"]
    assert tune_fusion.main(argv) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| K=")]
    assert len(rows) == 2 and "best: K=" in out
    assert len(list((root / "runs").glob("env2-small-seed7-*"))) == 1  # the experiment's runs were reused
