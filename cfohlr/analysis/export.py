"""Writing plotly figures to files: PNG, SVG, PDF through kaleido and a local Chromium, or
self-contained HTML (plotly.js inlined) where no browser exists."""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import plotly.graph_objects as go

FORMATS = ("png", "svg", "pdf")
_BROWSER_CANDIDATES = ("/usr/bin/chromium", "chromium", "chromium-browser", "google-chrome",
                       "google-chrome-stable", "chrome")


def find_browser() -> str | None:
    """A Chromium for kaleido: $BROWSER_PATH if it exists, else /usr/bin/chromium or one on PATH."""
    env = os.environ.get("BROWSER_PATH")
    if env and Path(env).exists():
        return env
    for name in _BROWSER_CANDIDATES:
        path = shutil.which(name) if not name.startswith("/") else (name if Path(name).exists()
                                                                       else None)
        if path:
            return path
    return None


@dataclass
class ExportReport:
    """What export_figures wrote."""

    written: list[Path] = field(default_factory=list)
    html: list[Path] = field(default_factory=list)
    browser: str | None = None
    reason: str | None = None
    """Why static images were not written (no browser, kaleido failed), else None."""
    notes: list[str] = field(default_factory=list)

    def describe(self) -> list[str]:
        """One line per file written, then why static images are missing, then the notes."""
        lines = [f"wrote {p}" for p in self.written + self.html]
        if self.reason:
            lines.append(f"no PNG/SVG/PDF: {self.reason}; wrote self-contained HTML instead")
        lines += [f"note: {n}" for n in self.notes]
        return lines


def export_figures(figs: Mapping[str, go.Figure], out: str | Path,
                   formats: Sequence[str] = FORMATS, scale: float = 2.0,
                   html: bool = False) -> ExportReport:
    """Write every figure as OUT/NAME.FORMAT in one kaleido session (one browser start).
    Without a browser (or if kaleido fails) writes OUT/NAME.html (plotly.js inlined) and says
    why; html=True writes the HTML as well."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise ValueError(f"unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    report = ExportReport(browser=find_browser())
    if not figs:
        return report
    # No formats asked: HTML only (html=True), nothing for kaleido to do.
    if formats and report.browser is None:
        report.reason = ("no Chromium found (kaleido needs one: install chromium, or set "
                         "BROWSER_PATH to a Chrome/Chromium executable)")
    elif formats:
        os.environ["BROWSER_PATH"] = report.browser  # choreographer reads it at launch
        import plotly.io as pio

        items = [(name, fig, fmt) for name, fig in figs.items() for fmt in formats]
        try:
            pio.write_images([f for _, f, _ in items],
                             [out / f"{n}.{fmt}" for n, _, fmt in items],
                             format=[fmt for _, _, fmt in items], scale=scale)
            report.written = [out / f"{n}.{fmt}" for n, _, fmt in items]
        except Exception as e:  # noqa: BLE001  (kaleido/choreographer raise many types)
            report.reason = f"kaleido failed with {report.browser} ({type(e).__name__}: {e})"
    if report.reason is not None or html:
        for name, fig in figs.items():
            path = out / f"{name}.html"
            fig.write_html(path, include_plotlyjs=True, full_html=True)
            report.html.append(path)
    return report
