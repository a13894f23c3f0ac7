"""The report's learning-curve chart as SVG text, written by hand (a few polylines):
matplotlib is not a dependency, and kaleido's SVG/PNG embed random element ids and renderer
details, so they would not be byte-stable."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence

import numpy as np

from cfohlr.report.formatting import steps_short

VARIANT_COLOURS = {"cfohlr": "#1f77b4", "no_c2f": "#ff7f0e", "no_hlc": "#2ca02c",
                   "gmvae": "#9467bd", "varibad": "#d62728", "sdvt": "#8c564b",
                   "ldm": "#e377c2", "million": "#17becf"}
EXTRA_COLOURS = ("#7f7f7f", "#bcbd22", "#aec7e8")


def line_colour(variant: str, i: int) -> str:
    """The variant's colour; the i-th of EXTRA_COLOURS for other names."""
    return VARIANT_COLOURS.get(variant, EXTRA_COLOURS[i % len(EXTRA_COLOURS)])


def _nice_ticks(hi: float, n: int = 5) -> list[float]:
    if hi <= 0:
        return [0.0]
    raw = hi / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [i * step for i in range(int(hi / step + 1e-9) + 1)]


def curves_svg(lines: Sequence[tuple[str, str, np.ndarray, np.ndarray]], title: str,
               y_label: str) -> str:
    """A line chart as SVG text: lines are (label, colour, x env steps (M,), y success in [0, 1]
    (M,)); y axis 0-100%. Fixed formatting, so the same data give the same bytes."""
    W, H, L, R, T, B = 820, 420, 70, 200, 50, 55
    pw, ph = W - L - R, H - T - B
    x_max = max([float(x[-1]) for _, _, x, _ in lines if len(x)] + [1.0])
    ticks = _nice_ticks(x_max)
    x_hi = max(ticks[-1], x_max)

    def px(x: float) -> str:
        return f"{L + pw * x / x_hi:.1f}"

    def py(y: float) -> str:
        return f"{T + ph * (1.0 - y):.1f}"

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
           f'viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">',
           f'<rect x="0" y="0" width="{W}" height="{H}" fill="white"/>',
           f'<text x="{L}" y="24" font-size="14">{html.escape(title)}</text>']
    for k in range(6):
        y = k / 5
        out.append(f'<line x1="{L}" y1="{py(y)}" x2="{L + pw}" y2="{py(y)}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{L - 8}" y="{float(py(y)) + 4:.1f}" text-anchor="end">'
                   f'{100 * y:.0f}%</text>')
    for t in ticks:
        out.append(f'<line x1="{px(t)}" y1="{T + ph}" x2="{px(t)}" y2="{T + ph + 5}" stroke="#333"/>')
        out.append(f'<text x="{px(t)}" y="{T + ph + 19}" text-anchor="middle">{steps_short(t)}</text>')
    out.append(f'<rect x="{L}" y="{T}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>')
    out.append(f'<text x="{L + pw / 2:.1f}" y="{H - 12}" text-anchor="middle">env steps</text>')
    out.append(f'<text x="16" y="{T + ph / 2:.1f}" text-anchor="middle" '
               f'transform="rotate(-90 16 {T + ph / 2:.1f})">{html.escape(y_label)}</text>')
    for i, (label, colour, x, y) in enumerate(lines):
        if len(x) == 1:
            out.append(f'<circle cx="{px(float(x[0]))}" cy="{py(float(y[0]))}" r="3" fill="{colour}"/>')
        elif len(x):
            pts = " ".join(f"{px(float(a))},{py(float(b))}" for a, b in zip(x, y))
            out.append(f'<polyline fill="none" stroke="{colour}" stroke-width="2" points="{pts}"/>')
        ly = T + 14 + 20 * i
        out.append(f'<line x1="{L + pw + 15}" y1="{ly - 4}" x2="{L + pw + 40}" y2="{ly - 4}" '
                   f'stroke="{colour}" stroke-width="2"/>')
        out.append(f'<text x="{L + pw + 46}" y="{ly}">{html.escape(label)}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"
