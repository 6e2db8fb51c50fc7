"""bench/docs_check.py reads docs/results.md's table and catches a drifted figure (the
reruns themselves are `make docs-check`, too slow for the suite)."""

import copy
from typing import Any

from bench_modules import ROOT, load_bench

docs_check = load_bench("docs_check")


def _runs_as_documented(rows: list[Any]) -> list[dict[str, Any]]:
    return [
        {
            "controller": r.controller,
            "loop": r.loop,
            "load_g": r.load_g,
            "error_mm": {
                "true": {"mean": r.figures_mm["true mean"], "max": r.figures_mm["true max"]},
                "measured": {
                    "mean": r.figures_mm["measured mean"],
                    "max": r.figures_mm["measured max"],
                },
            },
            "violations": {"bend": r.violations},
            "state": "ENABLED",
            "faults": [],
        }
        for r in rows
    ]


def test_the_results_table_is_read_and_a_drift_is_caught() -> None:
    rows = docs_check.parse_results((ROOT / "docs" / "results.md").read_text())
    assert len(rows) == 8
    assert {(r.controller, r.loop, r.load_g) for r in rows} == {
        (c, lp, g) for c in ("paper", "qp") for lp in ("open", "closed") for g in (0, 100)
    }
    runs = _runs_as_documented(rows)
    assert docs_check.compare(rows, runs) == []
    drifted = copy.deepcopy(runs)
    qp_closed = next(r for r in drifted if (r["controller"], r["loop"]) == ("qp", "closed"))
    qp_closed["error_mm"]["true"]["max"] += 0.01  # beyond the 3rd decimal
    paper_closed = next(r for r in drifted if (r["controller"], r["loop"]) == ("paper", "closed"))
    paper_closed["error_mm"]["true"]["mean"] *= 1.03  # inside the page's ±4 %
    drifted[0]["state"] = "FAULT"
    found = docs_check.compare(rows, drifted)
    assert {(d.case.split()[0], d.figure) for d in found} == {
        ("qp", "true max"),
        (drifted[0]["controller"], "state"),
    }
