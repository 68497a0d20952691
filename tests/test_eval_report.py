"""Results tables are written from results.json: docs/results.md and the README's marked blocks."""
import json

import pytest

from eval.report import quality_table, results_page, seed_groups, seeds_table, table1, tables, write_results
from eval.tools import results_tables


def results(flowback: float) -> dict:
    per = lambda v: {"12": {"mean": v, "std": 0.01, "trials": [v]}}  # noqa: E731
    world = lambda off: {"ami": {"id": per(0.2 + off), "hungarian-l2": per(0.3 + off), "clear-cos-0.75": per(0.4 + off),  # noqa: E731
                                 "flowback": per(flowback + off)},
                         "single": {"mean": 0.5 + off, "std": 0.0}}
    return {"recommended": "flowback", "datasets": {"env1-paper-seed0": world(0.0), "env2-paper-seed0": world(0.01)},
            "provenance": {"command": "shoal-experiment --dataset a b", "commit": "abc1234", "date": "2026-12-22"}}


def test_tables_come_from_the_results_and_blocks_refill(tmp_path):
    (tmp_path / "reports" / "paper").mkdir(parents=True)
    (tmp_path / "reports" / "paper" / "results.json").write_text(json.dumps(results(0.777)))
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- results paper paper -->\nstale 0.111\n<!-- /results -->\nend\n")
    argv = ["--reports", str(tmp_path / "reports"), "--docs", str(tmp_path / "results.md"), "--readme", str(readme)]
    assert results_tables.main(argv) == 0
    text = readme.read_text()
    assert "stale" not in text and text.startswith("intro\n<!-- results paper paper -->\n") and text.endswith(
        "<!-- /results -->\nend\n")
    assert "`shoal-experiment --dataset a b` · commit `abc1234` · 2026-12-22" in text
    row = next(line for line in text.splitlines() if line.startswith("| ID-based"))
    assert row == "| ID-based matching | 0.117 | 0.200 | 0.078 | 0.210 |"   # the paper's beside shoal's
    assert "| 0.777 |" in text and "0.787" in text
    page = (tmp_path / "results.md").read_text()
    assert "## paper" in page and "0.777 (0.010)" in page and "Beside the paper's Table I" in page
    (tmp_path / "reports" / "paper" / "results.json").write_text(json.dumps(results(0.8)))
    assert results_tables.main(argv) == 0   # a rerun replaces the block's numbers, keeps the markers
    assert "0.777" not in readme.read_text() and readme.read_text().count("<!-- /results -->") == 1


def test_a_block_naming_a_missing_report_is_an_error(tmp_path, capsys):
    (tmp_path / "reports" / "demo").mkdir(parents=True)
    (tmp_path / "reports" / "demo" / "results.json").write_text(json.dumps(results(0.7)))
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results photo table1 -->\n<!-- /results -->\n")
    assert results_tables.main(["--reports", str(tmp_path / "reports"), "--docs", str(tmp_path / "r.md"),
                                "--readme", str(readme)]) == 2
    assert "photo" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        results_tables.main(["--bogus"])


def test_error_ratio_and_speckle_reach_table1_and_the_results_page(tmp_path):
    res = results(0.9)
    world = res["datasets"]["env1-paper-seed0"]
    world["speckle"] = {"flowback": {"all": 0.031, "along": 0.02, "across": 0.045},
                        "single-merged-smoothed": {"all": 0.05, "along": None, "across": 0.07}}
    world["error_ratio"] = {"team": "flowback", "single": "single-merged-smoothed", "ratio": 0.4987}
    write_results(res, tmp_path)
    table = (tmp_path / "table1.md").read_text()
    assert table.startswith(table1(res))   # Table I first, unchanged
    row = next(line for line in table.splitlines() if line.startswith("| env1-paper-seed0 |"))
    assert row == "| env1-paper-seed0 | 0.50 (single-merged-smoothed) | 0.031 / 0.020 / 0.045 | 0.050 / — / 0.070 |"
    assert "| env2-paper-seed0 |" not in table   # a world without them has no row
    assert row in results_page({"paper": res})
    assert quality_table(results(0.9)) == "" and tables(results(0.9)) == table1(results(0.9))   # older results


def test_reports_of_several_training_seeds_give_mean_and_std_of_the_headline_rows():
    group = {}
    for k, (team, merged) in enumerate([(0.8, 0.6), (0.9, 0.6), (0.85, 0.7)]):
        res = results(team)
        for w in res["datasets"].values():
            w["single-merged"] = {"mean": merged, "std": 0.0}
        group[f"paper-train{k}"] = res
    page = results_page({"demo": results(0.7), **group})
    assert "## paper, over training seeds" in page and "## demo, over training seeds" not in page
    table = seeds_table(group)
    row = next(line for line in table.splitlines() if line.startswith("| flowback |"))
    assert row.startswith("| flowback | 0.850 ± 0.041 | 0.860 ± 0.041 |")   # numpy's std of 0.80, 0.90, 0.85
    assert "| single | 0.500 ± 0.000 |" in table and "| lda |" not in table   # a row no report has is left out
    ratio = next(line for line in table.splitlines() if line.startswith("| error ratio"))
    assert ratio.split(" | ")[1] == f"{(1 - 0.85) / (1 - (0.6 + 0.6 + 0.7) / 3):.2f}"   # on the means
    assert seed_groups({"paper-train0": results(0.8), "demo": results(0.7)}) == {}   # one seed is no group
