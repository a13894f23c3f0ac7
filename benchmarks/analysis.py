"""Speed of the analyses on this machine, with a random-weights ML10 cfohlr checkpoint
(speed does not depend on what the weights learned).

    gates     gate weights of edited (new, uncached) instructions, sentence encoder loaded
    tsne      t-SNE of 5,000 latents (5-D, clustered like task latents); --compare-tsne adds
              openTSNE's defaults and scikit-learn's t-SNE
    record    recording one 500-step rollout (geometry, poses, latents) and a full meta-episode
    evaluate  ML10 test: 5 classes x --goals goals x 2 rollouts of H=500 (--skip-eval to skip)

Other users share the CPUs: each timing is the median of --repeats runs; compare within a run.

    .venv/bin/python benchmarks/analysis.py [--goals 40] [--repeats 3] [--compare-tsne]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def random_ml10_checkpoint(folder: Path) -> Path:
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules
    from cfohlr.tasks import load_benchmark

    cfg = dataclasses.replace(preset("ml10"), variant="cfohlr")
    bench = load_benchmark(cfg.env)
    torch.manual_seed(0)
    k = cfg.n_components_for(len(bench.train_classes))
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 384, "n_components": k}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": cfg.variant, "benchmark": bench.name, "seed": 0, "iteration": 0,
            "env_steps": 0, "wall_time_s": 0.0}
    return ckpt_io.save(folder / "checkpoint", cfg, meta, agent, obs_rms, scaler)


def timed(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def bench_gates(ck, repeats: int) -> dict:
    from cfohlr.analysis import gates

    t0 = time.perf_counter()
    encoder = gates.load_encoder(ck.cfg.model.sentence_encoder)
    gates.instruction_gates(ck, ["warm up"], encoder=encoder)
    load_s = time.perf_counter() - t0
    counter = iter(range(10_000))

    def one() -> None:  # a new text every call, so the encoder's cache never answers
        gates.instruction_gates(ck, [f"push the red puck {next(counter)} cm to the left"],
                                encoder=encoder)

    med, runs = timed(one, max(5, repeats * 3))
    return {"encoder_load_s": round(load_s, 2), "edited_instruction_ms": round(med * 1000, 1),
            "runs_ms": [round(t * 1000, 1) for t in runs]}


def clustered_latents(n: int = 5000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 10, n)
    centres = rng.normal(size=(10, 5)) * 3
    return (centres[labels] + rng.normal(size=(n, 5))).astype(np.float32), labels


def bench_tsne(repeats: int, compare: bool) -> dict:
    from sklearn.metrics import silhouette_score

    from cfohlr.analysis.latents import embed_2d

    x, labels = clustered_latents()
    out: dict = {"n_points": len(x), "dim": x.shape[1]}
    holder = {}
    med, runs = timed(lambda: holder.setdefault("y", embed_2d(x, "tsne")), repeats)
    out["ours_s"] = round(med, 2)
    out["ours_runs_s"] = [round(t, 2) for t in runs]
    out["ours_silhouette_2d"] = round(float(silhouette_score(holder["y"], labels)), 3)
    med, _ = timed(lambda: embed_2d(x, "pca"), repeats)
    out["pca_s"] = round(med, 3)
    if compare:
        from openTSNE import TSNE
        from sklearn.manifold import TSNE as SkTSNE

        for name, fn in {
            "opentsne_default_fft_2jobs": lambda: TSNE(n_jobs=2, random_state=0).fit(x),
            "opentsne_default_bh_2jobs": lambda: TSNE(n_jobs=2, random_state=0,
                                                      negative_gradient_method="bh").fit(x),
            "sklearn_default": lambda: SkTSNE(random_state=0, n_jobs=2).fit_transform(x),
        }.items():
            t0 = time.perf_counter()
            y = fn()
            out[f"{name}_s"] = round(time.perf_counter() - t0, 2)
            out[f"{name}_silhouette_2d"] = round(float(silhouette_score(np.asarray(y), labels)), 3)
    return out


def bench_record(ck, repeats: int) -> dict:
    from cfohlr.analysis import replay
    from cfohlr.language import embed_instructions
    from cfohlr.tasks import Sampler, load_benchmark

    bench = load_benchmark(ck.cfg.env)
    task = bench.test_tasks[0]
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    rms = ck.obs_rms

    def one_rollout() -> None:
        replay.record(ck.agent, task, instr=instr[task.category], obs_rms=rms, horizon=500,
                      n_roll=1, sampler_factory=lambda: Sampler(1, 0, 500, 1))

    med, runs = timed(one_rollout, repeats)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rec = replay.record_episode(ck, f"test:{task.task_id}", out=Path(tmp) / "ep.npz")
        full = time.perf_counter() - t0
        size = (Path(tmp) / "ep.npz").stat().st_size
    return {"task": task.task_id, "rollout_500_steps_s": round(med, 2),
            "runs_s": [round(t, 2) for t in runs],
            "meta_episode_1000_steps_with_save_s": round(full, 2), "frames": rec.n_frames,
            "geoms": int(rec.geom_xpos.shape[1]), "npz_MB": round(size / 1e6, 2)}


def bench_evaluate(ck, goals: int) -> dict:
    from cfohlr.evaluate import evaluate_checkpoint

    t0 = time.perf_counter()
    report = evaluate_checkpoint(ck, split="test", goals=goals, progress=False, write=False)
    total = time.perf_counter() - t0
    timing = report["timing"]
    return {"classes": len(report["splits"]["test"]["classes"]), "goals": goals,
            "horizon": report["settings"]["horizon"], "n_roll": report["settings"]["n_roll"],
            "n_envs": ck.cfg.env.n_envs, "n_workers": ck.cfg.launch.n_workers,
            "env_steps": timing["env_steps"], "rollouts_s": timing["wall_time_s"],
            "steps_per_s": timing["steps_per_s"], "total_s_with_setup": round(total, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--goals", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--compare-tsne", action="store_true")
    p.add_argument("--skip-eval", action="store_true")
    p.add_argument("--only", nargs="+", choices=("gates", "tsne", "record", "evaluate"))
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()
    from cfohlr import checkpoint as ckpt_io

    parts = args.only or ["gates", "tsne", "record"] + ([] if args.skip_eval else ["evaluate"])
    results: dict = {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        ck = ckpt_io.load(random_ml10_checkpoint(Path(tmp)), device="cpu")
        if "gates" in parts:
            results["gates"] = bench_gates(ck, args.repeats)
            print("gates", results["gates"], flush=True)
        if "tsne" in parts:
            results["tsne"] = bench_tsne(args.repeats, args.compare_tsne)
            print("tsne", results["tsne"], flush=True)
        if "record" in parts:
            results["record"] = bench_record(ck, args.repeats)
            print("record", results["record"], flush=True)
        if "evaluate" in parts:
            results["evaluate"] = bench_evaluate(ck, args.goals)
            print("evaluate", results["evaluate"], flush=True)
    results["load_avg_end"] = os.getloadavg()[0]
    print(json.dumps(results, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
