"""End to end on a tiny world: dataset on disk → robots trained → every method fused and scored → report files."""
import json

import pytest

from data.make_world import make_dataset
from data.world import WorldConfig
from eval import experiment
from eval.tools import experiment as experiment_cli
from eval.protocol import PROTOCOL_METHODS

pytestmark = pytest.mark.slow   # end to end: `pytest -m 'not slow'` skips it while iterating


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    ds = root / "env2-tiny"
    make_dataset(WorldConfig(env=2, preset="small", seed=7), ds, n_robots=4, frames=12, quiet=True)
    argv = ["--dataset", str(ds), "--trials", "2", "--out", str(root / "report"), "--runs", str(root / "runs"),
            "--add-methods", "flowback-auto"]
    assert experiment_cli.main(argv) == 0
    return root, ds, argv


def test_experiment_writes_results_table_and_figures(tiny_report):
    root, _, _ = tiny_report
    out = root / "report"
    res = json.loads((out / "results.json").read_text())
    assert res["recommended"] == "flowback"
    d = res["datasets"]["env2-small-seed7"]
    for m in PROTOCOL_METHODS:
        per_n = d["ami"][m]
        assert sorted(per_n, key=int) == ["1", "2", "3", "4"]
        assert len(per_n["4"]["trials"]) == 2 and 0.05 < per_n["4"]["mean"] <= 1.0, m   # every map tells classes apart
        assert d["bytes_per_exchange"][m] > 0
    assert d["bytes_per_exchange"]["id"] < d["bytes_per_exchange"]["clear-cos-0.75"]  # no descriptor needed
    assert d["downlink_bytes_per_robot"]["flowback"] > 0
    assert sorted(d["ami"]["flowback-auto"], key=int) == ["1", "2", "3", "4"]   # the opt-in row, asked for
    assert d["downlink_bytes_per_robot"]["flowback-auto"] > d["downlink_bytes_per_robot"]["flowback"]
    assert {"single", "single-merged", "lda-single"} <= set(d)
    for leak in (d["viewing_leak"], d["viewing_leak_lda"], d["viewing_leak_merged"], d["viewing_leak_flowback"]):
        assert set(leak) == {"topic", "class"} and all(-1 <= v <= 1 for v in leak.values())
    for m in (*PROTOCOL_METHODS, "single-merged", "single-merged-smoothed"):   # the whole team's map, each method
        sp = d["speckle"][m]
        assert all(0.0 <= sp[k] <= 1.0 for k in ("all", "along", "across")), m
        assert sp["pairs"]["along"] + sp["pairs"]["across"] == sp["pairs"]["all"] > 0, m   # every cell has a track
    ratio = d["error_ratio"]
    best = max(("single-merged", "single-merged-smoothed"), key=lambda m: d[m]["mean"])
    assert ratio["team"] == "flowback" and ratio["single"] == best
    assert ratio["ratio"] == pytest.approx((1 - d["ami"]["flowback"]["4"]["mean"]) / (1 - d[best]["mean"]))
    table = (out / "table1.md").read_text()
    assert f"| env2-small-seed7 | {ratio['ratio']:.2f} ({best}) |" in table
    for row in ("CLEAR, τ = 0.75 (paper)", "Single robot", "team topics flow back", "scikit-learn LDA per robot",
                "scikit-learn LDA, single robot", "the medoid of its maps"):
        assert row in table
    for fig in ("fig4", "fig5"):  # fig6 needs periodic snapshots (every 50 frames): none in 12 frames
        assert (out / f"{fig}_env2-small-seed7.png").stat().st_size > 1000


def test_a_method_registered_in_one_entry_reaches_results_and_table(tiny_report):
    """A new team-level method is one Method: its strategy, row and costs; nothing else changes."""
    from dataclasses import replace
    from eval import methods
    raw = methods.Method("flowback-raw", "the flow-back without the Potts step", "lifted",
                         lambda team, chosen, cfg, m: methods.fuse_flowback(replace(team, smoothing=0.0), chosen, cfg, m),
                         methods.RECOMMENDED, needs=frozenset({"docs"}), downlink=methods.downlink_team)
    methods.register(raw)
    try:
        root, ds, _ = tiny_report
        out = root / "registered"   # in this process (workers=1): a spawned worker would not know the new method
        assert experiment_cli.main(["--dataset", str(ds), "--trials", "1", "--out", str(out), "--runs", str(root / "runs"),
                                    "--methods", "flowback", "flowback-raw", "--set", "runs.workers=1"]) == 0
        d = json.loads((out / "results.json").read_text())["datasets"]["env2-small-seed7"]
        assert sorted(d["ami"]["flowback-raw"], key=int) == ["1", "2", "3", "4"]
        assert d["bytes_per_exchange"]["flowback-raw"] == d["bytes_per_exchange"]["flowback"]
        assert d["downlink_bytes_per_robot"]["flowback-raw"] == d["downlink_bytes_per_robot"]["flowback"]
        assert "the flow-back without the Potts step" in (out / "table1.md").read_text()
    finally:   # registered for this test only
        methods.REGISTRY.remove(raw)
        del methods._BY_NAME[raw.name]


def test_rerun_reuses_runs_and_trials(tiny_report, capsys):
    _, _, argv = tiny_report
    assert experiment_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "robot run" not in out and "trial 0 done" not in out and "summary and figures done" in out


def test_trials_score_each_draw_of_robots_once():
    from eval.protocol import ProtocolConfig, complete_trials, first_draw, robot_subset
    streams = [f"r{i:02d}" for i in range(5)]
    cfg = ProtocolConfig(trials=6, methods=("id",))
    assert all(first_draw(streams, 5, t, cfg.seed) == 0 for t in range(6))   # the whole team: trial 0 scores it
    partial = []
    for t in range(6):   # what run_trial keeps: only the draws no earlier trial made, scored by their robots
        partial.append({"id": {str(n): hash(tuple(robot_subset(streams, n, t, cfg.seed))) for n in range(1, 6)
                               if first_draw(streams, n, t, cfg.seed) == t}})
    assert "5" not in partial[1]["id"] and sum(len(p["id"]) for p in partial) < 30
    full = complete_trials(partial, streams, cfg)
    for t in range(6):
        assert full[t]["id"] == {str(n): hash(tuple(robot_subset(streams, n, t, cfg.seed))) for n in range(1, 6)}


def test_a_corrupt_partial_file_is_set_aside_not_trusted(tmp_path):
    p = tmp_path / ".partial-x.json"
    p.write_text('{"0": {"id": {"1": 0.5}')  # cut short, as by a kill mid-write before writes were atomic
    assert experiment.load_partial(p) == {} and not p.exists() and p.with_suffix(".corrupt").exists()


def test_finished_trials_are_keyed_by_the_lda_peers_settings_and_code(tmp_path, monkeypatch):
    """The `lda` row scores the LDA peer's fits: a change to its code or settings refits them, so the finished trials
    kept for a resume must not be reused either."""
    from dataclasses import replace
    from eval import lda_peer
    lda_code = ["v1"]
    fake = lambda entries: lda_code[0] if set(lda_peer.LDA_CODE) <= set(entries) else "t"  # noqa: E731
    monkeypatch.setattr(lda_peer, "code_version", fake)
    monkeypatch.setattr(experiment, "code_version", fake)
    cfg = experiment.ExperimentConfig()
    other = replace(cfg, runs=replace(cfg.runs, lda=replace(cfg.runs.lda, max_iter=cfg.runs.lda.max_iter + 1)))
    root = tmp_path / "runs" / "w-0"
    before = experiment.partial_path("w", root, tmp_path, cfg)
    assert before != experiment.partial_path("w", root, tmp_path, other)
    lda_code[0] = "v2"                                     # an edit of models/lda.py
    assert before != experiment.partial_path("w", root, tmp_path, cfg)


def test_unknown_method_is_refused_before_training(tmp_path):
    with pytest.raises(SystemExit):
        experiment_cli.main(["--dataset", str(tmp_path), "--out", str(tmp_path / "r"), "--methods", "clear-xx-1"])


def test_oracle_matching_sends_each_topic_to_its_majority_class():
    import numpy as np
    from eval.tools.diagnose_fusion import oracle_labels
    from eval.metrics import CellGroundTruth
    gt = CellGroundTruth(np.array([1, 2, 3, 4]), np.array([0, 0, 1, 1]))
    ids = np.array([1, 2, 3, 4, 9])            # cell 9 has no ground truth
    topics = np.array([5, 5, 6, 5, 7])         # topic 5 is mostly class 0; topic 7 has no labelled cell
    assert oracle_labels(ids, topics, gt).tolist() == [0, 0, 1, 0, 9]


def test_tuning_script_scores_candidates_on_cached_runs(tiny_report, capsys):
    from eval.tools import tune_fusion
    root, ds, _ = tiny_report
    argv = ["--dataset", str(ds), "--runs", str(root / "runs"), "--taus", "0.75", "0.8", "--only-default-kind",
            "--robots", "2", "4", "--trials", "1"]
    assert tune_fusion.main(argv) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| K=")]
    assert len(rows) == 3 and "best: K=" in out   # τ 0.75, 0.8 and the stable τ
    assert len(list((root / "runs").glob("env2-small-seed7-*"))) == 1  # the experiment's runs were reused
    # the flow-back map, crossed with the team re-inference's neighbour weights: 2 τ candidates × 2 weights
    assert tune_fusion.main(argv[:4] + ["--taus", "0.8", "--flowback", "--team-weights", "0", "0.25",
                                        "--only-default-kind", "--robots", "4", "--trials", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| K=")]
    assert len(rows) == 4 and sum("team_weight=0.25" in r for r in rows) == 2
    # each candidate again without the colour translation (its AMIs are scores, not placeholders)
    assert tune_fusion.main(argv[:4] + ["--taus", "0.8", "--flowback", "--colour-translation",
                                        "--only-default-kind", "--robots", "4", "--trials", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| K=")]
    untranslated = [r for r in rows if "colour_translation=off" in r]
    assert len(rows) == 4 and len(untranslated) == 2
    assert all(0 <= float(r.split("|")[-2]) <= 1 for r in untranslated)
    with pytest.raises(SystemExit):
        tune_fusion.main(argv + ["--team-weights", "0.25"])     # the weights only mean something with --flowback
    with pytest.raises(SystemExit):
        tune_fusion.main(argv + ["--colour-translation"])


def test_fusion_benchmark_times_two_settings_on_cached_runs(tiny_report, capsys):
    from eval.bench import bench_fusion
    root, ds, _ = tiny_report
    assert bench_fusion.main(["--dataset", str(ds), "--runs", str(root / "runs"), "--repeats", "1",
                              "--set", "colour_translation=false"]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {ds.name}")][0].split("|")
    assert float(row[3]) > 0 and float(row[4]) > 0 and row[5].strip().endswith("×")
    assert len(list((root / "runs").glob("env2-small-seed7-*"))) == 1   # the experiment's runs, not new ones
    with pytest.raises(SystemExit):
        bench_fusion.main(["--dataset", str(ds)])   # nothing to compare against


def test_ablation_script_overrides_robot_settings_and_scores_them(tiny_report, capsys):
    from eval.tools import ablate_model
    root, ds, _ = tiny_report
    with pytest.raises(SystemExit):   # a variant's overrides are --set's: a typo is a usage error before training
        ablate_model.main(["--dataset", str(ds), "--variant", "typo", "model.nope=1"])
    assert ablate_model.main(["--dataset", str(ds), "--runs", str(root / "runs"), "--variant", "default",
                              "--variant", "few-topics", "model.num_topics=4"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| default |")
            or line.startswith("| few-topics |")]
    assert len(rows) == 4 and all(len(r.split("|")) == 9 for r in rows)
