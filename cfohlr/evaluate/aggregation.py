"""Across checkpoints of one variant (training seeds): aggregate, group_reports, format_table."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cfohlr import stats
from cfohlr.evaluate.store import SCHEMA_VERSION, EvaluationError

SUMMARY_SCHEMA = "cfohlr-eval-summary"


def aggregate(reports: Sequence[dict[str, Any]], confidence: float = 0.95,
              with_iqm: bool = False) -> dict[str, Any]:
    """Summaries across runs (checkpoints of one variant and benchmark): for every split, class
    and rollout, stats.summarize of the runs' scores (mean + t-interval, IQM + bootstrap)."""
    if not reports:
        raise EvaluationError("no evaluations to aggregate")
    first = reports[0]
    keys = ("variant", "benchmark")
    for r in reports[1:]:
        for k in keys:
            if r["checkpoint"][k] != first["checkpoint"][k]:
                raise EvaluationError(f"cannot pool {k} {first['checkpoint'][k]!r} with "
                                      f"{r['checkpoint'][k]!r}; aggregate each separately")
        for k in ("splits", "goals", "deterministic", "horizon", "n_roll", "classes"):
            if r["settings"][k] != first["settings"][k]:
                raise EvaluationError(f"evaluations differ in {k} ({first['settings'][k]!r} vs "
                                      f"{r['settings'][k]!r}); evaluate them alike")

    def summ(values: list[float]) -> dict[str, Any]:
        return stats.summarize(values, confidence, with_iqm)

    n_roll = first["settings"]["n_roll"]
    splits: dict[str, Any] = {}
    for s in first["settings"]["splits"]:
        rows = {c: None for c in first["splits"][s]["classes"]}
        rows["mean"] = None
        block: dict[str, Any] = {"classes": {}, "mean": {}}
        for c in rows:
            scores = [r["splits"][s]["mean"] if c == "mean" else r["splits"][s]["classes"][c]
                      for r in reports]
            entry = {"success": [summ([x["success"][k] for x in scores]) for k in range(n_roll)],
                     "success_max": summ([x["success_max"] for x in scores]),
                     "return": [summ([x["return"][k] for x in scores]) for k in range(n_roll)]}
            if c == "mean":
                block["mean"] = entry
            else:
                block["classes"][c] = entry
        splits[s] = block
    return {"schema": SUMMARY_SCHEMA, "schema_version": SCHEMA_VERSION,
            "variant": first["checkpoint"]["variant"], "benchmark": first["checkpoint"]["benchmark"],
            "n_runs": len(reports), "confidence": confidence,
            "checkpoints": [r["checkpoint"]["path"] for r in reports],
            "env_steps": [r["checkpoint"]["env_steps"] for r in reports],
            "settings": {k: first["settings"][k] for k in
                         ("splits", "goals", "seeds", "deterministic", "policy", "horizon", "n_roll")},
            "splits": splits}


def group_reports(reports: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict]]:
    """Reports grouped by (benchmark, variant), in first-seen order."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in reports:
        key = (str(r["checkpoint"]["benchmark"]), str(r["checkpoint"]["variant"]))
        groups.setdefault(key, []).append(r)
    return groups


def format_table(summary: dict[str, Any], iqm: bool = False) -> str:
    """A text table in the layout of the paper's per-task tables: one row per class, success
    (%) of rollout 1, 2 and max, and the mean returns; "mean +- half-width" across runs."""
    n_roll = summary["settings"]["n_roll"]
    stat = "iqm" if iqm else "mean"
    head = ([f"succ r{k + 1} %" for k in range(n_roll)] + ["succ max %"]
            + [f"return r{k + 1}" for k in range(n_roll)])
    title = (f"{summary['benchmark']} / {summary['variant']}: {summary['n_runs']} run(s), "
             f"{summary['settings']['goals']} goals per class, H={summary['settings']['horizon']}, "
             f"{summary['settings']['policy']}"
             + (f", {stat} +- {round(summary['confidence'] * 100)}% CI" if summary["n_runs"] > 1
                else ""))
    lines = [title]
    width = max([len(c) for s in summary["splits"].values() for c in s["classes"]] + [12])
    cell = 15
    lines.append(f"{'task':<{width}} " + " ".join(f"{h:>{cell}}" for h in head))

    def fmt(entry: dict[str, Any], scale: float, digits: int) -> str:
        est = entry.get(stat, entry["mean"])
        v = est["estimate"] * scale
        if est["low"] is None:
            return f"{v:.{digits}f}"
        return f"{v:.{digits}f} +- {(est['high'] - est['low']) / 2 * scale:.{digits}f}"

    for s, block in summary["splits"].items():
        lines.append(f"-- {s} " + "-" * (width + len(head) * (cell + 1) - 4 - len(s)))
        for c, entry in [*block["classes"].items(), (f"{s} mean", block["mean"])]:
            cells = ([fmt(e, 100, 1) for e in entry["success"]] + [fmt(entry["success_max"], 100, 1)]
                     + [fmt(e, 1, 0) for e in entry["return"]])
            lines.append(f"{c:<{width}} " + " ".join(f"{x:>{cell}}" for x in cells))
    return "\n".join(lines)
