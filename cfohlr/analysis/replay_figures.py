"""Figures of recorded meta-episodes for the replay: reward, success and z_t over the frames,
and the expert gate weights, each for one recording or for a recording and its counterfactual
(the same task under an edited instruction) drawn together.

The gate alpha = softmax(W z_instr) reads only the instruction, so it is one (K,) vector per
recording, the same at every frame; the latent z_t changes at every frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import plotly.graph_objects as go

from cfohlr.analysis.figures import palette
from cfohlr.analysis.replay import Recording

PAIR_LABELS = ("own instruction", "edited instruction")
"""How the pair's traces are named: the original recording, then the counterfactual."""
_DASH = ("solid", "dot")


def _successes(rec: Recording) -> str:
    return ", ".join(f"{v:.0f}" for v in rec.rollout_success())


def replay_figure(rec: Recording, other: Recording | None = None,
                  labels: Sequence[str] = PAIR_LABELS) -> go.Figure:
    """Reward (success marked) and z_t (posterior mean, one line per dimension) over the
    frames of `rec`, and of `other` dotted in the same colours; rollout boundaries dashed."""
    from plotly.subplots import make_subplots

    recs = [rec] if other is None else [rec, other]
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        subplot_titles=("reward (markers: success)", "posterior mean of z"))
    colours = palette(max(r.z.shape[1] for r in recs) + 1)
    for i, r in enumerate(recs):
        name = "" if other is None else f" ({labels[i]})"
        group = labels[i] if other is not None else None
        t = np.arange(r.n_frames)
        line = {"color": colours[0], "dash": _DASH[i]}
        fig.add_trace(go.Scatter(x=t, y=r.reward, mode="lines", name=f"reward{name}", line=line,
                                 legendgroup=group), row=1, col=1)
        s = r.success > 0
        fig.add_trace(go.Scatter(x=t[s], y=r.reward[s], mode="markers", name=f"success{name}",
                                 marker={"color": "green", "size": 4,
                                         "symbol": "circle" if i == 0 else "x"},
                                 legendgroup=group), row=1, col=1)
        for j in range(r.z.shape[1]):
            fig.add_trace(go.Scatter(x=t, y=r.z[:, j], mode="lines", name=f"z[{j}]{name}",
                                     line={"color": colours[1 + j], "dash": _DASH[i]},
                                     legendgroup=group), row=2, col=1)
    t = np.arange(rec.n_frames)
    for b in t[(rec.step == 0) & (t > 0)]:
        fig.add_vline(x=float(b), line={"color": "grey", "dash": "dash"})
    fig.update_xaxes(title_text="frame", row=2, col=1)
    title = f"Episode {rec.meta.get('task_id')}: success per rollout {_successes(rec)}"
    if other is not None:
        title = (f"{rec.meta.get('task_id')}: success own {_successes(rec)}, edited "
                 f"{_successes(other)} (dotted)")
    # The legend below the plots: beside them it took a third of a half-width column.
    fig.update_layout(template="plotly_white", title={"text": title, "x": 0.01}, height=640,
                      margin={"l": 60, "r": 20, "t": 60, "b": 50}, hovermode="x unified",
                      legend={"orientation": "h", "y": -0.12, "x": 0, "yanchor": "top"})
    return fig


def gate_figure(rec: Recording, other: Recording | None = None,
                labels: Sequence[str] = PAIR_LABELS) -> go.Figure | None:
    """Bars of the gate weights alpha (K,) per expert, beside the counterfactual's when given,
    with the total variation between them; None for a variant without a gate."""
    recs = [r for r in ([rec] if other is None else [rec, other]) if r.gate is not None]
    if not recs:
        return None
    K = len(recs[0].gate)
    fig = go.Figure()
    for r, label, colour in zip(recs, labels, palette(2)):
        text = r.meta.get("instruction", "")
        fig.add_trace(go.Bar(x=[f"expert {j}" for j in range(K)], y=r.gate,
                             name=label if len(recs) > 1 else "alpha", marker_color=colour,
                             hovertext=[text] * K, hovertemplate="%{x}: %{y:.3f}<br>%{hovertext}"
                                                                 "<extra></extra>"))
    title = "Gate weights (the instruction's; the same at every frame)"
    if len(recs) == 2:
        tv = 0.5 * float(np.abs(np.asarray(recs[0].gate) - np.asarray(recs[1].gate)).sum())
        title = f"Gate weights, own vs edited instruction (total variation {tv:.3f})"
    fig.update_layout(template="plotly_white", barmode="group", height=300,
                      title={"text": title, "x": 0.01, "font": {"size": 13}},
                      yaxis={"title": "alpha", "range": [0, 1]},
                      margin={"l": 60, "r": 20, "t": 50, "b": 40})
    return fig
