"""Shipping a checkpoint (cfohlr ship), the results report (cfohlr report) and the workbench's
default checkpoint: a tiny trained smoke run (H = 10, 3 iterations) is shipped once per module;
the report's other variants and seeds are copies of it with edited metadata and numbers."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from cfohlr import checkpoint as ckpt_io
from cfohlr import cli, report, ship
from cfohlr.config import TrainConfig, preset
from cfohlr.evaluate import read_eval, write_eval
from cfohlr.stats import t_interval
from cfohlr.train import Trainer
from workbench import checkpoints

H = 10


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real (tiny) training run: varibad (no sentence encoder), smoke benchmark, 3 iterations."""
    base = preset("smoke")
    cfg = dataclasses.replace(base, variant="varibad",
                              env=dataclasses.replace(base.env, horizon=H),
                              train=TrainConfig(total_env_steps=3 * 4 * 2 * H),
                              launch=dataclasses.replace(base.launch, checkpoint_every=2))
    out = tmp_path_factory.mktemp("run") / "smoke-varibad-s0"
    Trainer(cfg, out, quiet=True).run()
    return out


@pytest.fixture(scope="module")
def shipped(run: Path) -> Path:
    out = run.parent / "checkpoints" / "smoke-varibad-s0"
    return ship.ship(run, out, goals=2, latent_goals=2, machine="a test machine", progress=False)


# ------------------------------------------------------------------------------ ship


def test_ship_copies_a_loadable_checkpoint_without_resume_state(run: Path, shipped: Path) -> None:
    src = ckpt_io.resolve(run)
    assert (src / "optim.pt").exists() and (src / "vae_buffer.safetensors").exists()
    names = sorted(p.name for p in shipped.iterdir())
    assert names == sorted(["model.safetensors", "config.json", "meta.json", "progress.csv",
                            "eval.json", "latent_scores.json", "card.md", "views"])
    ck = ckpt_io.load(shipped)
    assert ck.meta == ckpt_io.read_meta(src)
    assert (shipped / "model.safetensors").read_bytes() == (src / "model.safetensors").read_bytes()
    assert not any(p.name.startswith(".") for p in shipped.parent.iterdir())  # no temp left


def test_a_shipped_view_answers_the_latent_page_in_any_folder(shipped: Path, tmp_path: Path,
                                                              monkeypatch) -> None:
    """ship stores the Latent space page's first view in views/; a copy of the folder elsewhere
    (another clone) answers that request from it without running an episode."""
    from cfohlr.analysis import latents

    (view,) = (shipped / "views").glob("latents-*.npz")
    # ... and the 2-D embeddings of the page's first figures, so they draw without t-SNE.
    assert len(list((shipped / "views").glob("embed-*.npy"))) >= 1
    clone = tmp_path / "elsewhere" / shipped.name
    shutil.copytree(shipped, clone)
    ck = ckpt_io.load(clone)
    assert latents.latents_stored(ck, **latents.DEFAULT_VIEW)
    import cfohlr.rollout

    def boom(*args, **kwargs):
        raise AssertionError("the shipped view should have answered")

    monkeypatch.setattr(cfohlr.rollout, "run_meta_episodes", boom)
    got = latents.collect_latents(ck, **latents.DEFAULT_VIEW)
    assert got.split == "train" and len(got.task_ids) == latents.DEFAULT_VIEW["goals"]
    assert not (clone / latents.CACHE_DIR).exists()  # read, nothing written


def test_eval_json_is_the_evaluation_of_the_shipped_folder(shipped: Path) -> None:
    rep = read_eval(shipped)
    assert rep["checkpoint"]["path"] == shipped.as_posix()
    assert rep["settings"]["splits"] == ["test"] and rep["settings"]["goals"] == 2
    assert rep["settings"]["horizon"] == H and rep["settings"]["deterministic"] is True
    assert rep["settings"]["command"].startswith(f"cfohlr evaluate {shipped.as_posix()} --split test")
    assert rep["checkpoint"]["env_steps"] == 3 * 4 * 2 * H
    lat = json.loads((shipped / "latent_scores.json").read_text())
    assert lat["schema"] == ship.LATENT_SCHEMA and lat["episodes"] == 2
    assert lat["scores"]["category"] is None  # one task class: no category silhouette
    assert set(lat["scores"]["instance"]) == {"reach-v3"}


def test_card_numbers_equal_eval_json(shipped: Path) -> None:
    card = (shipped / "card.md").read_text()
    rep = read_eval(shipped)
    numbers = ship.card_numbers(card)
    assert numbers == ship.eval_numbers(rep)
    assert set(numbers) >= {"test/reach-v3/success_r2", "test/mean/success_max", "test/mean/return_r1"}
    r2 = rep["splits"]["test"]["mean"]["success"][1]
    assert numbers["test/mean/success_r2"] == float(f"{100 * r2:.1f}")
    meta = ckpt_io.read_meta(shipped)
    assert f"{meta['env_steps']:,} ({meta['iteration']} iterations)" in card
    assert "a test machine" in card and "seed | 0" in card and "`varibad`" in card
    assert rep["settings"]["command"] in card  # the command that reproduces the table
    assert "hundreds of millions" in card and "not a paper-level result" in card


def test_card_names_the_lr_schedule_and_every_experimental_lever(shipped: Path) -> None:
    """anneal_lr (a core knob) in the env-steps row; each lever that is on gets its own card row
    and its label in the title, read from the registry (cfohlr.experimental)."""
    from cfohlr.experimental import encoder_freeze, oracle, task_decoder

    ck = ckpt_io.load(shipped)
    rep = read_eval(shipped)
    kw = {"name": "x", "machine": "m", "eval_command": "c"}
    plain = ship.write_card(ck, rep, shipped, **kw)
    assert "learning rate decayed" not in plain and "experimental" not in plain
    cfg = dataclasses.replace(ck.cfg, ppo=dataclasses.replace(ck.cfg.ppo, anneal_lr=True))
    card = ship.write_card(dataclasses.replace(ck, cfg=cfg), rep, shipped, **kw)
    assert f"PPO learning rate decayed linearly from {cfg.ppo.lr:g} to 0" in card
    levers = dataclasses.replace(cfg.experimental, task_decoder=task_decoder.Settings(0.5),
                                 encoder_freeze=encoder_freeze.Settings(40),
                                 oracle=oracle.Settings(True))
    card = ship.write_card(dataclasses.replace(ck, cfg=dataclasses.replace(cfg, experimental=levers)),
                           rep, shipped, **kw)
    assert "| goal supervision | " in card and "`--experimental.task-decoder.coef` = 0.5" in card
    assert "| encoder schedule | the task encoder and decoders stopped training at 40 env steps" in card
    assert "| oracle | the goal was in the observation" in card
    title = card.splitlines()[0]
    for lever in (oracle, task_decoder, encoder_freeze):
        assert lever.label(getattr(levers, lever.NAME)) in title


def test_card_numbers_notice_an_edited_or_missing_table(shipped: Path) -> None:
    card = (shipped / "card.md").read_text()
    rep = read_eval(shipped)
    edited = rep | {"splits": copy.deepcopy(rep["splits"])}
    edited["splits"]["test"]["mean"]["success"][1] = 0.987
    assert ship.card_numbers(card) != ship.eval_numbers(edited)
    with pytest.raises(ValueError, match="no generated evaluation table"):
        ship.card_numbers("# a card written by hand\n")


def test_a_refreshed_card_reproduces_from_where_it_lies(shipped: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A shipped folder copied into the repo (checkpoints/NAME) and refreshed: its card's
    reproduce command names that folder, not the staging copy it was evaluated in."""
    import shutil

    from cfohlr.ship import refresh_card

    moved = tmp_path / "checkpoints" / shipped.name
    shutil.copytree(shipped, moved)
    monkeypatch.chdir(tmp_path)
    card = refresh_card(moved).read_text()
    assert f"cfohlr evaluate checkpoints/{shipped.name} " in card
    assert str(shipped) not in card


def test_machine_description_names_cores_and_torch() -> None:
    import os

    import torch

    text = ship.machine_description()
    assert f"{os.cpu_count()} CPU cores" in text and torch.__version__ in text


def test_ship_bad_inputs_give_one_line_errors(run: Path, shipped: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    def fails(*argv: str) -> str:
        assert cli.main(["ship", *argv]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("cfohlr ship: ")
        return err

    assert "does not exist" in fails(str(tmp_path / "missing"), "--out", str(tmp_path / "x"))
    assert "already exists; pass --force" in fails(str(run), "--out", str(shipped))
    assert "--goals must be >= 1" in fails(str(run), "--out", str(tmp_path / "y"), "--goals", "0")
    assert "overlaps" in fails(str(run), "--out", str(ckpt_io.resolve(run) / "shipped"))
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "meta.json").write_text("{}")
    assert "missing model.safetensors" in fails(str(tmp_path / "half"), "--out", str(tmp_path / "z"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_force_replaces_a_shipped_folder(run: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "checkpoints" / "again"
    out.mkdir(parents=True)
    (out / "stale.txt").write_text("old")
    args = ["ship", str(run), "--out", str(out), "--goals", "1", "--no-latents", "--quiet", "--force"]
    assert cli.main(args) == 0
    assert "shipped" in capsys.readouterr().out
    assert not (out / "stale.txt").exists() and not (out / "latent_scores.json").exists()
    assert ship.card_numbers((out / "card.md").read_text()) == ship.eval_numbers(read_eval(out))
    assert "## Task latents" not in (out / "card.md").read_text()


def test_cli_help_lists_ship_and_report(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "  ship " in out and "  report " in out


# ------------------------------------------------------------------------------ report


def fake_copy(src: Path, dst: Path, variant: str, seed: int, r2: float,
              category: float | None = None) -> Path:
    """A copy of a shipped folder relabelled as another variant / seed, with test success
    r1 = r2 / 2, r2, max = r2 for every class (and so for the mean)."""
    shutil.copytree(src, dst)
    meta = json.loads((dst / "meta.json").read_text()) | {"variant": variant, "seed": seed}
    (dst / "meta.json").write_text(json.dumps(meta))
    rep = read_eval(dst)
    rep["checkpoint"] |= {"variant": variant, "seed": seed, "path": dst.as_posix()}
    for score in [*rep["splits"]["test"]["classes"].values(), rep["splits"]["test"]["mean"]]:
        score["success"] = [r2 / 2, r2]
        score["success_max"] = r2
    write_eval(dst / "eval.json", rep)
    lat = json.loads((dst / "latent_scores.json").read_text())
    lat["scores"]["category"] = category
    (dst / "latent_scores.json").write_text(json.dumps(lat))
    return dst


@pytest.fixture(scope="module")
def root(shipped: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Shipped folders: varibad seeds 0, 1, cfohlr seeds 0, 1 (well above varibad), no_c2f seed 0."""
    base = tmp_path_factory.mktemp("report") / "checkpoints"
    base.mkdir()
    fake_copy(shipped, base / "smoke-varibad-s0", "varibad", 0, 0.10, 0.1)
    fake_copy(shipped, base / "smoke-varibad-s1", "varibad", 1, 0.12, 0.2)
    fake_copy(shipped, base / "smoke-cfohlr-s0", "cfohlr", 0, 0.70, 0.5)
    fake_copy(shipped, base / "smoke-cfohlr-s1", "cfohlr", 1, 0.71, 0.6)
    fake_copy(shipped, base / "smoke-no_c2f-s0", "no_c2f", 0, 0.40)
    return base


def test_report_is_byte_identical_when_rerun(root: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(root.parent)
    out = Path("docs") / "results.md"
    assert cli.main(["report", "checkpoints/", "--out", str(out)]) == 0
    first = sorted(Path("docs").rglob("*.*"))
    assert set(first) == {out, Path("docs/results/learning_curves-smoke-reach-v3.svg")}
    snapshot = {p: p.read_bytes() for p in first}
    assert cli.main(["report", "checkpoints/", "--out", str(out)]) == 0
    assert {p: p.read_bytes() for p in sorted(Path("docs").rglob("*.*"))} == snapshot
    text = out.read_text()
    assert text.count("`cfohlr report checkpoints/ --out docs/results.md`") == 1
    assert str(root.parent.resolve()) not in text  # relative links only, no absolute paths
    assert "wrote docs/results.md" in capsys.readouterr().out


def test_intervals_are_clipped_to_the_range_of_the_score() -> None:
    # Two seeds at 20% and 34%: the t-interval is 27 +- 88.9 points, past both ends.
    assert report.fmt_interval(t_interval([0.20, 0.34])) == "27.0 [0.0, 100.0]"
    assert report.fmt_interval(t_interval([0.5, 0.52])) == "51.0 [38.3, 63.7]"  # inside: as is
    assert (report.fmt_interval(t_interval([0.9, 0.4]), scale=1.0, digits=3, signed=True,
                                bounds=(-1.0, 1.0)) == "+0.650 [-1.000, +1.000]")


def test_report_has_every_variant_with_intervals_from_the_numbers(root: Path, tmp_path: Path) -> None:
    text, figures = report.build_report(root, tmp_path / "results.md")
    for variant in ("cfohlr", "no_c2f", "varibad"):
        assert f"| {variant} |" in text
    assert text.index("| cfohlr |") < text.index("| no_c2f |") < text.index("| varibad |")
    ci = t_interval([0.70, 0.71])
    assert (f"| cfohlr | 2 | test | {report.fmt_interval(t_interval([0.35, 0.355]))} | "
            f"{report.fmt_interval(ci)} |") in text
    assert "| no_c2f | 1 | test | 20.0 | 40.0 | 40.0 |" in text  # one seed: no interval
    assert "RL2 35.8%, MAML 31.6%, PEARL 13.0%" in text and "settings differ" in text.lower()
    card = Path(os.path.relpath(root / "smoke-cfohlr-s0" / "card.md", tmp_path)).as_posix()
    assert f"[smoke-cfohlr-s0]({card})" in text
    assert "learning_curves-smoke-reach-v3.svg" in text and len(figures) == 1
    svg = next(iter(figures.values()))
    assert svg.startswith("<svg") and svg.count("<polyline") == 3


def test_honest_reading_follows_the_numbers(root: Path, tmp_path: Path) -> None:
    text, _ = report.build_report(root, tmp_path / "results.md")
    reading = text.split("### Honest reading", 1)[1].split("##", 1)[0]
    assert "Highest test rollout-2 success: cfohlr at 70.5% (2 seeds)" in reading
    assert "varibad: 11.0%; its 95% interval lies entirely below cfohlr's" in reading
    assert "no_c2f: 40.0%; one seed on at least one side" in reading
    # cfohlr > no_c2f, no_c2f > varibad, cfohlr > varibad: all 3 in the paper's order.
    assert "3 of the 3 pairs present have their means in the paper's order, 1 of them" in reading
    assert "Highest latent silhouette by task class: cfohlr (+0.550)" in reading
    assert "Every checkpoint here trained for 240 env steps" in reading


def test_report_says_when_nothing_succeeds(shipped: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "a", "varibad", 0, 0.0)
    fake_copy(shipped, base / "b", "cfohlr", 0, 0.0)
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "No variant succeeds on any test task in any rollout" in text
    assert "Highest test rollout-2" not in text
    for name, r2 in (("a", 0.1), ("b", 0.4)):  # a train split where something is learned
        rep = read_eval(base / name)
        rep["settings"]["splits"] = ["train", "test"]
        rep["splits"] = {"train": copy.deepcopy(rep["splits"]["test"]), **rep["splits"]}
        rep["episodes"] = {"train": rep["episodes"]["test"], **rep["episodes"]}
        for score in [*rep["splits"]["train"]["classes"].values(), rep["splits"]["train"]["mean"]]:
            score["success"][-1] = r2
        write_eval(base / name / "eval.json", rep)
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "No variant succeeds on any test task in any rollout" in text
    assert "Highest train rollout-2 success: cfohlr at 40.0% (1 seed)." in text


def test_report_keeps_an_oracle_apart_and_says_what_it_measures(shipped: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "v0", "varibad", 0, 0.2)
    oracle = fake_copy(shipped, base / "v0-oracle", "varibad", 0, 0.9)
    config = json.loads((oracle / "config.json").read_text())
    config["env"]["goal_observable"] = True
    (oracle / "config.json").write_text(json.dumps(config))
    text, _ = report.build_report(base, tmp_path / "results.md")
    plain, shown = text.split("goal in the observation (oracle", 1)
    assert "an oracle): nothing has to be inferred" not in plain
    assert "an oracle): nothing has to be inferred" in shown
    assert "| varibad | 1 | test | 10.0 | 20.0 | 20.0 |" in plain  # not pooled with the oracle
    assert "| varibad | 1 | test | 45.0 | 90.0 | 90.0 |" in shown


def _launch_changes() -> dict[str, object]:
    """Another value for every launch field (cfohlr.config.LaunchConfig)."""
    from cfohlr.config import LaunchConfig

    other: dict[str, object] = {"device": "cuda", "backend": "ray"}
    return {f.name: other[f.name] if f.name in other else getattr(LaunchConfig(), f.name) + 3
            for f in dataclasses.fields(LaunchConfig)}


def test_every_launch_field_is_free_on_resume() -> None:
    """The launch section (cfohlr.config.LaunchConfig) may change on --resume, each field and all
    of them together; a field of the method may not."""
    from cfohlr.config import Config
    from cfohlr.run_folder import RunFolderError, resume_changes

    saved = Config()
    changes = _launch_changes()
    for name, value in changes.items():
        moved = dataclasses.replace(saved, launch=dataclasses.replace(saved.launch, **{name: value}))
        assert resume_changes(saved, moved) == [f"launch.{name}"]
    every = dataclasses.replace(saved, launch=dataclasses.replace(saved.launch, **changes))
    assert sorted(resume_changes(saved, every)) == sorted(f"launch.{n}" for n in changes)
    with pytest.raises(RunFolderError, match="env.n_envs"):
        resume_changes(saved, dataclasses.replace(every, env=dataclasses.replace(saved.env, n_envs=3)))


def test_the_launch_section_is_never_a_setting_of_the_report_or_the_card(shipped: Path,
                                                                           tmp_path: Path) -> None:
    """Checkpoints launched differently in every launch field (today's layout, or an older
    config.json's with the fields where they were) are one setting in the report, and a card
    reads no launch field (its device row is meta.json's, where the run trained)."""
    from cfohlr.config_migration import LAUNCH_MOVED

    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "v0", "varibad", 0, 0.2)
    fake_copy(shipped, base / "v1", "varibad", 1, 0.3)
    fake_copy(shipped, base / "v2", "varibad", 2, 0.4)
    changes = _launch_changes()
    config = json.loads((base / "v1" / "config.json").read_text())
    config["launch"] |= changes
    (base / "v1" / "config.json").write_text(json.dumps(config))
    older = json.loads((base / "v2" / "config.json").read_text())
    launch = older.pop("launch")  # the layout before the launch section
    for old, new in LAUNCH_MOVED.items():
        section, _, name = old.rpartition(".")
        (older[section] if section else older)[name] = changes[new]
    (base / "v2" / "config.json").write_text(json.dumps(older))
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "not all trained with the same settings" not in text and "launch." not in text
    assert set(launch) == set(changes)

    ck = ckpt_io.load(shipped)
    rep = read_eval(shipped)
    kw = {"name": "x", "machine": "m", "eval_command": "c"}
    other = dataclasses.replace(ck.cfg, launch=dataclasses.replace(ck.cfg.launch, **changes))
    assert (ship.write_card(dataclasses.replace(ck, cfg=other), rep, shipped, **kw)
            == ship.write_card(ck, rep, shipped, **kw))


def test_report_names_settings_that_differ_between_checkpoints(shipped: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "v0", "varibad", 0, 0.2)
    fake_copy(shipped, base / "c0", "cfohlr", 0, 0.3)
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "not all trained with the same settings" not in text
    changed = base / "c0" / "config.json"
    config = json.loads(changed.read_text())
    config["ppo"]["anneal_lr"] = True
    config["launch"]["update_threads"] = 7  # how it was launched: not a setting
    changed.write_text(json.dumps(config))
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert ("not all trained with the same settings, so their differences are not the variants' "
            "alone: ppo.anneal_lr (c0: true, v0: false).") in text
    assert "update_threads" not in text
    older = json.loads((base / "v0" / "config.json").read_text())
    del older["vae"]["grad_clip"], older["launch"]  # saved before these existed
    (base / "v0" / "config.json").write_text(json.dumps(older))
    config["ppo"]["anneal_lr"] = False
    changed.write_text(json.dumps(config))
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "not all trained with the same settings" not in text  # absent = the old behaviour
    config["vae"]["grad_clip"] = 0.5
    changed.write_text(json.dumps(config))
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "alone: vae.grad_clip (c0: 0.5, v0: 0.0)." in text


def test_report_lists_experiments_in_their_own_section(shipped: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "v0", "varibad", 0, 0.2)
    text, figures = report.build_report(base, tmp_path / "results.md")
    assert "## Experiments" not in text and len(figures) == 1
    fake_copy(shipped, base / report.EXPERIMENTS_DIR / "v0", "varibad", 0, 0.8)
    text, figures = report.build_report(base, tmp_path / "results.md")
    paper, experiments = text.split("\n## Experiments\n", 1)
    assert "| varibad | 1 | test | 10.0 | 20.0 | 20.0 |" in paper  # never pooled
    assert "| varibad | 1 | test | 40.0 | 80.0 | 80.0 |" in experiments
    assert "\n### smoke (reach-v3)\n" in experiments
    assert "[experiments/v0](checkpoints/experiments/v0/card.md)" in experiments
    assert sorted(Path(f).name for f in figures) == [
        "learning_curves-experiments-smoke-reach-v3.svg", "learning_curves-smoke-reach-v3.svg"]


def test_report_overlapping_intervals_are_not_called_a_difference(shipped: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    fake_copy(shipped, base / "v0", "varibad", 0, 0.2)
    fake_copy(shipped, base / "v1", "varibad", 1, 0.6)
    fake_copy(shipped, base / "c0", "cfohlr", 0, 0.3)
    fake_copy(shipped, base / "c1", "cfohlr", 1, 0.7)
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "varibad: 40.0%; the 95% intervals overlap, so these seeds do not separate it" in text
    assert "1 of the 1 pairs present have their means in the paper's order, 0 of them" in text


def test_report_bad_inputs_give_one_line_errors(shipped: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    def fails(*argv: str) -> str:
        assert cli.main(["report", *argv]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("cfohlr report: ")
        return err

    out = str(tmp_path / "results.md")
    assert "no folder" in fails(str(tmp_path / "missing"), "--out", out)
    (tmp_path / "empty").mkdir()
    assert "no shipped checkpoints" in fails(str(tmp_path / "empty"), "--out", out)
    unevaluated = tmp_path / "raw" / "x"
    shutil.copytree(shipped, unevaluated)
    (unevaluated / "eval.json").unlink()
    assert "no eval.json" in fails(str(tmp_path / "raw"), "--out", out)
    mixed = tmp_path / "mixed"
    fake_copy(shipped, mixed / "s0", "varibad", 0, 0.1)
    fake_copy(shipped, mixed / "s1", "varibad", 1, 0.1)
    rep = read_eval(mixed / "s1")
    rep["settings"]["goals"] = 3
    write_eval(mixed / "s1" / "eval.json", rep)
    assert "cannot pool varibad" in fails(str(mixed), "--out", out)
    assert not Path(out).exists()


def test_report_lists_folders_it_left_out(root: Path, tmp_path: Path) -> None:
    base = tmp_path / "checkpoints"
    shutil.copytree(root / "smoke-cfohlr-s0", base / "smoke-cfohlr-s0")
    shutil.copytree(root / "smoke-cfohlr-s0", base / "unevaluated")
    (base / "unevaluated" / "eval.json").unlink()
    text, _ = report.build_report(base, tmp_path / "results.md")
    assert "- unevaluated: not included (no eval.json" in text


def test_smoothing_and_seed_means() -> None:
    x, y = report.smoothed(np.array([1.0, 2, 3, 4]), np.array([0.0, 1, 1, np.nan]), 2)
    np.testing.assert_allclose(x, [1, 2, 3])
    np.testing.assert_allclose(y, [0.0, 0.5, 1.0])
    a = (np.array([1.0, 2, 3]), np.array([0.0, 0.5, 1.0]))
    b = (np.array([1.0, 2]), np.array([1.0, 1.0]))
    gx, gy = report.mean_curve([a, b])  # same env steps: the common prefix
    np.testing.assert_allclose(gx, [1, 2])
    np.testing.assert_allclose(gy, [0.5, 0.75])
    c = (np.array([0.0, 4.0]), np.array([0.0, 1.0]))
    gx, gy = report.mean_curve([a, c], n_grid=3)  # different steps: interpolated on [1, 3]
    np.testing.assert_allclose(gx, [1, 2, 3])
    np.testing.assert_allclose(gy, [0.125, 0.5, 0.875])


# ------------------------------------------------------------------------------ workbench default


def test_best_by_score_picks_the_best_and_the_first_by_name_on_ties() -> None:
    a, b, c = Path("a"), Path("b"), Path("c")
    assert checkpoints.best_by_score({a: 0.2, b: 0.5, c: None}) == b
    assert checkpoints.best_by_score({b: 0.5, a: 0.5}) == a
    assert checkpoints.best_by_score({a: None, b: float("nan")}) is None
    assert checkpoints.best_by_score({}) is None


def test_default_checkpoint_is_the_best_shipped_one(shipped: Path, tmp_path: Path) -> None:
    shipped_root, runs = tmp_path / "checkpoints", tmp_path / "runs"
    low = fake_copy(shipped, shipped_root / "low", "varibad", 0, 0.2)
    high = fake_copy(shipped, shipped_root / "high", "cfohlr", 0, 0.6)
    fake_copy(shipped, runs / "better-but-not-shipped", "cfohlr", 1, 0.9)
    roots = (shipped_root, runs)
    found = checkpoints.find_checkpoints(roots)
    assert checkpoints.default_checkpoint(found, roots) == high.resolve()
    oracle = fake_copy(shipped, shipped_root / "oracle", "varibad", 0, 0.95)
    config = json.loads((oracle / "config.json").read_text())
    config["env"]["goal_observable"] = True  # the goal shown: not a measure of task inference
    (oracle / "config.json").write_text(json.dumps(config))
    found = checkpoints.find_checkpoints(roots)
    assert checkpoints.is_goal_given(oracle) and not checkpoints.is_goal_given(high)
    assert checkpoints.default_checkpoint(found, roots) == high.resolve()
    rep = read_eval(high)
    rep["checkpoint"]["env_steps"] = 1  # eval.json of older weights: not trusted
    write_eval(high / "eval.json", rep)
    assert checkpoints.default_checkpoint(found, roots) == low.resolve()
    (low / "eval.json").unlink()
    assert checkpoints.default_checkpoint(found, roots) is None  # the picker keeps newest-first


@pytest.mark.filterwarnings("ignore")
def test_workbench_opens_on_the_best_shipped_checkpoint(shipped: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from streamlit.testing.v1 import AppTest

    shipped_root, runs = tmp_path / "checkpoints", tmp_path / "runs"
    fake_copy(shipped, shipped_root / "a-low", "varibad", 0, 0.1)
    best = fake_copy(shipped, shipped_root / "b-best", "varibad", 1, 0.5)
    fake_copy(shipped, shipped_root / "c-newest", "varibad", 2, 0.3)  # newest: the old default
    monkeypatch.setenv(checkpoints.ROOTS_ENV, os.pathsep.join([str(shipped_root), str(runs)]))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(runs))
    at = AppTest.from_file(str(Path(__file__).resolve().parent.parent / "workbench" / "app.py"),
                           default_timeout=180)
    at.run()
    assert not at.exception, [e.message for e in at.exception]
    assert at.sidebar.selectbox[0].value == str(best.resolve())


def test_benchmark_label_names_every_lever_of_any_config_layout() -> None:
    """Card and report group and label checkpoints by this: a run with a lever on is never
    pooled with paper-setting seeds of the same variant, in today's config.json layout and in
    the layout before the redesign (levers in their old sections)."""
    from cfohlr.ship import benchmark_label

    env = {"benchmark": "ml1", "ml1_class": "reach-v3"}
    assert benchmark_label({"env": env}, {}) == "ml1 (reach-v3)"
    assert benchmark_label({"env": {"benchmark": "ml10"}}, {"benchmark": "ml10"}) == "ml10"
    oracle_new = benchmark_label({"env": env, "experimental": {"oracle": {"goal_observable": True}}}, {})
    oracle_old = benchmark_label({"env": env | {"goal_observable": True}}, {})
    assert oracle_new == oracle_old and "oracle" in oracle_new
    supervised = benchmark_label({"env": env, "vae": {"task_loss_coef": 1.0}}, {})
    assert "goal as a target" in supervised
    assert benchmark_label({"env": env, "vae": {"task_loss_coef": 0.0}}, {}) == "ml1 (reach-v3)"
    frozen = benchmark_label({"env": env, "experimental": {"encoder_freeze": {"at_env_steps": 5}}}, {})
    assert "frozen from 5 env steps" in frozen


def test_card_names_the_vae_objective(shipped: Path) -> None:
    ck = ckpt_io.load(shipped)
    card = ship.write_card(ck, read_eval(shipped), shipped, name="x", machine="m", eval_command="c")
    row = next(line for line in card.splitlines() if line.startswith("| VAE objective |"))
    assert "ELBO: reconstruction" in row and "KL" in row
    old = dataclasses.replace(ck.cfg, vae=dataclasses.replace(ck.cfg.vae, reconstruction="mean"))
    assert "averaged over the decoded transitions" in ship.objective_text(old)
    # The presets' VAE (the references' settings) is named as it is reduced and weighted.
    ref = ship.objective_text(preset("ml10"))
    assert "SDVT's reduction" in ref and "reward x 10, state x 1000" in ref and "KL" in ref
    assert "summed over the decoded" not in ref and "TBPTT 50" in ref and "dropout 0.7" in ref


def test_merging_the_train_split_rewrites_the_card(shipped: Path, tmp_path: Path) -> None:
    """`cfohlr evaluate --merge` on a shipped (test-split) checkpoint: eval.json gains the train
    split, and the card, rewritten, says what eval.json says and keeps its machine."""
    folder = tmp_path / "smoke-varibad-s0"
    shutil.copytree(shipped, folder)
    assert cli.main(["evaluate", str(folder), "--split", "train", "--goals", "2", "--merge",
                     "--quiet"]) == 0
    report = read_eval(folder)
    assert report["settings"]["splits"] == ["train", "test"]
    card = (folder / ship.CARD_FILE).read_text()
    assert ship.card_numbers(card) == ship.eval_numbers(report)
    assert {k.split("/")[0] for k in ship.card_numbers(card)} == {"train", "test"}
    assert "| machine | a test machine |" in card and "--split both --goals 2" in card


def _ablated_member(name: str, own: list[list[float]], shuffled: list[list[float]] | None,
                    with_episodes: bool = True) -> report.Shipped:
    """A Shipped with a train split of two classes (own[c] / shuffled[c]: rollout-2 success per
    goal) and, when given, a shuffled-instructions ablation."""
    def block(per_class: list[list[float]]) -> tuple[dict, dict]:
        classes, ids, success = {}, [], []
        for c, goals in zip(("a-v3", "b-v3"), per_class):
            classes[c] = {"success": [0.0, float(np.mean(goals))]}
            ids += [f"{c}/{i}" for i in range(len(goals))]
            success += [[0.0, g] for g in goals]
        mean = {"success": [0.0, float(np.mean([v["success"][1] for v in classes.values()]))]}
        return ({"classes": classes, "mean": mean},
                {"task_id": ids, "seed": [0] * len(ids), "success": success})
    splits, episodes = block(own)
    rep = {"splits": {"train": splits}, "episodes": {"train": episodes}}
    if shuffled is not None:
        s, e = block(shuffled)
        rep["instructions"] = {"shuffled": {"description": "d", "splits": {"train": s},
                                            **({"episodes": {"train": e}} if with_episodes else {})}}
    return report.Shipped(name=name, path=Path(name), meta={}, env={}, report=rep, latents=None,
                          progress=None, has_card=False)


def test_instruction_section_pairs_own_and_shuffled_goal_by_goal() -> None:
    """The report's "Does the instruction matter?": per-seed means with a t-interval, and the
    paired own - shuffled difference (mean over seeds of the mean over classes); ungated groups
    and files without the ablation's episodes say so instead of a number."""
    from cfohlr.report import instructions

    seeds = [_ablated_member("s0", [[1, 1], [0, 0]], [[0, 0], [0, 1]]),
             _ablated_member("s1", [[1, 0], [1, 1]], [[0, 0], [1, 0]])]
    g = report.Group("ml10", "cfohlr", seeds, summary={})
    md = "\n".join(instructions.section([g], "train", "###"))
    assert "| cfohlr | 2 | own | 62.5 [" in md  # (50 + 75) / 2
    assert "| cfohlr | 2 | shuffled | 25.0 [" in md
    # own - shuffled: s0 (1 - 0 + 0 - 0.5) / 2 = 0.25, s1 (0.5 - 0 + 1 - 0.5) / 2 = 0.5
    assert "| +37.5 [" in md
    assert "| a-v3 | 75.0 | 0.0 |" in md
    old = report.Group("ml10", "cfohlr", [_ablated_member("s0", [[1], [0]], [[0], [0]], False)], {})
    assert "no paired episodes" in "\n".join(instructions.section([old], "train", "###"))
    plain = report.Group("ml10", "varibad", [_ablated_member("v", [[1], [0]], None)], {})
    assert instructions.section([plain], "train", "###") == []
