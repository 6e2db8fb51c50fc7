"""Does docs/results.md still reproduce? Rerun the command it cites and compare every figure.

docs/results.md documents the paper's table (``contiq paper --out out/paper``): per case the
true and measured mean / max error (mm, 3 decimals), the hard-limit violations and that all
eight runs ended ENABLED with no fault. This reruns ``contiq paper --json`` (the same eight
runs; ~1-2 min on two cores) and fails when a documented figure drifted beyond what the page
itself allows: the 3rd decimal's rounding (±0.0015 mm, the compiled kernels round a few
products differently) for every case, except the paper's closed-loop law, which the page
says to read as ±4 % (its stop-and-go switching amplifies rounding-level differences).

    .venv/bin/python bench/docs_check.py                    # rerun and compare (make docs-check)
    .venv/bin/python bench/docs_check.py --from-json F      # compare a saved `contiq paper --json`
    .venv/bin/python bench/docs_check.py --json             # the comparison as JSON

Exit 0 when every figure holds, 1 when one drifted (each listed), 2 when the page has no
table to check. Not part of the test suite: the runs take too long for CI.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"

#: Absolute tolerance (mm) of a figure printed with 3 decimals.
ABS_TOL_MM = 0.0015
#: Relative tolerance of the paper's closed-loop law (docs/results.md: "read as ±4 %").
PAPER_CLOSED_REL_TOL = 0.04

#: The table's columns, in order, that hold figures (mm): (summary path, column header).
FIGURES = (
    (("true", "mean"), "true mean"),
    (("true", "max"), "true max"),
    (("measured", "mean"), "measured mean"),
    (("measured", "max"), "measured max"),
)


@dataclass(frozen=True)
class Documented:
    controller: str
    loop: str
    load_g: int
    figures_mm: dict[str, float]
    violations: int


@dataclass(frozen=True)
class Drift:
    case: str
    figure: str
    documented: float | int | str
    measured: float | int | str | None
    tolerance: str


def _number(cell: str) -> float:
    return float(cell.replace("*", "").strip())


def parse_results(text: str) -> list[Documented]:
    """The rows of the page's results table (the first whose header starts with
    ``| controller | loop | load |``)."""
    rows: list[Documented] = []
    in_table = False
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not in_table:
            in_table = cells[:3] == ["controller", "loop", "load"]
            continue
        if not line.strip().startswith("|"):
            break
        if set(cells[0]) <= {"-", ":"}:
            continue  # the header's rule
        m = re.match(r"(\d+)\s*g", cells[2])
        if m is None:
            raise ValueError(f"docs/results.md: cannot read the load in {line!r}")
        figures = {name: _number(cells[3 + i]) for i, (_, name) in enumerate(FIGURES)}
        rows.append(
            Documented(
                controller=cells[0].split()[0].replace("*", ""),
                loop=cells[1],
                load_g=int(m.group(1)),
                figures_mm=figures,
                violations=int(_number(cells[8])),
            )
        )
    return rows


def compare(documented: list[Documented], runs: list[dict[str, Any]]) -> list[Drift]:
    """Every documented figure against the runs (``contiq paper --json``'s ``runs``)."""
    by_case = {(r["controller"], r["loop"], int(r["load_g"])): r for r in runs}
    drifts: list[Drift] = []
    for doc in documented:
        case = f"{doc.controller} {doc.loop} {doc.load_g} g"
        run = by_case.get((doc.controller, doc.loop, doc.load_g))
        if run is None:
            drifts.append(Drift(case, "run", "present", None, "exact"))
            continue
        loose = doc.controller == "paper" and doc.loop == "closed"
        for (group, stat), name in FIGURES:
            want = doc.figures_mm[name]
            got = run["error_mm"][group][stat]
            tol = PAPER_CLOSED_REL_TOL * abs(want) if loose else ABS_TOL_MM
            if got is None or not abs(got - want) <= tol:
                label = f"±{PAPER_CLOSED_REL_TOL:.0%}" if loose else f"±{ABS_TOL_MM} mm"
                drifts.append(Drift(case, name, want, got, label))
        nviol = sum(run["violations"].values())
        if nviol != doc.violations:
            drifts.append(Drift(case, "violations", doc.violations, nviol, "exact"))
        # The page: "All eight runs ended ENABLED with no fault".
        if run["state"] != "ENABLED" or run["faults"]:
            drifts.append(Drift(case, "state", "ENABLED, no fault", run["state"], "exact"))
    return drifts


def rerun(workers: int) -> list[dict[str, Any]]:
    """``contiq paper --json``, the command docs/results.md cites (without writing figures)."""
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "paper", "--json", "--workers", str(workers)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"contiq paper failed ({out.returncode}): {out.stderr.strip()}")
    runs: list[dict[str, Any]] = json.loads(out.stdout)["runs"]
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--from-json", help="a saved `contiq paper --json` instead of a rerun")
    ap.add_argument("--results", default=str(RESULTS), help="the page to check")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    documented = parse_results(Path(args.results).read_text(encoding="utf-8"))
    if not documented:
        print(f"{args.results}: no results table found", file=sys.stderr)
        return 2
    if args.from_json:
        runs = json.loads(Path(args.from_json).read_text(encoding="utf-8"))["runs"]
    else:
        runs = rerun(args.workers)
    drifts = compare(documented, runs)
    if args.json:
        print(json.dumps({"checked": len(documented), "drifts": [asdict(d) for d in drifts]}))
    else:
        for d in drifts:
            print(
                f"DRIFT {d.case}: {d.figure} documented {d.documented}, measured "
                f"{d.measured} (tolerance {d.tolerance})"
            )
        n = len(documented) * (len(FIGURES) + 2)
        print(f"docs/results.md: {n - len(drifts)}/{n} documented figures hold")
    return 1 if drifts else 0


if __name__ == "__main__":
    sys.exit(main())
