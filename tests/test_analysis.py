"""Analyses: latent separation and caching, gates and counterfactuals, episode recording, figures
and their export."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import plotly.graph_objects as go
import pytest
import torch
from needs import missing

from cfohlr import checkpoint as ckpt_io
from cfohlr.analysis import export, figures, gates, latents, replay
from cfohlr.analysis.progress import read_progress
from cfohlr.config import preset
from cfohlr.evaluate import aggregate, evaluate_checkpoint
from cfohlr.models.factory import build_modules
from cfohlr.rollout import ScriptedPolicy, expert_policy
from cfohlr.tasks import Sampler, TaskSelectionError, load_benchmark_by_name, select_tasks

pytestmark = pytest.mark.filterwarnings("ignore:Constant.s. may be too high")


def make_checkpoint(path, variant="no_c2f", instr_dim=0, seed=0):
    """Random weights on the smoke benchmark (H=40 reach-v3)."""
    cfg = dataclasses.replace(preset("smoke"), variant=variant, seed=seed)
    torch.manual_seed(seed)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": instr_dim, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": variant, "benchmark": "smoke", "seed": seed, "iteration": 1,
            "env_steps": 960, "wall_time_s": 1.0}
    return ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)


@pytest.fixture(scope="module")
def plain_ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("plain") / "checkpoint")


@pytest.fixture(scope="module")
def encoder():
    return gates.load_encoder("all-MiniLM-L6-v2")


@pytest.fixture(scope="module")
def gated_ckpt(tmp_path_factory, encoder):
    path = make_checkpoint(tmp_path_factory.mktemp("gated") / "checkpoint", "cfohlr",
                           instr_dim=encoder.dim)
    return ckpt_io.load(path)


@pytest.fixture(scope="module")
def reach():
    return load_benchmark_by_name("smoke", ml1_class="reach-v3")


# ------------------------------------------------------------------------------ latents


def clustered(seed=0, n_cat=3, n_inst=4, per=30):
    """Points first grouped by category (far apart), then by instance (nearer), plus noise."""
    rng = np.random.default_rng(seed)
    x, cat, inst = [], [], []
    for c in range(n_cat):
        centre = rng.normal(size=5) * 20
        for i in range(n_inst):
            sub = centre + rng.normal(size=5) * 4
            x.append(sub + rng.normal(size=(per, 5)))
            cat += [f"c{c}"] * per
            inst += [i] * per
    return np.concatenate(x), np.array(cat), np.array(inst)


def test_separation_is_higher_on_clustered_latents_than_on_shuffled_ones():
    x, cat, inst = clustered()
    good = latents.separation_scores(x, cat, inst)
    rng = np.random.default_rng(1)
    bad = latents.separation_scores(rng.permutation(x), cat, inst)
    assert good.category > 0.5 > bad.category
    assert good.instance_mean > 0.3 > bad.instance_mean
    assert set(good.instance) == {"c0", "c1", "c2"}
    assert good.to_dict()["n_points"] == len(x)
    one = latents.separation_scores(x[:10], ["a"] * 10, [0] * 5 + [1] * 5)
    assert one.to_dict()["category"] is None  # one category: undefined, not an error


def test_latent_points_and_npz_round_trip(tmp_path):
    z = np.random.default_rng(0).normal(size=(3, 11, 2)).astype(np.float32)
    ls = latents.LatentSet(z, ["a/0", "a/1", "b/0"], ["a", "a", "b"], np.array([0, 1, 0]),
                           np.zeros((3, 2), np.float32), horizon=5, n_roll=2, split="train",
                           deterministic=True)
    x, ep, t = ls.points("all", stride=5)
    assert x.shape == (6, 2) and t.tolist() == [1, 6] * 3 and ep.tolist() == [0, 0, 1, 1, 2, 2]
    np.testing.assert_array_equal(x[1], z[0, 6])
    assert ls.points("rollout_end")[2].tolist() == [5, 10] * 3
    np.testing.assert_array_equal(ls.points("last")[0], z[:, -1])
    with pytest.raises(ValueError, match="unknown steps"):
        ls.points("sometimes")
    back = latents.LatentSet.load(ls.save(tmp_path / "l.npz"))
    np.testing.assert_array_equal(back.z, z)
    assert back.task_ids == ls.task_ids and back.horizon == 5


def test_collect_latents_caches_by_checkpoint_and_request(plain_ckpt, monkeypatch):
    a = latents.collect_latents(plain_ckpt, split="train", goals=2, horizon=5)
    assert a.z.shape == (2, 11, 5) and a.categories == ["reach-v3"] * 2
    files = list((plain_ckpt / "cache").glob("latents-*.npz"))
    assert len(files) == 1

    def boom(*args, **kwargs):
        raise AssertionError("the cache should have answered")

    import cfohlr.rollout  # collect_latents imports the loop from there when it runs

    monkeypatch.setattr(cfohlr.rollout, "run_meta_episodes", boom)
    b = latents.collect_latents(plain_ckpt, split="train", goals=2, horizon=5)
    np.testing.assert_array_equal(a.z, b.z)
    monkeypatch.undo()
    latents.collect_latents(plain_ckpt, ["test:reach-v3/1"], horizon=5)
    assert len(list((plain_ckpt / "cache").glob("latents-*.npz"))) == 2
    with pytest.raises(TaskSelectionError, match="unknown task"):
        latents.collect_latents(plain_ckpt, ["train:push-v3/0"], horizon=5)


def test_embeddings_are_two_dimensional():
    x, _, _ = clustered(per=8)
    for method in ("pca", "tsne"):
        y = latents.embed_2d(x, method)
        assert y.shape == (len(x), 2) and np.all(np.isfinite(y))
    with pytest.raises(ValueError, match="unknown embedding"):
        latents.embed_2d(x, "umap")
    with pytest.raises(ValueError, match="need"):
        latents.embed_2d(x[:1], "pca")


def test_an_embedding_kept_beside_a_view_is_read_back_not_recomputed(tmp_path, monkeypatch):
    x, _, _ = clustered(per=8)
    first = latents.embed_2d(x, "tsne", store=(tmp_path / "views",))
    assert len(list((tmp_path / "views").glob("embed-*.npy"))) == 1

    def recompute(*args, **kwargs):
        raise AssertionError("recomputed")

    monkeypatch.setattr(latents, "_embed", recompute)
    again = latents.embed_2d(x, "tsne", store=(tmp_path / "other", tmp_path / "views"))
    np.testing.assert_array_equal(first, again)
    with pytest.raises(AssertionError, match="recomputed"):  # other points, other settings
        latents.embed_2d(x + 1, "tsne", store=(tmp_path / "views",))
    with pytest.raises(AssertionError, match="recomputed"):
        latents.embed_2d(x, "tsne", seed=1, store=(tmp_path / "views",))


# ------------------------------------------------------------------------------ gates


def test_benchmark_gates_cover_every_class_and_are_distributions(gated_ckpt, encoder):
    table = gates.benchmark_gates(gated_ckpt, encoder)
    K = gated_ckpt.cfg.model.n_experts
    assert table.labels == ["reach-v3"] and table.alpha.shape == (1, K)
    np.testing.assert_allclose(table.alpha.sum(1), 1.0, rtol=1e-5)
    assert 0.0 <= table.entropy[0] <= table.max_entropy + 1e-6
    assert json.loads(json.dumps(table.to_dict()))["labels"] == ["reach-v3"]


def test_edited_instructions_and_differences(gated_ckpt, encoder):
    t = gates.instruction_gates(gated_ckpt, ["reach the goal", "open the drawer"], encoder=encoder)
    assert t.alpha.shape == (2, gated_ckpt.cfg.model.n_experts) and t.notes == []
    d = gates.gate_difference(gated_ckpt, "reach the goal", "open the drawer", encoder)
    np.testing.assert_allclose(d.diff, t.alpha[1] - t.alpha[0], atol=1e-6)
    assert 0.0 <= d.total_variation <= 1.0
    same = gates.gate_difference(gated_ckpt, "reach the goal", "  reach   the goal ", encoder)
    assert same.total_variation == pytest.approx(0.0, abs=1e-6)  # whitespace is normalised


def test_bad_instructions_give_errors_or_reported_truncation(gated_ckpt, encoder):
    with pytest.raises(gates.InstructionError, match="empty"):
        gates.instruction_gates(gated_ckpt, ["   \n\t"], encoder=encoder)
    with pytest.raises(gates.InstructionError, match="must be text"):
        gates.instruction_gates(gated_ckpt, [None], encoder=encoder)
    long = gates.instruction_gates(gated_ckpt, ["push the puck " * 800], encoder=encoder)
    assert any("truncated from" in n and "characters" in n for n in long.notes)
    assert any("tokens truncated" in n for n in long.notes)
    assert len(long.texts[0]) <= gates.MAX_INSTRUCTION_CHARS
    odd = gates.instruction_gates(gated_ckpt, ["öffne die Schublade 抽屉を開ける 🚪"],
                                  encoder=encoder)
    assert np.all(np.isfinite(odd.alpha)) and any("non-ASCII" in n for n in odd.notes)


def test_variants_without_a_gate_say_so(plain_ckpt):
    with pytest.raises(gates.GateUnavailableError, match="no instruction gate"):
        gates.benchmark_gates(plain_ckpt)
    with pytest.raises(gates.GateUnavailableError):
        gates.counterfactual(plain_ckpt, "train:reach-v3/0", "open the door")


def test_counterfactual_runs_both_instructions_on_the_same_goals(gated_ckpt, encoder):
    cf = gates.counterfactual(gated_ckpt, "train:reach-v3", "open the drawer", goals=2,
                              horizon=5, encoder=encoder)
    assert cf.task_ids == ["reach-v3/0", "reach-v3/1"]
    assert cf.success.shape == (2, 2, 2) and cf.returns.shape == (2, 2, 2)
    assert cf.alpha.shape == (2, 2, gated_ckpt.cfg.model.n_experts)
    s = cf.summary()
    assert set(s) >= {"original_run", "counterfactual_run"}
    with pytest.raises(TaskSelectionError):
        gates.counterfactual(gated_ckpt, "train:push-v3/0", "x", horizon=5, encoder=encoder)


# ------------------------------------------------------------------------------ replay


@pytest.fixture(scope="module")
def recording(reach):
    task = select_tasks(reach, "train", goals=1)[0]
    H = 30
    rec = replay.record(ScriptedPolicy(expert_policy("reach-v3")), task, horizon=H, n_roll=2,
                        sampler_factory=lambda: Sampler(1, 0, H, 2, goal_observable=True))
    return task, H, rec


def test_recording_layout_and_pose_changes(recording):
    _, H, rec = recording
    assert rec.n_frames == 2 * (H + 1)
    assert rec.rollout.tolist() == [0] * (H + 1) + [1] * (H + 1)
    assert rec.step.tolist() == list(range(H + 1)) * 2
    G = len(rec.meta["geom_names"])
    assert rec.geom_xpos.shape == (rec.n_frames, G, 3)
    assert rec.geom_xmat.shape == (rec.n_frames, G, 9)
    hand = [i for i, b in enumerate(rec.meta["body_names"]) if b == "hand"]
    moved = np.linalg.norm(rec.geom_xpos[H, hand] - rec.geom_xpos[0, hand], axis=-1)
    assert np.all(moved > 0.01)  # the expert moved the hand during rollout 1
    # The last frame of rollout 1 is the pose before the reset; the next frame is the reset.
    np.testing.assert_allclose(rec.geom_xpos[H + 1], rec.geom_xpos[0], atol=1e-6)
    assert not np.allclose(rec.geom_xpos[H], rec.geom_xpos[H + 1])
    np.testing.assert_allclose(rec.rollout_return(), rec.meta["rollout_return"], rtol=1e-5)
    assert rec.rollout_success().tolist() == rec.meta["rollout_success"]


def test_first_frame_of_the_arm_matches_env_reset(recording):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    task, _, rec = recording
    env = ALL_V3_ENVIRONMENTS[task.category]()
    env.set_task(task.task)
    env.reset()
    arm = [i for i, b in enumerate(rec.meta["body_names"])
           if b.startswith("right_") or b in ("hand", "rightpad", "leftpad")]
    assert len(arm) > 5
    np.testing.assert_allclose(rec.geom_xpos[0, arm], env.data.geom_xpos[arm], atol=1e-5)
    np.testing.assert_allclose(rec.geom_xmat[0, arm], env.data.geom_xmat[arm], atol=1e-5)
    env.close()


def test_recording_loads_without_mujoco(recording, tmp_path):
    _, _, rec = recording
    path = rec.save(tmp_path / "episode.npz")
    code = ("import sys\n"
            "for m in ('mujoco', 'metaworld', 'torch'): sys.modules[m] = None\n"
            "from cfohlr.analysis.replay import load_recording, mesh_of\n"
            f"r = load_recording({str(path)!r})\n"
            "v, f = mesh_of(r, int(r.geometry['geom_mesh'].max()))\n"
            "assert f.max() < len(v)\n"
            "print(r.n_frames, r.geom_xpos.shape[1])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(rec.n_frames), str(rec.geom_xpos.shape[1])]
    back = replay.load_recording(path)
    np.testing.assert_array_equal(back.geom_xpos, rec.geom_xpos)
    assert back.meta["task_id"] == rec.meta["task_id"]
    with pytest.raises(ValueError, match="not a CFOHLR recording"):
        np.savez(tmp_path / "other.npz", a=np.zeros(2))
        replay.load_recording(tmp_path / "other.npz")


def test_record_episode_of_a_checkpoint(plain_ckpt, tmp_path):
    rec = replay.record_episode(plain_ckpt, "test:reach-v3/2", horizon=6,
                                out=tmp_path / "ep.npz")
    assert rec.n_frames == 2 * 7 and rec.z.shape == (14, 5) and rec.gate is None
    assert rec.meta["variant"] == "no_c2f" and (tmp_path / "ep.npz").exists()
    with pytest.raises(TaskSelectionError, match="unknown task"):
        replay.record_episode(plain_ckpt, "test:push-v3/0", horizon=6)


# ------------------------------------------------------------------------------ figures


@pytest.fixture(scope="module")
def all_figures(plain_ckpt, gated_ckpt, encoder, recording, tmp_path_factory):
    progress = tmp_path_factory.mktemp("run") / "progress.csv"
    progress.write_text("iteration,env_steps,success_r1,success_r2,success_max\n"
                        "1,320,0.0,0.1,0.1\n2,640,0.2,0.3,0.3\n3,960,0.4,0.6,0.6\n")
    report = evaluate_checkpoint(plain_ckpt, goals=2, horizon=3, progress=False, write=False)
    ls = latents.collect_latents(plain_ckpt, split="train", goals=3, horizon=5)
    return {
        "curves": figures.learning_curves_figure({"run": read_progress(progress)}, smooth=2),
        "eval": figures.eval_figure(report),
        "eval_summary": figures.eval_figure(aggregate([report, report])),
        "holistic": figures.latent_holistic_figure(ls, "pca", stride=2),
        "local": figures.latent_local_figure(ls, "reach-v3", "pca", stride=2),
        "gates": figures.gate_heatmap_figure(gates.benchmark_gates(gated_ckpt, encoder)),
        "diff": figures.gate_difference_figure(
            gates.gate_difference(gated_ckpt, "reach", "push", encoder)),
        "counterfactual": figures.counterfactual_figure(
            gates.counterfactual(gated_ckpt, "train:reach-v3/0", "push", horizon=3,
                                 encoder=encoder)),
        "episode": figures.episode_figure(recording[2]),
        "trajectory": figures.trajectory_figure(recording[2]),
    }


def test_every_builder_returns_a_figure_with_data(all_figures):
    for name, fig in all_figures.items():
        assert isinstance(fig, go.Figure), name
        assert len(fig.data) > 0, name
        assert fig.layout.title.text, name


def test_figure_inputs_are_checked(plain_ckpt):
    report = evaluate_checkpoint(plain_ckpt, split="test", goals=1, horizon=2, progress=False,
                                 write=False)
    with pytest.raises(ValueError, match="no train split"):
        figures.eval_figure(report, "train")
    with pytest.raises(FileNotFoundError):
        read_progress(plain_ckpt / "nope.csv")


def test_export_writes_non_empty_png_svg_pdf(all_figures, tmp_path):
    if export.find_browser() is None:
        missing("Chromium (kaleido's export drives it)",
                "make chromium (apt-get install chromium), or set BROWSER_PATH")
    figs = {k: all_figures[k] for k in ("curves", "gates")}
    result = export.export_figures(figs, tmp_path)
    assert result.reason is None, result.reason
    for name in figs:
        for fmt, magic in (("png", b"\x89PNG"), ("svg", b"<svg"), ("pdf", b"%PDF")):
            data = (tmp_path / f"{name}.{fmt}").read_bytes()
            assert len(data) > 500 and magic in data[:200], (name, fmt)


def test_export_without_a_browser_writes_html_and_says_why(all_figures, tmp_path, monkeypatch):
    monkeypatch.setattr(export, "find_browser", lambda: None)
    result = export.export_figures({"curves": all_figures["curves"]}, tmp_path)
    assert result.written == [] and "no Chromium" in result.reason
    html = (tmp_path / "curves.html").read_text()
    assert "plotly" in html.lower() and len(html) > 100_000  # plotly.js inlined
    assert any("HTML" in line for line in result.describe())


def test_command_lines_of_latents_and_export_figures(plain_ckpt, tmp_path, capsys):
    from cfohlr.cli import main

    assert main(["latents", str(plain_ckpt), "--goals", "2", "--horizon", "4", "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert scores["category"] is None and scores["n_points"] > 0  # smoke: one category
    assert main(["latents", str(plain_ckpt), "--tasks", "push-v3/0", "--horizon", "4"]) == 1
    assert "unknown task" in capsys.readouterr().err
    out = tmp_path / "figs"
    code = main(["export-figures", str(plain_ckpt), "--out", str(out), "--horizon", "4",
                 "--method", "pca", "--latent-goals", "2", "--formats", "png"])
    assert code == 0
    index = json.loads((out / "index.json").read_text())
    assert {"latents_holistic", "latents_local", "episode", "trajectory"} <= set(index["figures"])
    assert any("gate figure skipped" in n for n in index["notes"])  # no_c2f has no gate


# mujoco.Renderer's __del__ fails on a half-built renderer when no GL context exists.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_rendering_gives_frames_or_says_how_to_enable_it(reach):
    task = select_tasks(reach, "train", goals=1)[0]
    try:
        rec = replay.record(ScriptedPolicy(lambda o: np.zeros(4)), task, horizon=3, n_roll=1,
                            render=(48, 64))
    except replay.RenderUnavailableError as e:
        assert "MUJOCO_GL" in str(e)
        return
    assert rec.frames.shape == (4, 48, 64, 3) and rec.frames.dtype == np.uint8
    fast = replay.record(ScriptedPolicy(lambda o: np.zeros(4)), task, horizon=3, n_roll=1,
                         render=(48, 64), render_quality="fast")
    assert rec.meta["render_quality"] == "full" and fast.meta["render_quality"] == "fast"
    # The same scene without shadows, reflections and anti-aliasing: close, not equal.
    diff = np.abs(fast.frames.astype(int) - rec.frames).mean()
    assert fast.frames.shape == rec.frames.shape and 0 < diff < 30, diff
    with pytest.raises(ValueError, match="render quality"):
        replay.record(ScriptedPolicy(lambda o: np.zeros(4)), task, horizon=3, n_roll=1,
                      render=(48, 64), render_quality="best")


def test_a_gif_keeps_the_frames_and_their_colours(tmp_path):
    """One palette for the whole video (write_video): every frame comes back, each close to the
    picture written, the colours of the first and of the last frames included."""
    import imageio.v3 as iio

    rng = np.random.default_rng(0)
    frames = np.zeros((12, 30, 40, 3), np.uint8)
    frames[:, :, :20] = (200, 30, 30)  # a red arm on a grey table ...
    frames[:, :, 20:] = (120, 120, 120)
    for i in range(12):  # ... with a blue object moving in after the first frames
        frames[i, 10:20, 2 * i:2 * i + 8] = (20, 40, 220) if i >= 4 else (120, 120, 120)
    frames = np.clip(frames.astype(int) + rng.integers(-3, 4, frames.shape), 0, 255).astype(np.uint8)
    out = replay.write_video(frames, tmp_path / "v.gif", fps=10)
    back = iio.imread(out, index=None)[..., :3]
    assert back.shape == frames.shape
    assert np.abs(back.astype(int) - frames).max() < 40
    assert np.abs(back.astype(int) - frames).mean() < 4


def test_core_modules_do_not_import_streamlit_or_viser():
    code = ("import sys\n"
            "import cfohlr.evaluate, cfohlr.rollout, cfohlr.cli, cfohlr.report, cfohlr.stats\n"
            "from cfohlr.analysis import export, figure_set, figures, gates, latents, replay\n"
            "bad = [m for m in ('streamlit', 'viser') if m in sys.modules]\n"
            "assert not bad, bad\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr


def test_export_of_html_only(all_figures, tmp_path):
    result = export.export_figures({"curves": all_figures["curves"]}, tmp_path, formats=(),
                                   html=True)
    assert result.written == [] and result.reason is None
    assert (tmp_path / "curves.html").stat().st_size > 100_000
