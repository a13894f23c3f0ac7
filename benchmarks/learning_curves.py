"""Markdown table of learning curves from run folders' progress.csv (the docs/benchmarks.md tables).

    .venv/bin/python benchmarks/learning_curves.py runs/ml1-reach-cfohlr-s0 runs/ml1-reach-varibad-s0 \
        --every 250000 --until 1500000

Each cell is the mean over the iterations in the window ending at that step count of the training
batch's success (sampled actions, any step of the rollout): rollout 1 / rollout 2 (/ max with
--max), over the real iterations (sdvt's all-virtual ones have no success; "virtual" when a
window holds only those).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path


def read(run: Path) -> list[dict[str, float]]:
    file = run / "progress.csv" if (run / "progress.csv").exists() else run / "checkpoint" / "progress.csv"
    with open(file) as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--every", type=int, default=250_000, help="window width in env steps")
    parser.add_argument("--until", type=int, default=None, help="last env-step count to report")
    parser.add_argument("--max", action="store_true", help="also the success in either rollout")
    args = parser.parse_args()
    data = {run.name: read(run) for run in args.runs}
    last = args.until or int(max(rows[-1]["env_steps"] for rows in data.values()))
    marks = list(range(args.every, last + 1, args.every))
    print("| env steps | " + " | ".join(data) + " |")
    print("| --- |" + " --- |" * len(data))
    for mark in marks:
        cells = []
        for rows in data.values():
            window = [r for r in rows if mark - args.every < r["env_steps"] <= mark]
            if not window:
                cells.append("-")
                continue
            # Real iterations only: success is NaN where every env was virtual (sdvt).
            real = [r for r in window if not math.isnan(r["success_r1"])]
            if not real:
                cells.append("virtual")
                continue
            r1 = sum(r["success_r1"] for r in real) / len(real)
            r2 = sum(r["success_r2"] for r in real) / len(real)
            cell = f"{100 * r1:.0f}% / {100 * r2:.0f}%"
            if args.max:
                cell += f" / max {100 * sum(r['success_max'] for r in real) / len(real):.0f}%"
            cells.append(cell)
        print(f"| {mark:,} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
