"""Reading a run's progress.csv (one row per training iteration, written by cfohlr.train)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


def read_progress(path: str | Path) -> dict[str, np.ndarray]:
    """progress.csv (a file, or a run / checkpoint folder holding one) -> {column: (rows,)}.
    Non-numeric cells become NaN. FileNotFoundError without the file, ValueError without rows."""
    path = Path(path)
    if path.is_dir():
        for cand in (path / "progress.csv", path / "checkpoint" / "progress.csv"):
            if cand.exists():
                path = cand
                break
    if not path.is_file():
        raise FileNotFoundError(f"no progress.csv at {path}")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path} has no rows yet")

    def num(v: str | None) -> float:
        try:
            return float(v) if v not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {k: np.array([num(r.get(k)) for r in rows]) for k in rows[0]}
