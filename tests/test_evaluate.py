"""Evaluation: interval arithmetic, eval.json schema and round trip, aggregation across runs,
the table, the command line, and clear errors for bad requests."""

import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr import evaluate as evaluate_mod
from cfohlr.cli.evaluate import main
from cfohlr.config import preset
from cfohlr.evaluate import (
    SCHEMA_VERSION,
    EvaluationError,
    aggregate,
    evaluate_checkpoint,
    format_table,
    is_stale,
    plan_evaluation,
    read_eval,
    validate_eval,
    write_eval,
)
from cfohlr.models.factory import build_modules
from cfohlr.progress import UPDATES, step_counter
from cfohlr.stats import bootstrap_interval, iqm, summarize, t_interval


def make_checkpoint(path, variant="no_c2f", seed=0, env_steps=960):
    """Random weights, smoke benchmark; no_c2f needs no sentence encoder."""
    cfg = dataclasses.replace(preset("smoke"), variant=variant, seed=seed)
    torch.manual_seed(seed)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 0, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": variant, "benchmark": "smoke", "seed": seed, "iteration": 1,
            "env_steps": env_steps, "wall_time_s": 1.0}
    return ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ck") / "checkpoint")


@pytest.fixture(scope="module")
def report(ckpt):
    return evaluate_checkpoint(ckpt, split="both", goals=2, horizon=20, progress=False,
                               command="pytest")


# ------------------------------------------------------------------------------ statistics


def test_t_interval_matches_a_hand_computation():
    x = [0.2, 0.4, 0.9]
    mean = 0.5
    s = math.sqrt(((0.2 - mean) ** 2 + (0.4 - mean) ** 2 + (0.9 - mean) ** 2) / 2)  # ddof 1
    t_975_df2 = 4.302652729911275  # t-table: two-sided 95%, 2 degrees of freedom
    half = t_975_df2 * s / math.sqrt(3)
    ci = t_interval(x)
    assert ci.estimate == pytest.approx(mean)
    assert ci.low == pytest.approx(mean - half)
    assert ci.high == pytest.approx(mean + half)
    assert ci.half_width == pytest.approx(0.8956, abs=1e-4)
    assert ci.n == 3


def test_intervals_of_one_run_are_undefined_not_errors():
    ci = t_interval([0.7])
    assert ci.estimate == 0.7 and math.isnan(ci.low) and math.isnan(ci.high)
    assert ci.to_dict()["low"] is None
    with pytest.raises(ValueError, match="no values"):
        t_interval([])
    with pytest.raises(ValueError, match="finite"):
        t_interval([0.1, float("nan")])


def test_iqm_and_its_bootstrap_interval():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert iqm([1, 2, 100]) == pytest.approx(np.mean([1, 2, 100]))  # n < 4: nothing trimmed
    x = [0.1, 0.3, 0.35, 0.4, 0.5, 0.9]
    a, b = bootstrap_interval(x, seed=3), bootstrap_interval(x, seed=3)
    assert a == b
    assert a.low <= a.estimate <= a.high
    s = summarize(x, with_iqm=True)
    assert set(s) == {"mean", "iqm", "values"}


def test_nested_bootstrap_weights_strata_equally_and_resamples_both_levels():
    """Estimate: mean over runs of the mean over strata (a class of 1 goal counts as much as one
    of 3); constant values give a zero-width interval; a run-to-run spread widens it."""
    from cfohlr.stats import nested_bootstrap_interval

    runs = [[[1.0, 1.0, 1.0], [0.0]], [[0.0, 0.0], [1.0, 0.0]]]
    ci = nested_bootstrap_interval(runs, seed=1)
    assert ci.estimate == pytest.approx(np.mean([(1.0 + 0.0) / 2, (0.0 + 0.5) / 2]))
    assert ci.n == 2 and ci.low <= ci.estimate <= ci.high
    assert ci == nested_bootstrap_interval(runs, seed=1)  # deterministic for a seed
    flat = nested_bootstrap_interval([[[0.5, 0.5]], [[0.5]]])
    assert (flat.low, flat.estimate, flat.high) == pytest.approx((0.5, 0.5, 0.5))
    goals_only = nested_bootstrap_interval([[[0.0, 1.0] * 10]])  # one run: the goals alone
    apart = nested_bootstrap_interval([[[0.0, 1.0] * 10], [[0.0, 1.0] * 10]])
    spread = nested_bootstrap_interval([[[0.0, 0.0] * 10], [[1.0, 1.0] * 10]])
    assert goals_only.low < 0.5 < goals_only.high
    assert spread.high - spread.low > apart.high - apart.low  # seeds that disagree: wider
    with pytest.raises(ValueError):
        nested_bootstrap_interval([[]])


# ------------------------------------------------------------------------------ eval.json


def test_eval_json_is_written_into_the_checkpoint_and_round_trips(ckpt, report):
    assert (ckpt / "eval.json").exists()
    assert read_eval(ckpt) == report
    assert read_eval(ckpt / "eval.json") == report
    assert report["schema"] == "cfohlr-eval" and report["schema_version"] == SCHEMA_VERSION
    settings = report["settings"]
    assert settings["splits"] == ["train", "test"]
    assert settings["goals"] == 2 and settings["horizon"] == 20 and settings["n_roll"] == 2
    assert settings["deterministic"] is True and settings["policy"] == "mean action"
    assert settings["command"] == "pytest"
    assert report["checkpoint"]["env_steps"] == 960
    assert report["timing"]["env_steps"] == 2 * 2 * 2 * 20  # 2 splits x 2 goals x 2 x H
    assert not is_stale(report, {"env_steps": 960}) and is_stale(report, {"env_steps": 1920})


def test_eval_scores_are_means_of_the_episodes(report):
    for split in ("train", "test"):
        ep = report["episodes"][split]
        success, returns = np.array(ep["success"]), np.array(ep["return"])
        assert success.shape == (2, 2)
        cls = report["splits"][split]["classes"]["reach-v3"]
        assert cls["n_goals"] == 2 and cls["n_episodes"] == 2
        np.testing.assert_allclose(cls["return"], returns.mean(0))
        np.testing.assert_allclose(cls["success"], success.mean(0))
        assert cls["success_max"] == pytest.approx(success.max(1).mean())
        assert report["splits"][split]["mean"]["return"] == pytest.approx(cls["return"])


def test_validate_rejects_foreign_newer_and_inconsistent_files(tmp_path, report):
    newer = dict(report, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(EvaluationError, match="newer"):
        validate_eval(newer)
    with pytest.raises(EvaluationError, match="not a CFOHLR eval"):
        validate_eval({"schema": "something-else"})
    broken = copy.deepcopy(report)
    broken["splits"]["test"]["classes"]["reach-v3"]["success"] = [0.0]
    with pytest.raises(EvaluationError, match="rollouts"):
        validate_eval(broken)
    (tmp_path / "eval.json").write_text("{not json")
    with pytest.raises(EvaluationError, match="unreadable"):
        read_eval(tmp_path / "eval.json")
    with pytest.raises(EvaluationError, match="run `cfohlr evaluate"):
        read_eval(tmp_path / "missing.json")
    write_eval(tmp_path / "copy.json", report)
    assert json.loads((tmp_path / "copy.json").read_text()) == report


# ------------------------------------------------------------------------------ across runs


def _run(report, values):
    """A copy of report whose test class scores are `values` (success r1, r2, max)."""
    r = copy.deepcopy(report)
    cls = r["splits"]["test"]["classes"]["reach-v3"]
    cls["success"] = list(values[:2])
    cls["success_max"] = values[2]
    r["splits"]["test"]["mean"].update(success=list(values[:2]), success_max=values[2])
    return r


def test_aggregate_gives_t_intervals_across_runs(report):
    runs = [_run(report, (0.2, 0.3, 0.4)), _run(report, (0.4, 0.5, 0.6)),
            _run(report, (0.9, 1.0, 1.0))]
    summary = aggregate(runs, with_iqm=True)
    assert summary["n_runs"] == 3
    entry = summary["splits"]["test"]["classes"]["reach-v3"]
    expected = t_interval([0.2, 0.4, 0.9])
    assert entry["success"][0]["mean"]["low"] == pytest.approx(expected.low)
    assert entry["success"][0]["mean"]["high"] == pytest.approx(expected.high)
    assert entry["success_max"]["mean"]["estimate"] == pytest.approx(np.mean([0.4, 0.6, 1.0]))
    assert "iqm" in entry["success"][1]
    table = format_table(summary)
    assert "reach-v3" in table and "test mean" in table and "+-" in table
    assert "50.0 +- 89.6" in table  # rollout-1 success in %, the hand-computed half-width


def test_aggregate_refuses_to_pool_unlike_evaluations(report):
    other = copy.deepcopy(report)
    other["checkpoint"]["variant"] = "cfohlr"
    with pytest.raises(EvaluationError, match="cannot pool variant"):
        aggregate([report, other])
    other = copy.deepcopy(report)
    other["settings"]["goals"] = 40
    with pytest.raises(EvaluationError, match="differ in goals"):
        aggregate([report, other])
    with pytest.raises(EvaluationError, match="no evaluations"):
        aggregate([])


# ------------------------------------------------------------------------------ requests


def test_stochastic_evaluation_is_recorded_as_sampled(ckpt):
    r = evaluate_checkpoint(ckpt, split="test", goals=1, horizon=5, deterministic=False,
                            seeds=(0, 1), progress=False, write=False)
    assert r["settings"]["policy"] == "sampled" and r["settings"]["seeds"] == [0, 1]
    assert r["episodes"]["test"]["seed"] == [0, 1]
    assert r["splits"]["test"]["classes"]["reach-v3"]["n_goals"] == 1


def test_more_goals_than_exist_are_clamped_with_a_note(ckpt):
    r = evaluate_checkpoint(ckpt, split="test", goals=9, horizon=3, progress=False, write=False)
    assert r["splits"]["test"]["classes"]["reach-v3"]["n_goals"] == 4  # smoke keeps 4
    assert any("fewer than 9 goals" in n for n in r["notes"])


def test_a_plan_chooses_tasks_and_counts_steps_without_running(ckpt):
    plan = plan_evaluation(ckpt_io.load(ckpt), split="both", goals=9, seeds=(0, 1), horizon=3)
    assert list(plan.tasks) == ["train", "test"] and plan.seeds == [0, 1]
    assert [len(t) for t in plan.tasks.values()] == [4, 4]  # smoke keeps 4 goals
    assert plan.env_steps == 8 * 2 * 3 * 2  # tasks x seeds x H x n_roll
    assert any("fewer than 9 goals" in n for n in plan.notes)
    assert any("every seed repeats" in n for n in plan.notes)


@pytest.mark.parametrize("kwargs, match", [
    ({"classes": ["push-v3"]}, "unknown task class"),
    ({"benchmark": "ml10"}, "trained on smoke, not ml10"),
    ({"goals": 0}, "goals must be"),
    ({"split": "validation"}, "unknown split"),
])
def test_bad_requests_raise_clear_errors(ckpt, kwargs, match):
    with pytest.raises(EvaluationError, match=match):
        evaluate_checkpoint(ckpt, horizon=3, progress=False, write=False, **kwargs)


def test_command_line_writes_eval_json_and_prints_the_table(tmp_path, capsys):
    a = make_checkpoint(tmp_path / "run_a" / "checkpoint", seed=0)  # given as its run folder
    b = make_checkpoint(tmp_path / "b", seed=1)
    code = main([str(tmp_path / "run_a"), str(b), "--goals", "1", "--horizon", "5", "--quiet",
                 "--iqm",
                 "--summary", str(tmp_path / "summary.json")])
    out = capsys.readouterr().out
    assert code == 0
    assert (a / "eval.json").exists() and (b / "eval.json").exists()
    assert "smoke / no_c2f: 2 run(s)" in out and "reach-v3" in out
    assert json.loads((tmp_path / "summary.json").read_text())["n_runs"] == 2
    assert read_eval(a)["settings"]["command"].startswith("cfohlr evaluate ")


def test_command_line_never_overwrites_an_eval_json(tmp_path, capsys):
    """A second run is its own file in evals/ (as the workbench stores it); the checkpoint's
    eval.json stays byte-identical unless --out names it."""
    ck = make_checkpoint(tmp_path / "run" / "checkpoint")
    (tmp_path / "run" / "progress.csv").write_text("iteration\n1\n")  # a run folder
    assert main([str(ck), "--goals", "2", "--horizon", "5", "--quiet", "--split", "both"]) == 0
    own = ck / "eval.json"
    shipped = own.read_bytes()
    first = sorted((tmp_path / "run" / "evals").glob("*.json"))
    assert [f.name.split("-")[:4] for f in first] == [["train+test", "2g", "1s", "mean"]]
    assert first[0].read_bytes() == shipped  # a checkpoint without eval.json gets the run too
    capsys.readouterr()
    assert main([str(ck), "--goals", "1", "--horizon", "5", "--quiet", "--stochastic"]) == 0
    err = capsys.readouterr().err
    assert own.read_bytes() == shipped
    runs = sorted((tmp_path / "run" / "evals").glob("*.json"))
    new = [f for f in runs if f not in first]
    assert len(new) == 1 and new[0].name.startswith("test-1g-1s-sampled-")
    assert f"wrote {new[0]}" in err and "1 goal per class x 1 seed, sampled" in err
    assert read_eval(new[0])["settings"]["goals"] == 1
    assert evaluate_mod.evaluation_files(ck) == [own, new[0], first[0]]  # eval.json first
    assert main([str(ck), "--goals", "1", "--horizon", "5", "--quiet", "--out", str(own)]) == 0
    assert own.read_bytes() != shipped and read_eval(own)["settings"]["goals"] == 1
    with pytest.raises(SystemExit):
        main([str(ck), str(ck), "--out", str(own)])


def test_command_line_reports_bad_input_without_a_traceback(tmp_path, capsys):
    assert main([str(tmp_path / "nothing"), "--quiet"]) == 1
    assert "no checkpoint at" in capsys.readouterr().err
    ck = make_checkpoint(tmp_path / "c")
    assert main([str(ck), "--benchmark", "ml45", "--quiet", "--horizon", "3"]) == 1
    assert "trained on smoke" in capsys.readouterr().err


def test_progress_reports_the_fraction_of_the_plan_done(ckpt):
    seen = []
    r = evaluate_checkpoint(ckpt, split="test", goals=3, horizon=4, progress=seen.append,
                            write=False)
    assert r["timing"]["env_steps"] == 3 * 2 * 4
    assert seen == sorted(seen) and seen[-1] == 1.0 and seen.count(1.0) == 1


def test_step_counter_throttles_and_always_ends_at_one():
    seen: list[float] = []
    with step_counter(seen.append, 10_000) as count:
        for _ in range(1000):
            count(10)
    assert len(seen) == UPDATES and seen[-1] == 1.0
    short: list[float] = []
    with step_counter(short.append, 100) as count:
        count(30)  # a plan that ran fewer steps than announced
    assert short[-1] == 1.0
    with step_counter(False, 100) as count:
        assert count is None


# ---------------------------------------------------------------- instruction ablations


def _three_class_benchmark():
    from cfohlr.tasks import Benchmark, TaskSpec

    tasks = tuple(TaskSpec(c, i, 0, "train", f"do {c}", None) for i, c in enumerate("abc"))
    return Benchmark("fake", ("a", "b", "c"), (), tasks, ())


def test_shuffled_instructions_give_every_class_another_classs_text():
    from cfohlr.evaluate import CONSTANT_INSTRUCTION, instruction_texts

    bench = _three_class_benchmark()
    own = instruction_texts(bench)
    shuffled = instruction_texts(bench, "shuffled")
    assert own == {"a": "do a", "b": "do b", "c": "do c"}
    assert sorted(shuffled.values()) == sorted(own.values())  # a permutation of the texts
    assert all(shuffled[c] != own[c] for c in own)              # nobody keeps its own
    assert set(instruction_texts(bench, "constant").values()) == {CONSTANT_INSTRUCTION}


def test_instruction_ablations_are_reported_beside_the_own(tmp_path):
    """--instructions constant on a gated checkpoint: eval.json keeps the own instructions'
    splits and adds the constant one's; one class cannot be shuffled; an ungated variant is
    refused."""
    from cfohlr.language import shared_encoder

    cfg = dataclasses.replace(preset("smoke"), variant="cfohlr")
    torch.manual_seed(0)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": shared_encoder().dim, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": "cfohlr", "benchmark": "smoke", "seed": 0, "iteration": 1,
            "env_steps": 960, "wall_time_s": 1.0}
    path = ckpt_io.save(tmp_path / "gated", cfg, meta, agent, obs_rms, scaler)
    seen: list[float] = []
    report = evaluate_checkpoint(path, split="test", goals=2, horizon=5, progress=seen.append,
                                 write=True, instructions=["constant"])
    # One fraction over both runs: half-way when the own instructions' run ends.
    assert seen == sorted(seen) and seen[-1] == 1.0 and seen.count(1.0) == 1
    assert min(seen, key=lambda f: abs(f - 0.5)) == pytest.approx(0.5, abs=0.05)
    again = read_eval(path)
    assert set(again["instructions"]) == {"constant"}
    block = again["instructions"]["constant"]["splits"]["test"]
    assert block["classes"].keys() == report["splits"]["test"]["classes"].keys()
    episodes = again["instructions"]["constant"]["episodes"]["test"]  # paired with the own ones
    own = again["episodes"]["test"]
    assert (episodes["task_id"], episodes["seed"]) == (own["task_id"], own["seed"])
    assert len(episodes["success"]) == len(own["success"]) == 2 * len(block["classes"])
    assert "constant" in " ".join(evaluate_mod.instruction_lines([report]))
    with pytest.raises(EvaluationError, match="nothing to shuffle"):
        evaluate_checkpoint(path, goals=1, horizon=5, progress=False, write=False,
                            instructions=["shuffled"])
    ungated = make_checkpoint(tmp_path / "ungated")
    with pytest.raises(EvaluationError, match="does not read the instruction"):
        evaluate_checkpoint(ungated, goals=1, horizon=5, progress=False, write=False,
                            instructions=["constant"])


def test_merge_adds_a_split_to_eval_json_and_refuses_unlike_settings(tmp_path, capsys):
    """`--merge`: a train-split run joins the shipped test-split eval.json (the report then shows
    both); other goals are refused in one line and the file stays as it was."""
    ck = make_checkpoint(tmp_path / "run" / "checkpoint")
    assert main([str(ck), "--goals", "2", "--horizon", "5", "--quiet", "--split", "test"]) == 0
    own = ck / "eval.json"
    test_only = read_eval(own)
    assert main([str(ck), "--goals", "2", "--horizon", "5", "--quiet", "--split", "train",
                 "--merge"]) == 0
    merged = read_eval(own)
    assert merged["settings"]["splits"] == ["train", "test"]
    assert merged["splits"]["test"] == test_only["splits"]["test"]
    assert merged["episodes"]["test"] == test_only["episodes"]["test"]
    train_run = list(evaluate_mod.evals_dir(ck).glob("train-*.json"))  # the run itself
    assert len(train_run) == 1
    assert read_eval(train_run[0])["splits"]["train"] == merged["splits"]["train"]
    assert merged["timing"]["env_steps"] == 2 * test_only["timing"]["env_steps"]  # 2 goals each
    assert "train added on" in merged["notes"][-1]
    capsys.readouterr()
    before = own.read_bytes()
    assert main([str(ck), "--goals", "1", "--horizon", "5", "--quiet", "--split", "train",
                 "--merge"]) == 1
    err = capsys.readouterr().err
    assert "cannot merge evaluations with different goals" in err and "Traceback" not in err
    assert own.read_bytes() == before


def test_merge_refuses_other_weights(report):
    other = copy.deepcopy(report)
    other["checkpoint"]["env_steps"] += 1
    with pytest.raises(EvaluationError, match="different weights"):
        evaluate_mod.merge_evaluations(report, other)
