"""The results tables of the docs, written from the results: `reports/*/results.json` → docs/results.md and the
README's marked blocks (`<!-- results NAME KIND -->` … `<!-- /results -->`).

    shoal-results [--reports reports] [--docs docs/results.md] [--readme README.md]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from eval.report import fill_blocks, results_page


def _load_reports(root: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(root.glob("*/results.json"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reports", type=Path, default=Path("reports"))
    ap.add_argument("--docs", type=Path, default=Path("docs/results.md"))
    ap.add_argument("--readme", type=Path, default=Path("README.md"))
    a = ap.parse_args(argv)
    reports = _load_reports(a.reports)
    if not reports:
        print(f"error: no {a.reports}/*/results.json (run shoal-demo or shoal-experiment first)", file=sys.stderr)
        return 2
    try:
        readme = fill_blocks(a.readme.read_text(), reports) if a.readme.is_file() else None
    except ValueError as e:
        print(f"error: {a.readme}: {e}", file=sys.stderr)
        return 2
    a.docs.parent.mkdir(parents=True, exist_ok=True)
    a.docs.write_text(results_page(reports))
    if readme is not None:
        a.readme.write_text(readme)
    print(f"wrote {a.docs}" + (f" and the results blocks of {a.readme}" if readme is not None else "")
          + f" from {len(reports)} report(s): {', '.join(reports)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
