"""Progress of the core's long runs (evaluation, latents, counterfactual gates, recordings):
each knows how many env steps its plan runs and reports the fraction done, so that a caller
(a page's progress bar) never counts steps itself.

`progress` arguments take True (a tqdm bar on stderr), False / None (nothing) or a callable
`Progress` that receives the fraction done, 0..1, a few hundred times per run at most (a
Streamlit progress update is a websocket message) and 1.0 at the end.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

Progress = Callable[[float], None]
"""Called with the fraction of a run done, 0..1."""

UPDATES = 200
"""At most this many calls of a Progress per run (and the last one, 1.0)."""


@contextlib.contextmanager
def step_counter(progress: bool | Progress | None, total_steps: int, desc: str = ""
                 ) -> Iterator[Callable[[int], None] | None]:
    """A function to call with the env steps of every step (the acting loop's `progress`), which
    reports to `progress` as described above; None when nothing is to be reported."""
    if not progress:
        yield None
        return
    total = max(1, int(total_steps))
    if progress is True:
        from tqdm import tqdm

        with tqdm(total=total, unit="step", unit_scale=True, dynamic_ncols=True,
                  desc=desc or None) as bar:
            yield bar.update
        return
    report = progress
    every = max(1, total // UPDATES)
    done = reported = 0

    def count(n: int) -> None:
        nonlocal done, reported
        done += int(n)
        if done - reported >= every or (done >= total > reported):
            reported = done
            report(min(1.0, done / total))

    yield count
    if reported < total:  # a plan that ran fewer steps than announced still ends at 1
        report(1.0)
