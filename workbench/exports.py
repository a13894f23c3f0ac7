"""Export buttons under every figure (PNG, SVG, PDF with kaleido + a local Chromium, and HTML)
and every table (CSV and LaTeX), named after the checkpoint and the view
(`ml10-cfohlr-s0_latents_holistic_tsne.png`, see `stem`).

The files are made only when a button is clicked (st.download_button with a callable), so a
page pays nothing for its buttons; cfohlr.analysis.export.export_figures writes the figures.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import plotly.graph_objects as go
import streamlit as st

from cfohlr.analysis import export

if TYPE_CHECKING:
    import pandas as pd

MIME = {"png": "image/png", "svg": "image/svg+xml", "pdf": "application/pdf",
        "html": "text/html", "csv": "text/csv", "tex": "application/x-tex",
        "gif": "image/gif", "mp4": "video/mp4"}


STATIC_HELP = ("Made when clicked: kaleido draws it in a Chromium it starts, which takes a few "
               "seconds; the icon spins until the download starts")
HTML_HELP = "Self-contained HTML (plotly.js inside), interactive; made at once"


def figure_bytes(fig: go.Figure, fmt: str) -> bytes:
    """The figure as a PNG, SVG or PDF file, or self-contained HTML (fmt "html"). A static
    format without a usable Chromium raises RuntimeError saying why."""
    with tempfile.TemporaryDirectory(prefix="cfohlr-export-") as tmp:
        if fmt == "html":
            export.export_figures({"figure": fig}, tmp, formats=(), html=True)
        else:
            report = export.export_figures({"figure": fig}, tmp, formats=(fmt,))
            if report.reason is not None:
                raise RuntimeError(f"no {fmt.upper()}: {report.reason}")
        return (Path(tmp) / f"figure.{fmt}").read_bytes()


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "figure"


def checkpoint_name(folder: Path | None) -> str:
    """The checkpoint's short name for file names: ml10-cfohlr-s0, or NAME of runs/NAME."""
    if folder is None:
        return ""
    from workbench.checkpoints import label

    name = Path(label(Path(folder)))
    return name.parent.name if name.name == "checkpoint" else name.name


def stem(folder: Path | None, *view: object) -> str:
    """A file name (no extension) after the checkpoint and the view:
    stem(ml10 folder, "latents", "holistic", "tsne") -> "ml10-cfohlr-s0_latents_holistic_tsne"."""
    parts = [checkpoint_name(folder), *(str(v) for v in view)]
    return "_".join(_slug(p) for p in parts if p and _slug(p) != "figure") or "figure"


def export_buttons(fig: go.Figure, name: str, key: str | None = None) -> None:
    """A row of download buttons for the figure (PNG/SVG/PDF where a Chromium exists, HTML
    always). The file is made from `fig` when clicked: do not change the figure afterwards."""
    base = _slug(name)
    key = key or base
    formats = (["png", "svg", "pdf"] if export.find_browser() else []) + ["html"]
    cols = st.columns(len(formats) + 1, gap="small", width=90 * (len(formats) + 1))
    for col, fmt in zip(cols, formats):
        # Said before the click: a static format is drawn by kaleido in a Chromium it starts
        # (seconds), and the button's icon spins until the file comes.
        col.download_button(fmt.upper(), data=lambda fmt=fmt: figure_bytes(fig, fmt),
                            file_name=f"{base}.{fmt}", mime=MIME[fmt], key=f"export-{key}-{fmt}",
                            on_click="ignore", type="tertiary", icon=":material/download:",
                            help=STATIC_HELP if fmt in ("png", "svg", "pdf") else HTML_HELP)
    if len(formats) == 1:
        cols[-1].caption("no Chromium: HTML only")


def chart(fig: go.Figure, name: str, key: str | None = None, **kwargs) -> None:
    """st.plotly_chart followed by its export buttons."""
    st.plotly_chart(fig, key=f"chart-{key or _slug(name)}", **kwargs)
    export_buttons(fig, name, key)


def as_frame(rows: Any) -> pd.DataFrame:
    """A table as st.table takes it (a DataFrame, a list of row dicts, a dict of columns, or a
    flat {row: value} dict) as a DataFrame."""
    import pandas as pd  # here: 0.3 s of import that would delay the Overview's first chart

    if isinstance(rows, pd.DataFrame):
        return rows
    if isinstance(rows, dict) and rows and not any(isinstance(v, dict) for v in rows.values()):
        return pd.Series(rows, name="value").to_frame()
    return pd.DataFrame(rows)


def table_bytes(rows: Any, fmt: str, index: bool = True) -> bytes:
    """The table as CSV or as a LaTeX tabular (booktabs rules; special characters escaped)."""
    frame = as_frame(rows)
    if fmt == "csv":
        return frame.to_csv(index=index).encode()
    if fmt == "tex":
        return frame.to_latex(index=index, escape=True).encode()
    raise ValueError(f"table format {fmt!r}: csv or tex")


def table(rows: Any, name: str, key: str | None = None, *, dataframe: bool = False,
          index: bool = True) -> None:
    """st.table (or st.dataframe) followed by CSV and LaTeX download buttons."""
    frame = as_frame(rows)
    if dataframe:
        st.dataframe(frame, hide_index=not index)
    else:
        st.table(frame)
    base = _slug(name)
    key = key or base
    cols = st.columns(2, gap="small", width=180)
    for col, (fmt, text) in zip(cols, (("csv", "CSV"), ("tex", "LaTeX"))):
        col.download_button(text, data=lambda fmt=fmt: table_bytes(frame, fmt, index),
                            file_name=f"{base}.{fmt}", mime=MIME[fmt],
                            key=f"export-table-{key}-{fmt}", on_click="ignore", type="tertiary",
                            icon=":material/download:")


def file_button(path: Path, name: str, key: str, container: Any = None) -> None:
    """A download button for a file made already (a rendered video), named `name`; read when
    clicked."""
    fmt = Path(name).suffix.lstrip(".").lower()
    (container or st).download_button(
        fmt.upper(), data=lambda: Path(path).read_bytes(), file_name=_slug(name),
        mime=MIME.get(fmt, "application/octet-stream"), key=f"export-{key}-{fmt}",
        on_click="ignore", type="tertiary", icon=":material/download:")
