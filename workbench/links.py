"""Links between pages: a point of the latent t-SNE, or a counterfactual of the Expert gates
page, opens the Replay page on that task, rollout and frame.

The linking page stores a `ReplayLink` in the session and switches page; the Replay page takes
it before it draws its widgets and sets their values from it (a widget's value cannot be set once
it is drawn). The URL names the same view, so a reload reopens it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import streamlit as st

from cfohlr.analysis.replay import frame_of_transition
from workbench import navigation

LINK_KEY = "cfohlr_replay_link"
_TASK_ID = re.compile(r"^(?P<category>.+)/(?P<instance>\d+)$")


@dataclass(frozen=True)
class ReplayLink:
    """What the Replay page opens: a task, a frame of its meta-episode, and how it was run."""

    split: str
    category: str
    instance: int
    frame: int = 0
    deterministic: bool = True
    instruction: str | None = None
    """An edited instruction (None: the task's own)."""
    side_by_side: bool = False
    """Show the edited instruction's episode beside the own one's."""


def from_point(point: dict[str, Any], split: str, horizon: int, deterministic: bool
               ) -> ReplayLink | None:
    """The link of a clicked point of a latent figure (its customdata [task_id, t], as
    cached.holistic_figure sets it); None for a point without one (a centroid)."""
    data = point.get("customdata")
    if not isinstance(data, list | tuple) or len(data) < 2:
        return None
    m = _TASK_ID.match(str(data[0]))
    if m is None:
        return None
    return ReplayLink(split, m["category"], int(m["instance"]),
                      frame_of_transition(int(data[1]), horizon), deterministic)


def _switch(link: ReplayLink) -> None:
    # The URL names the view too (a reload reopens it), as the Replay page writes it.
    navigation.go("replay", {"split": link.split, "task": link.category,
                             "instance": str(link.instance), "frame": str(link.frame)})
    st.rerun()


def open_replay(link: ReplayLink) -> None:
    """Go to the Replay page showing `link` (ends this script run)."""
    st.session_state[LINK_KEY] = link
    _switch(link)


def follow() -> None:
    """Go to the Replay page if a callback of this run's page left a link (a chart's selection
    callback may not switch pages itself)."""
    link = st.session_state.get(LINK_KEY)
    if isinstance(link, ReplayLink):
        _switch(link)


def take() -> ReplayLink | None:
    """The link this session was sent with, once (None when it came another way)."""
    link = st.session_state.pop(LINK_KEY, None)
    return link if isinstance(link, ReplayLink) else None
