"""Benchmarks (labels, counts, determinism, errors) and instructions (coverage, overrides)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from metaworld.env_dict import ML10_V3, ML45_V3

from cfohlr.config import EnvConfig
from cfohlr.tasks import (
    ALL_CLASSES,
    TaskSpec,
    load_benchmark,
    load_benchmark_by_name,
    load_instructions,
)
from cfohlr.tasks import benchmarks as benchmarks_mod


@pytest.fixture(scope="module")
def ml10():
    return load_benchmark_by_name("ml10", seed=0)  # ~9 s once per process (lru_cache)


def _check_labels(bench, n_train: int, n_test: int) -> None:
    assert len(bench.train_classes) == n_train and len(bench.test_classes) == n_test
    assert len(bench.train_tasks) == 50 * n_train and len(bench.test_tasks) == 50 * n_test
    assert bench.categories == bench.train_classes + bench.test_classes
    for split in ("train", "test"):
        tasks = bench.tasks(split)
        for cls in bench.classes(split):
            of_cls = [t for t in tasks if t.category == cls]
            assert [t.instance for t in of_cls] == list(range(50))
            assert len({t.task.data for t in of_cls}) == 50  # 50 distinct goals
        for t in tasks:
            assert t.split == split
            assert t.task.env_name == t.category
            assert bench.categories[t.category_index] == t.category
            assert t.instruction.strip()
            assert t.task_id == f"{t.category}/{t.instance}"
        assert len({t.task_id for t in tasks}) == len(tasks)


def test_ml10_labels_and_counts(ml10):
    _check_labels(ml10, 10, 5)
    assert ml10.name == "ml10"
    assert ml10.train_classes == tuple(ML10_V3["train"])
    assert ml10.test_classes == tuple(ML10_V3["test"])


def test_instance_is_position_in_metaworld_list(ml10):
    mw = benchmarks_mod._metaworld_benchmark("ml10", "", 0)
    push = [t for t in mw.train_tasks if t.env_name == "push-v3"]
    spec = next(t for t in ml10.train_tasks if t.task_id == "push-v3/17")
    assert spec.task == push[17]


@pytest.mark.slow
def test_ml45_labels_and_counts():
    bench = load_benchmark_by_name("ml45", seed=0)  # ~31 s
    _check_labels(bench, 45, 5)
    assert len(bench.categories) == 50


def test_smoke_and_dispatch():
    cfg = EnvConfig(benchmark="smoke", ml1_class="reach-v3", smoke_instances=3)
    bench = load_benchmark(cfg)
    assert bench.name == "smoke"
    assert bench.train_classes == bench.test_classes == ("reach-v3",)
    assert bench.categories == ("reach-v3",)
    assert [t.instance for t in bench.train_tasks] == [0, 1, 2]
    assert [t.instance for t in bench.test_tasks] == [0, 1, 2]
    ml1 = load_benchmark(EnvConfig(benchmark="ml1", ml1_class="reach-v3"))
    assert len(ml1.train_tasks) == len(ml1.test_tasks) == 50
    # smoke is the head of ml1; ML1's test goals are drawn with another seed than its train goals
    assert [t.task for t in ml1.train_tasks[:3]] == [t.task for t in bench.train_tasks]
    assert ml1.train_tasks[0].task != ml1.test_tasks[0].task


def test_same_seed_same_tasks_other_seed_other_tasks():
    a = load_benchmark_by_name("ml1", ml1_class="push-v3", seed=3)
    fresh = benchmarks_mod._build("ml1", "push-v3", 3)  # neither cache
    c = load_benchmark_by_name("ml1", ml1_class="push-v3", seed=4)
    assert [t.task for t in a.train_tasks] == list(fresh.train_tasks)
    assert [t.task for t in a.test_tasks] == list(fresh.test_tasks)
    assert [t.task for t in a.train_tasks] != [t.task for t in c.train_tasks]


def test_a_built_benchmark_is_kept_on_disk_and_a_torn_file_is_built_anew(tmp_path, monkeypatch):
    monkeypatch.setenv("CFOHLR_CACHE_DIR", str(tmp_path))
    built = benchmarks_mod._build("ml1", "reach-v3", 5)
    benchmarks_mod._metaworld_benchmark.cache_clear()
    try:
        assert benchmarks_mod._metaworld_benchmark("ml1", "reach-v3", 5) == built
        (file,) = tmp_path.glob("metaworld-*-ml1-reach-v3-seed5.npz")
        assert benchmarks_mod._read(file) == built  # what the next process reads
        file.write_bytes(file.read_bytes()[:-200])  # torn
        with pytest.raises((ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile)):
            benchmarks_mod._read(file)
        benchmarks_mod._metaworld_benchmark.cache_clear()
        assert benchmarks_mod._metaworld_benchmark("ml1", "reach-v3", 5) == built
        assert benchmarks_mod._read(file) == built  # rewritten
    finally:
        benchmarks_mod._metaworld_benchmark.cache_clear()


def test_unknown_names_list_valid_ones():
    with pytest.raises(ValueError, match="smoke, ml1, ml10, ml45"):
        load_benchmark_by_name("ml20")
    with pytest.raises(ValueError, match="reach-v3") as e:
        load_benchmark_by_name("ml1", ml1_class="reach-v2")
    assert "push-v3" in str(e.value) and "'reach-v2'" in str(e.value)
    bench = load_benchmark_by_name("smoke")
    with pytest.raises(ValueError, match="train, test"):
        bench.tasks("val")


def test_instructions_cover_all_classes():
    table = load_instructions()
    assert set(table) == set(ALL_CLASSES) and len(ALL_CLASSES) == 50
    for cls in list(ML45_V3["train"]) + list(ML45_V3["test"]) + list(ML10_V3["test"]):
        assert table[cls].strip(), cls
    assert len(set(table.values())) == 50  # no two classes share an instruction


def test_instruction_overrides(tmp_path):
    toml_file = tmp_path / "mine.toml"
    toml_file.write_text('"push-v3" = "Shove the puck."\nreach-v3 = "Touch the goal."\n')
    json_file = tmp_path / "mine.json"
    json_file.write_text(json.dumps({"push-v3": "Nudge the puck."}))
    base = load_instructions()
    over = load_instructions(str(toml_file))
    assert over["push-v3"] == "Shove the puck." and over["reach-v3"] == "Touch the goal."
    assert {k: v for k, v in over.items() if k not in ("push-v3", "reach-v3")} == {
        k: v for k, v in base.items() if k not in ("push-v3", "reach-v3")
    }
    assert load_instructions(json_file)["push-v3"] == "Nudge the puck."
    bench = load_benchmark(EnvConfig(benchmark="smoke", instructions_file=str(toml_file)))
    assert all(t.instruction == "Touch the goal." for t in bench.train_tasks)


def test_instruction_override_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"pusj-v3": "typo"}))
    with pytest.raises(ValueError, match="pusj-v3") as e:
        load_instructions(bad)
    assert "push-v3" in str(e.value)  # lists the valid names
    empty = tmp_path / "empty.toml"
    empty.write_text('"push-v3" = "  "\n')
    with pytest.raises(ValueError, match="non-empty"):
        load_instructions(empty)
    with pytest.raises(FileNotFoundError):
        load_instructions(tmp_path / "missing.toml")


def test_task_goals_are_the_hidden_goal_positions():
    """For reach, Meta-World's task vector is (object xyz, goal xyz): the goal read from the env
    after reset is its last three values, and it is the spot the goal-observable obs shows."""
    import pickle

    from cfohlr.tasks.goals import task_goals

    bm = load_benchmark_by_name("smoke")
    goals = task_goals(bm.train_tasks)
    assert goals.shape == (len(bm.train_tasks), 3) and goals.dtype == np.float32
    for spec, goal in zip(bm.train_tasks, goals, strict=True):
        np.testing.assert_allclose(goal, pickle.loads(spec.task.data)["rand_vec"][3:], atol=1e-6)
    assert len({tuple(g) for g in goals}) == len(goals)


def test_task_goals_refuse_a_task_without_metaworld_data():
    from cfohlr.tasks.goals import task_goals

    fake = TaskSpec("goal-bandit", 0, 0, "train", "move to the hidden goal", None)
    with pytest.raises(ValueError, match="task-decoder.coef 0"):
        task_goals([fake])
