"""The report's "honest reading": bullet sentences about one benchmark's groups, each computed
from their numbers (never written by hand), so the prose cannot drift from the tables."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from cfohlr import experimental, stats
from cfohlr.report.collect import Group, headline_split, variant_rank
from cfohlr.report.formatting import pct
from cfohlr.ship import million_goal_given

# The paper's claimed ordering (CFOHLR > w/o C2F, w/o HLC > VariBAD; CFOHLR above its SDVT, LDM
# and Million baselines, Tables 1-2) as (better, worse) pairs.
PAPER_ORDER = (("cfohlr", "no_c2f"), ("cfohlr", "no_hlc"), ("no_c2f", "varibad"),
               ("no_hlc", "varibad"), ("cfohlr", "varibad"), ("cfohlr", "sdvt"),
               ("cfohlr", "ldm"), ("cfohlr", "million"))
# Meta-World paper (Yu et al.), Table 1: ML10 meta-test success rates.
ANCHORS_ML10_TEST = (("RL2", 35.8), ("MAML", 31.6), ("PEARL", 13.0))


def _overlap(a: stats.Interval, b: stats.Interval) -> bool | None:
    """Whether two 95% intervals overlap; None when either is undefined (one seed)."""
    if math.isnan(a.low) or math.isnan(b.low):
        return None
    return a.low <= b.high and b.low <= a.high


# What a group is (its variant and seed) and how a run was launched (the whole launch section,
# cfohlr.config.LaunchConfig), not what it learned from. env.double_buffer (removed by issue 33;
# older config.json files still hold it) stays out too: it ordered the envs' stepping (per-row
# results equal to ~1e-7), not the method.
_NOT_A_SETTING = {"variant", "seed", "launch", "env.double_buffer"}
# Config sections only some variants read (older config.json files lack them): compared among
# those variants' checkpoints alone.
_VARIANT_SECTIONS = {"million": {"million"}, "virtual": {"sdvt", "ldm"},
                     "virtual.schedule": {"sdvt"}, "virtual.ratio_per_1e8": {"sdvt"},
                     "virtual.beta": {"ldm"}}


def setting_differences(groups: Sequence[Group]) -> dict[str, dict[str, Any]]:
    """Config fields ("section.name") whose values differ between the checkpoints of `groups`,
    each mapped to {checkpoint name: value}; launch details (_NOT_A_SETTING) left out."""
    flat: dict[str, dict[str, Any]] = {}
    for g in groups:
        for m in g.members:
            for key, value in m.config.items():
                if key in _NOT_A_SETTING:
                    continue
                if key in _VARIANT_SECTIONS and m.variant not in _VARIANT_SECTIONS[key]:
                    continue  # another variant's section: not read by this one
                items = value.items() if isinstance(value, dict) else [(None, value)]
                for name, v in items:
                    full = key if name is None else f"{key}.{name}"
                    if full in _VARIANT_SECTIONS and m.variant not in _VARIANT_SECTIONS[full]:
                        continue
                    flat.setdefault(full, {})[m.name] = v

    def readers(k: str) -> int:
        """How many of the checkpoints read field k."""
        only = _VARIANT_SECTIONS.get(k, _VARIANT_SECTIONS.get(k.split(".")[0]))
        return sum(len(g.members) for g in groups if only is None or g.variant in only)

    return {k: v for k, v in flat.items() if k not in _NOT_A_SETTING
            and (len(v) < readers(k) or len({json.dumps(x, sort_keys=True) for x in v.values()}) > 1)}


def honest_reading(groups: Sequence[Group]) -> list[str]:
    """Bullet sentences about one benchmark's groups, each computed from their numbers."""
    split = headline_split(groups)
    out: list[str] = []
    lacking = [g.variant for g in groups if split not in g.summary["splits"]]
    if lacking:
        out.append(f"Not evaluated on the {split} split, so left out of this reading: "
                   f"{', '.join(lacking)}.")
        groups = [g for g in groups if split in g.summary["splits"]]
        if not groups:
            return out
    if any(experimental.goal_observable(m.config.get("experimental"))
           for g in groups for m in g.members):
        out.append("The goal is in the observation here (an oracle): nothing has to be inferred, "
                   "so these numbers measure the learner (PPO, the policy network, the reward "
                   "scale), not task inference, and are no target for the goal-hidden runs.")
    if any(million_goal_given(m.config, m.meta) for g in groups for m in g.members):
        out.append("The goal is given here (Million's setting: its instruction's word `goal_pos` "
                   "reads the hidden goal), so nothing has to be inferred; these runs are no "
                   "target for the goal-hidden ones and are not ranked with them.")
    differ = setting_differences(groups)
    if differ:
        listed = "; ".join(f"{k} ({', '.join(f'{n}: {json.dumps(v)}' for n, v in sorted(by.items()))})"
                           for k, by in sorted(differ.items()))
        out.append(f"The checkpoints here were not all trained with the same settings, so their "
                   f"differences are not the variants' alone: {listed}.")
    seeds = {g.variant: len(g.members) for g in groups}
    out.append(_budget(groups, seeds))
    r2 = {g.variant: g.interval(split, 2) for g in groups}
    r1 = {g.variant: g.interval(split, 1) for g in groups}
    mx = {g.variant: g.interval(split, "max") for g in groups}
    if all(mx[v].estimate == 0 for v in mx):
        out.append(f"No variant succeeds on any {split} task in any rollout (0.0% everywhere): at "
                   "this budget these runs cannot rank the variants.")
    elif len(groups) > 1:
        out += _ranking(r2, seeds, split)
        out += _paper_order(r2, split)
    diffs = ", ".join(f"{v} {100 * (r2[v].estimate - r1[v].estimate):+.1f}" for v in r2)
    out.append(f"Rollout 2 minus rollout 1 ({split} success, percentage points; positive: the second "
               f"rollout of a task succeeds more often than the first): {diffs}.")
    lat = {g.variant: g.latent_interval("category") for g in groups}
    lat = {v: ci for v, ci in lat.items() if ci is not None}
    if len(lat) > 1:
        b = max(lat, key=lambda v: (lat[v].estimate, -variant_rank(v)[0]))
        out.append(f"Highest latent silhouette by task class: {b} ({lat[b].estimate:+.3f}); "
                   "a clustering score of the task latents, not a success measure.")
    if (split == "test" and len(groups) > 1
            and all("train" in g.summary["splits"] for g in groups)):
        # ML10's test tasks may all fail at these budgets while the trained-on tasks show what
        # was learned: the same ranking on the train split, said as such.
        train_r2 = {g.variant: g.interval("train", 2) for g in groups}
        if any(ci.estimate > 0 for ci in train_r2.values()):
            out += _ranking(train_r2, seeds, "train")
    if groups[0].benchmark == "ml10" and split == "test":
        best_r2 = max(r2[v].estimate for v in r2)
        anchors = ", ".join(f"{n} {p:.1f}%" for n, p in ANCHORS_ML10_TEST)
        n_below = sum(1 for _, p in ANCHORS_ML10_TEST if 100 * best_r2 < p)
        out.append(f"The best test rollout-2 success here ({pct(best_r2)}%) is below {n_below} of "
                   f"the 3 published ML10 anchors ({anchors}); their settings and budgets differ, "
                   "so this places the numbers, it does not rank the methods.")
    return out


def _budget(groups: Sequence[Group], seeds: dict[str, int]) -> str:
    """Whether the checkpoints trained for the same env steps, with the seeds per variant."""
    steps = sorted({s for g in groups for s in g.env_steps})
    seed_text = ", ".join(f"{v} {n}" for v, n in seeds.items())
    if len(steps) == 1:
        return (f"Every checkpoint here trained for {steps[0]:,} env steps (seeds: {seed_text}). "
                "The paper trains for hundreds of millions of env steps: these are small runs, "
                "not paper-level results.")
    return (f"The budgets differ ({steps[0]:,} to {steps[-1]:,} env steps; seeds: "
            f"{seed_text}), so this is not an equal-budget comparison. The paper trains for "
            "hundreds of millions of env steps: these are small runs, not paper-level results.")


def _ranking(r2: dict[str, stats.Interval], seeds: dict[str, int], split: str) -> list[str]:
    """The best variant by rollout-2 success (or the tie), then each other variant and whether
    the 95% intervals separate it from the best."""
    ranked = sorted(r2, key=lambda v: (-round(r2[v].estimate, 12), variant_rank(v)))
    top = r2[ranked[0]].estimate
    best = [v for v in ranked if round(r2[v].estimate, 12) == round(top, 12)]
    if len(best) > 1:
        return [f"Highest {split} rollout-2 success: a tie between {', '.join(best)} at "
                f"{pct(top)}%."]
    b = best[0]
    out = [f"Highest {split} rollout-2 success: {b} at {pct(top)}% "
           f"({seeds[b]} seed{'s' if seeds[b] != 1 else ''})."]
    for v in ranked[1:]:
        ov = _overlap(r2[b], r2[v])
        if ov is None:
            why = ("one seed on at least one side, so there is no interval and the "
                   "difference is untested")
        elif ov:
            why = f"the 95% intervals overlap, so these seeds do not separate it from {b}"
        else:
            why = f"its 95% interval lies entirely below {b}'s"
        out.append(f"{v}: {pct(r2[v].estimate)}%; {why}.")
    return out


def _paper_order(r2: dict[str, stats.Interval], split: str) -> list[str]:
    """How many of the paper's claimed (better, worse) pairs present here agree (none: [])."""
    pairs = [(a, b) for a, b in PAPER_ORDER if a in r2 and b in r2]
    if not pairs:
        return []
    agree = [(a, b) for a, b in pairs if r2[a].estimate > r2[b].estimate]
    separated = [(a, b) for a, b in agree if _overlap(r2[a], r2[b]) is False]
    listed = "; ".join(f"{a} vs {b}: {pct(r2[a].estimate)}% vs {pct(r2[b].estimate)}%"
                       for a, b in pairs)
    return [f"The paper's ordering (CFOHLR > w/o C2F, w/o HLC > VariBAD; CFOHLR > SDVT, LDM, "
            f"Million) on {split} "
            f"rollout-2 success: {len(agree)} of the {len(pairs)} pairs present have "
            f"their means in the paper's order, {len(separated)} of them with "
            f"non-overlapping 95% intervals ({listed})."]
