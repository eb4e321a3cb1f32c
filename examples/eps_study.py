"""The slides' question as a parameter study: how big must k be, and how small h, to keep the
dragged particle within eps of the line, for implicit and for explicit Euler?

Runs ``studies/eps_question.toml`` (resuming if ``out/eps.sqlite`` has part of it), then prints,
per method and step h, the smallest stiffness k that keeps ``max |y| <= eps`` over the run
(and whether any k does), and writes the heat map ``out/eps_study.png``.

Usage: python examples/eps_study.py [--db out/eps.sqlite] [--eps 1e-3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stiffspring import study

ROOT = Path(__file__).resolve().parents[1]


def answer(records, eps: float) -> list[tuple[str, float, str]]:
    """(method, h, smallest k keeping the particle within eps, or why none does)."""
    rows = []
    for method in sorted({r["method"] for r in records}):
        for h in sorted({r["h"] for r in records}, reverse=True):
            runs = sorted((r for r in records if r["method"] == method and r["h"] == h), key=lambda r: r["k"])
            within = [r["k"] for r in runs if r["status"] == "ok" and r["constraint_error_max"] <= eps]
            blown = [r["k"] for r in runs if r["status"] != "ok"]
            if within:
                verdict = f"k >= {min(within):g}" + (f", blows up from k = {min(blown):g}" if blown else "")
            else:
                verdict = "no k in the sweep" + (f" (blows up from k = {min(blown):g})" if blown else "")
            rows.append((method, h, verdict))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, default=ROOT / "out" / "eps.sqlite")
    parser.add_argument("--eps", type=float, default=1e-3)
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    args.db.parent.mkdir(parents=True, exist_ok=True)
    study.run_study(ROOT / "studies" / "eps_question.toml", args.db, workers=args.workers)
    records = study.results(args.db)
    print(f"| method | h [s] | keeps max abs(y) <= {args.eps:g} m |")
    print("| --- | --- | --- |")
    for method, h, verdict in answer(records, args.eps):
        print(f"| {method} | {h:g} | {verdict} |")
    out = study.plot_heatmap(args.db, x="h", y="k", value="constraint_error_max", facet="method",
                             out=args.db.parent / "eps_study.png")
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
