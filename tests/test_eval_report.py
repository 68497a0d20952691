"""Results tables are written from results.json: docs/results.md and the README's marked blocks."""
import json

import pytest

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
