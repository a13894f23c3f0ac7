"""The workbench's pages: their scripts in the top-level pages/ folder, titles and icons, and the
router that runs the one the URL names.

Every page is served at the root path, named by the query (`/?page=replay&checkpoint=...`),
not at a path of its own (`/replay`). Streamlit's frontend, loaded at a path, first looks for its
server below that path (`/replay/_stcore/health`, `/replay/_stcore/host-config`, as for an app
served under a base URL) and gets 404s before it falls back to `/` (streamlit/streamlit#7074):
every reload or shared link of a page served at its own path cost two failed requests. Loaded at
`/`, the frontend asks only `/_stcore/...`.
"""

from __future__ import annotations

import types
from pathlib import Path

import streamlit as st

# Resolved from this package (beside the entry script), not from the working directory, so
# `streamlit run /abs/path/workbench/app.py` works from anywhere.
PAGE_DIR = Path(__file__).resolve().parent.parent / "pages"

PAGES: dict[str, tuple[str, str]] = {
    "overview": ("Overview", ":material/home:"),
    "latents": ("Latent space", ":material/scatter_plot:"),
    "gates": ("Expert gates", ":material/tune:"),
    "replay": ("Replay", ":material/play_circle:"),
    "evaluation": ("Evaluation", ":material/leaderboard:"),
    "training": ("Training", ":material/model_training:"),
}
DEFAULT = "overview"
PAGE_PARAM = "page"
"""The URL's query parameter naming the page (left out for the overview)."""
KEPT = ("checkpoint", "task")
"""Query parameters a page switch keeps: the checkpoint, and the task class that the Latent
space, Expert gates and Replay pages share. The page left's other settings go."""


def current() -> str:
    """The page the URL names (the overview for none or an unknown name)."""
    name = st.query_params.get(PAGE_PARAM, DEFAULT)
    return name if name in PAGES else DEFAULT


def go(name: str, params: dict[str, str] | None = None) -> None:
    """Make the URL name page NAME with `params` (and the KEPT ones of the page left). From a
    widget callback the run that follows draws that page; elsewhere follow it by st.rerun()."""
    keep = {k: st.query_params[k] for k in KEPT if k in st.query_params}
    new = {**keep, **(params or {})}
    if name != DEFAULT:
        new[PAGE_PARAM] = name
    st.query_params.from_dict(new)


def link(name: str, label: str | None = None, icon: str | None = None,
         key: str | None = None, container: object = None) -> bool:
    """A link-like button that opens page NAME in this session (its state stays; an <a href>
    would load the app anew, a new session). Returns whether it was clicked."""
    title, page_icon = PAGES[name]
    where = container if container is not None else st
    return where.button(label or title, icon=icon or page_icon, type="tertiary",
                        key=key or f"nav-{name}-{label or title}", on_click=go, args=(name,))


def sidebar_nav(active: str) -> None:
    """The list of pages at the top of the sidebar, as links; the page shown in bold."""
    with st.sidebar:
        for name, (title, icon) in PAGES.items():
            st.button(f"**{title}**" if name == active else title, icon=icon,
                      key=f"nav-sidebar-{name}", on_click=go, args=(name,), type="tertiary")


def run(name: str) -> None:
    """Run the script of page NAME (pages/NAME.py) as part of this script run."""
    path = PAGE_DIR / f"{name}.py"
    # As st.Page.run does: a fresh __main__ module per run, so one page's names never leak
    # into another's.
    module = types.ModuleType("__main__")
    module.__file__ = str(path)
    exec(compile(path.read_text(), str(path), "exec"), module.__dict__)  # noqa: S102
