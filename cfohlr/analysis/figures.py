"""Plotly figures of the analyses: pure functions of data, each returning a
plotly.graph_objects.Figure.

Builders take the data objects of cfohlr.evaluate (eval.json dicts, aggregate summaries),
cfohlr.analysis.progress (progress.csv columns) and cfohlr.analysis.latents / gates / replay;
they read no files, run no agent and write nothing. cfohlr.analysis.figure_set gathers the
paper's figure set for a checkpoint; cfohlr.analysis.export writes figures to files.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import plotly.graph_objects as go

from cfohlr.analysis.latents import LatentSet, embed_2d, latent_scores

if TYPE_CHECKING:
    from cfohlr.analysis.gates import Counterfactual, GateDiff, GateTable
    from cfohlr.analysis.replay import Recording

_TEMPLATE = "plotly_white"


def palette(n: int) -> list[str]:
    """n distinct colours (Plotly's qualitative sets, cycled past 50)."""
    from plotly.colors import qualitative as q

    colours = q.D3 + q.Set2 + q.Pastel1 + q.Dark24 + q.Light24
    return [colours[i % len(colours)] for i in range(n)]


def _layout(fig: go.Figure, title: str, **kw: Any) -> go.Figure:
    fig.update_layout(template=_TEMPLATE, title={"text": title, "x": 0.01},
                      margin={"l": 60, "r": 20, "t": 60, "b": 50}, **kw)
    return fig


# --------------------------------------------------------------------------------------------
# Learning curves


DEFAULT_CURVES: tuple[tuple[str, ...], ...] = (("success_r1", "success_r2", "success_max"),
                                               ("return_r1", "return_r2"))


def learning_curves_figure(runs: Mapping[str, Mapping[str, np.ndarray]],
                           panels: Sequence[Sequence[str]] = DEFAULT_CURVES,
                           x: str = "env_steps", smooth: int = 1) -> go.Figure:
    """Training curves against env steps: one panel per group of progress.csv columns (default:
    success per rollout, returns per rollout), one line per run and column. runs: {label:
    {column: (rows,)}} as cfohlr.analysis.progress.read_progress gives them. smooth:
    moving-average window in iterations. Columns a run lacks are skipped."""
    from plotly.subplots import make_subplots

    data = dict(runs)
    fig = make_subplots(rows=len(panels), cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        subplot_titles=[", ".join(p) for p in panels])
    dashes = ["solid", "dash", "dot", "dashdot", "longdash"]
    for row, metrics in enumerate(panels, start=1):
        if all(m.startswith("success") for m in metrics):
            fig.update_yaxes(range=[-0.02, 1.02], row=row, col=1)
        colours = palette(len(metrics))
        for r, (label, cols) in enumerate(data.items()):
            for m, metric in enumerate(metrics):
                if metric not in cols:
                    continue
                y, xs = cols[metric], cols[x]
                # NaN: no measurement that iteration (e.g. success when every env was virtual).
                keep = np.isfinite(y)
                y, xs = y[keep], xs[keep]
                if smooth > 1 and len(y) >= smooth:
                    y = np.convolve(y, np.ones(smooth) / smooth, mode="valid")
                    xs = xs[smooth - 1:]
                fig.add_trace(go.Scatter(x=xs, y=y, mode="lines", name=f"{label}: {metric}",
                                         line={"color": colours[m],
                                               "dash": dashes[r % len(dashes)]}),
                              row=row, col=1)
    fig.update_xaxes(title_text=x.replace("_", " "), row=len(panels), col=1)
    return _layout(fig, "Learning curves", height=300 + 250 * len(panels))


DIAGNOSTICS = {
    "belief": ("What the belief holds over training (end of rollout 1)",
               (("belief/posterior_std", "belief/mean_spread"), ("belief/goal_readout_m",)),
               "belief/kl_dim"),
    "gate": ("Expert gates over training (train classes' instructions)",
             (("gate/entropy_mean",), ("gate/tv_mean",)), "gate/usage"),
    "virtual": ("Virtual rewards over training (sdvt, ldm)",
                (("virtual/frac", "virtual/p"), ("virtual/reward_mean", "virtual/env_reward_mean")),
                None),
}
"""kind -> (title, fixed panels, prefix of the per-dimension / per-expert panel or None)."""


def diagnostics_figure(progress: Mapping[str, np.ndarray], kind: str, smooth: int = 1
                       ) -> go.Figure | None:
    """The per-iteration belief or gate diagnostics of a run (cfohlr.algo.belief_diagnostics)
    against env steps: progress {column: (rows,)}, kind "belief" or "gate". None when the run
    logged none of them (checkpoints trained before they existed)."""
    title, fixed, prefix = DIAGNOSTICS[kind]
    panels = [[c for c in group if c in progress] for group in fixed]
    per = [] if prefix is None else sorted(
        (c for c in progress if c.startswith(prefix)),
        key=lambda c: int(c[len(prefix):]) if c[len(prefix):].isdigit() else 0)
    panels = [p for p in [*panels, per] if p]
    if not panels:
        return None
    fig = learning_curves_figure({"run": progress}, panels=panels, smooth=smooth)
    fig.update_layout(title=title)
    return fig


# --------------------------------------------------------------------------------------------
# Evaluation


def eval_figure(report: Mapping[str, Any], split: str = "test") -> go.Figure:
    """Success rate (%) per task class and rollout (1, 2, max) from an eval.json dict or an
    across-run summary (cfohlr.evaluate.aggregate; error bars = the 95% interval)."""
    if split not in report["splits"]:
        raise ValueError(f"the evaluation has no {split} split (has {list(report['splits'])})")
    block = report["splits"][split]
    rows = [*block["classes"].items(), (f"{split} mean", block["mean"])]
    n_roll = report["settings"]["n_roll"]
    series = [(f"rollout {k + 1}", lambda e, k=k: e["success"][k]) for k in range(n_roll)]
    series.append(("max", lambda e: e["success_max"]))
    colours = palette(len(series))
    fig = go.Figure()
    for i, (name, get) in enumerate(series):
        ys, err = [], []
        for _, entry in rows:
            v = get(entry)
            if isinstance(v, Mapping):  # a summary: {"mean": Interval, ...}
                est = v["mean"]
                ys.append(100 * est["estimate"])
                err.append(0.0 if est["low"] is None else 100 * (est["high"] - est["low"]) / 2)
            else:
                ys.append(100 * v)
                err.append(0.0)
        fig.add_trace(go.Bar(x=[c for c, _ in rows], y=ys, name=name, marker_color=colours[i],
                             error_y={"type": "data", "array": err, "visible": any(err)}))
    who = report.get("variant") or report.get("checkpoint", {}).get("variant", "")
    runs = report.get("n_runs", 1)
    return _layout(fig, f"Success per task ({split}, {who}, {runs} run(s), "
                        f"{report['settings']['goals']} goals)", barmode="group",
                   yaxis={"title": "success rate (%)", "range": [0, 105]})


# --------------------------------------------------------------------------------------------
# Latents


def latent_scatter_figure(xy: np.ndarray, labels: Sequence[Any], title: str,
                          centroids: bool = True, hover: Sequence[str] | None = None,
                          legend_title: str = "", customdata: Sequence[Any] | None = None
                          ) -> go.Figure:
    """2-D points coloured by label, with each label's centroid as a larger marker; customdata
    (one row per point) travels with a point's selection event."""
    xy = np.asarray(xy)
    labels = np.asarray([str(v) for v in labels])
    names = list(dict.fromkeys(labels.tolist()))
    colours = palette(len(names))
    fig = go.Figure()
    for i, name in enumerate(names):
        m = labels == name
        fig.add_trace(go.Scattergl(
            x=xy[m, 0], y=xy[m, 1], mode="markers", name=name, legendgroup=name,
            marker={"size": 4, "color": colours[i], "opacity": 0.6},
            text=None if hover is None else np.asarray(hover)[m], hoverinfo="text+name",
            customdata=None if customdata is None else [customdata[j] for j in np.flatnonzero(m)]))
        if centroids:
            c = xy[m].mean(0)
            fig.add_trace(go.Scatter(
                x=[c[0]], y=[c[1]], mode="markers", name=f"{name} centroid", legendgroup=name,
                showlegend=False,
                marker={"size": 14, "color": colours[i], "symbol": "x", "line": {"width": 1}}))
    return _layout(fig, title, legend_title_text=legend_title,
                   xaxis={"title": "dim 1", "zeroline": False},
                   yaxis={"title": "dim 2", "zeroline": False})


def latent_holistic_figure(latents: LatentSet, method: str = "tsne", steps: str = "all",
                           stride: int = 10, seed: int = 0) -> go.Figure:
    """Holistic view: every category's latents, coloured by category, with centroids; the title
    carries the silhouette by category (computed on z, not on the 2-D embedding)."""
    x, ep, t = latents.points(steps, stride)
    xy = embed_2d(x, method, seed, store=latents.embedding_store)
    scores = latent_scores(latents, steps, stride)
    cats = np.array(latents.categories)[ep]
    hover, data = _point_labels(latents, ep, t)
    return latent_scatter_figure(
        xy, cats, f"Task latents by category ({method.upper()}; silhouette "
                  f"{_fmt(scores.category)}, within-category by instance "
                  f"{_fmt(scores.instance_mean)})", hover=hover, legend_title="category",
        customdata=data)


def _point_labels(latents: LatentSet, ep: np.ndarray, t: np.ndarray
                  ) -> tuple[list[str], list[list[Any]]]:
    """Each point's hover text (its task, instance, t and where t falls: rollout and step) and
    customdata [task_id, t] (the workbench opens the Replay page there on a click)."""
    hover, data = [], []
    H = latents.horizon
    for e, s in zip(ep.tolist(), t.tolist()):
        k = (s - 1) // H + 1 if s > 0 else 1
        task, _, inst = latents.task_ids[e].rpartition("/")
        hover.append(f"{task} instance {inst}<br>t={s}: rollout {k}, step {s - (k - 1) * H}")
        data.append([latents.task_ids[e], int(s)])
    return hover, data


def latent_local_figure(latents: LatentSet, category: str, method: str = "tsne",
                        steps: str = "all", stride: int = 10, seed: int = 0) -> go.Figure:
    """Local view: one category's latents coloured by instance (goal)."""
    if category not in latents.categories:
        raise ValueError(f"no latents of {category!r}; have {sorted(set(latents.categories))}")
    x, ep, t = latents.points(steps, stride)
    keep = np.array(latents.categories)[ep] == category
    x, ep, t = x[keep], ep[keep], t[keep]
    xy = embed_2d(x, method, seed, store=latents.embedding_store)
    inst = latents.instances[ep]
    score = latent_scores(latents, steps, stride).instance.get(category, math.nan)
    hover, data = _point_labels(latents, ep, t)
    return latent_scatter_figure(xy, [f"goal {i}" for i in inst],
                                 f"{category}: latents by instance ({method.upper()}; "
                                 f"silhouette {_fmt(score)})", hover=hover,
                                 legend_title="instance", customdata=data)


def _fmt(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:+.2f}"


# --------------------------------------------------------------------------------------------
# Gates


def gate_heatmap_figure(table: GateTable, held_out: Collection[str] = ()) -> go.Figure:
    """Heatmap of alpha (instructions x experts) with each row's gate entropy; rows named in
    `held_out` (classes training never saw) are marked "held out", the others "train" when
    there are both."""
    alpha = table.alpha
    K = alpha.shape[1]
    ent = table.entropy
    mark = ({lab: " · held out" if lab in held_out else " · train" for lab in table.labels}
            if held_out else {})
    rows = [f"{lab}{mark.get(lab, '')} (H={e:.2f})" for lab, e in zip(table.labels, ent)]
    fig = go.Figure(go.Heatmap(
        z=alpha, x=[f"expert {j}" for j in range(K)], y=rows, zmin=0.0, zmax=1.0,
        colorscale="Viridis", colorbar={"title": "alpha"},
        texttemplate="%{z:.2f}", hovertext=[[t] * K for t in table.texts],
        hovertemplate="%{y}<br>%{x}: %{z:.3f}<br>%{hovertext}<extra></extra>"))
    return _layout(fig, f"Expert gate per instruction (entropy in nats, max {table.max_entropy:.2f})",
                   yaxis={"autorange": "reversed"},
                   height=max(300, 60 + 26 * len(rows)))


def mixture_figure(latents: LatentSet, rollout: int = 1) -> go.Figure:
    """Heatmap of the mean mixture weights q(y = k | h) per task class at the end of rollout
    `rollout` (1-based), from a LatentSet with probs: which of the K components each class's
    belief puts its mass on (SDVT's occupancy loss makes the high-index ones fall out of use).
    Raises ValueError without probs."""
    if latents.probs is None:
        raise ValueError("this latent set has no mixture weights (a Gaussian latent, or a view "
                         "collected before they were kept)")
    classes = list(dict.fromkeys(latents.categories))
    cats = np.array(latents.categories)
    p = latents.probs[:, rollout - 1]
    mean = np.stack([p[cats == c].mean(0) for c in classes])
    K = mean.shape[1]
    fig = go.Figure(go.Heatmap(
        z=mean, x=[f"y = {k}" for k in range(K)], y=classes, zmin=0.0, zmax=1.0,
        colorscale="Viridis", colorbar={"title": "q(y | h)"}, texttemplate="%{z:.2f}",
        hovertemplate="%{y}<br>%{x}: %{z:.3f}<extra></extra>"))
    return _layout(fig, f"Mixture weights q(y | h) at the end of rollout {rollout} (mean per class)",
                   yaxis={"autorange": "reversed"}, height=max(300, 60 + 26 * len(classes)))


def gate_difference_figure(diff: GateDiff) -> go.Figure:
    """Gate weights of two texts side by side, and their difference."""
    K = len(diff.alpha_a)
    x = [f"expert {j}" for j in range(K)]
    ea, eb = diff.entropies
    c = palette(3)
    fig = go.Figure([
        go.Bar(x=x, y=diff.alpha_a, name=f"A (H={ea:.2f}): {_short(diff.texts[0])}",
               marker_color=c[0]),
        go.Bar(x=x, y=diff.alpha_b, name=f"B (H={eb:.2f}): {_short(diff.texts[1])}",
               marker_color=c[1]),
        go.Scatter(x=x, y=diff.diff, name="B - A", mode="markers+lines", marker_color=c[2]),
    ])
    return _layout(fig, f"Gate of two instructions (total variation {diff.total_variation:.3f})",
                   barmode="group", yaxis_title="alpha",
                   legend={"orientation": "h", "y": -0.2})


def counterfactual_figure(cf: Counterfactual) -> go.Figure:
    """Success and return per rollout with the task's own and the swapped-in instruction."""
    from plotly.subplots import make_subplots

    n_roll = cf.success.shape[-1]
    x = [f"rollout {k + 1}" for k in range(n_roll)]
    fig = make_subplots(rows=1, cols=2, subplot_titles=("success rate (%)", "return"))
    c = palette(2)
    for i, name in enumerate(("own instruction", f"counterfactual: {_short(cf.instruction)}")):
        fig.add_trace(go.Bar(x=x, y=100 * cf.success[i].mean(0), name=name, marker_color=c[i],
                             legendgroup=name), row=1, col=1)
        fig.add_trace(go.Bar(x=x, y=cf.returns[i].mean(0), name=name, marker_color=c[i],
                             legendgroup=name, showlegend=False), row=1, col=2)
    fig.update_yaxes(range=[0, 105], row=1, col=1)
    tasks = ", ".join(cf.task_ids[:3]) + (" ..." if len(cf.task_ids) > 3 else "")
    return _layout(fig, f"Counterfactual instruction on {tasks}", barmode="group",
                   legend={"orientation": "h", "y": -0.2})


def _short(text: str, n: int = 40) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


# --------------------------------------------------------------------------------------------
# Recorded episodes


def episode_figure(rec: Recording) -> go.Figure:
    """Reward, success and the latent z_t along a recorded meta-episode."""
    from plotly.subplots import make_subplots

    t = np.arange(rec.n_frames)
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        subplot_titles=("reward (markers: success)", "posterior mean of z"))
    fig.add_trace(go.Scatter(x=t, y=rec.reward, mode="lines", name="reward"), row=1, col=1)
    s = rec.success > 0
    fig.add_trace(go.Scatter(x=t[s], y=rec.reward[s], mode="markers", name="success",
                             marker={"color": "green", "size": 4}), row=1, col=1)
    for j in range(rec.z.shape[1]):
        fig.add_trace(go.Scatter(x=t, y=rec.z[:, j], mode="lines", name=f"z[{j}]"), row=2, col=1)
    for b in t[(rec.step == 0) & (t > 0)]:
        fig.add_vline(x=float(b), line={"color": "grey", "dash": "dash"})
    fig.update_xaxes(title_text="frame", row=2, col=1)
    succ = ", ".join(f"{v:.0f}" for v in rec.rollout_success())
    return _layout(fig, f"Episode {rec.meta.get('task_id')} (success per rollout: {succ})",
                   height=600)


def trajectory_figure(rec: Recording, body: str = "hand") -> go.Figure:
    """3-D path of one body's first geom (default the gripper hand) over the frames, coloured by
    rollout, with the sites (goal markers) of the first frame."""
    bodies = rec.meta.get("body_names", [])
    idx = [i for i, b in enumerate(bodies) if b == body]
    if not idx:
        raise ValueError(f"no geom of body {body!r} in the recording")
    p = rec.geom_xpos[:, idx[0]]
    fig = go.Figure()
    for k, colour in zip(range(int(rec.meta["n_roll"])), palette(int(rec.meta["n_roll"]))):
        m = rec.rollout == k
        fig.add_trace(go.Scatter3d(x=p[m, 0], y=p[m, 1], z=p[m, 2], mode="lines",
                                   name=f"rollout {k + 1}", line={"color": colour, "width": 5}))
    sites = rec.site_xpos[0]
    fig.add_trace(go.Scatter3d(x=sites[:, 0], y=sites[:, 1], z=sites[:, 2], mode="markers",
                               name="sites", text=rec.meta.get("site_names"),
                               marker={"size": 3, "color": "black"}))
    return _layout(fig, f"{body} trajectory, {rec.meta.get('task_id')}",
                   scene={"aspectmode": "data"})
