"""Numbers, durations and paths as the report prints them (fixed formats: same data, same bytes)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

from cfohlr import stats


def pct(v: float) -> str:
    """A fraction as a percentage with one decimal: 0.4567 -> "45.7"."""
    return f"{100.0 * v:.1f}"


def fmt_interval(ci: stats.Interval | None, scale: float = 100.0, digits: int = 1,
                 signed: bool = False, bounds: tuple[float, float] = (0.0, 1.0)) -> str:
    """"45.0 [30.1, 59.9]" (estimate [95% low, high]), or the estimate alone for one seed. The
    interval is clipped to `bounds` (unscaled; a success rate lies in [0, 1]): a t-interval of
    two seeds can reach far past them."""
    if ci is None:
        return "not evaluated"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    est = f.format(ci.estimate * scale)
    if math.isnan(ci.low):
        return est
    low, high = max(ci.low, bounds[0]), min(ci.high, bounds[1])
    return f"{est} [{f.format(low * scale)}, {f.format(high * scale)}]"


def duration(seconds: float) -> str:
    """Seconds as "12.3 s", "4.5 min" or "1.25 h"."""
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def steps(values: Sequence[int]) -> str:
    """Env-step counts of seeds: "20,000" when equal, else "10,000 to 20,000"."""
    if len(set(values)) == 1:
        return f"{values[0]:,}"
    return f"{min(values):,} to {max(values):,}"


def steps_short(v: float) -> str:
    """An axis tick in env steps: 2000000 -> "2M", 1500 -> "1.5k"."""
    if v >= 1e6:
        return f"{v / 1e6:g}M"
    if v >= 1e3:
        return f"{v / 1e3:g}k"
    return f"{v:g}"


def slug(text: str) -> str:
    """A file-name-safe form of a benchmark label (alphanumerics, - and _)."""
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text).strip("-").replace("--", "-")


def rel(target: Path, start: Path) -> str:
    """target relative to folder start, posix, for a link that survives moving the repository."""
    return Path(os.path.relpath(target.resolve(), start.resolve())).as_posix()
