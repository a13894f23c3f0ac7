"""Library calls from a plain script or a notebook cell: no `if __name__ == "__main__":` guard.

multiprocessing's 'forkserver' and 'spawn' workers re-run the parent's main script unless told
otherwise; an unguarded script then calls the library again inside every sampler worker, which
dies in multiprocessing's bootstrap check. The script here runs in its own interpreter, as a
user's would, and evaluates and collects latents with sampler workers (n_workers=1), so it goes
through that path.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import preset
from cfohlr.models.factory import build_modules


def _tiny_checkpoint(path: Path) -> Path:
    """Random weights on the smoke benchmark; no_c2f loads no sentence encoder, so it is quick."""
    cfg = dataclasses.replace(preset("smoke"), variant="no_c2f")
    torch.manual_seed(0)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 0, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": "no_c2f", "benchmark": "smoke", "seed": 0, "iteration": 1,
            "env_steps": 320, "wall_time_s": 1.0}
    return ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)


def test_an_unguarded_script_evaluates_and_analyses_with_sampler_workers(tmp_path):
    ck = _tiny_checkpoint(tmp_path / "checkpoint")
    runs = tmp_path / "top_level_runs.txt"
    script = tmp_path / "notebook_like.py"
    # Top-level code only, as in a notebook cell or a quick script. The first line counts how
    # often the script's body runs: once, in this process, if no worker re-runs it.
    script.write_text(textwrap.dedent(f"""\
        import json, os
        with open({str(runs)!r}, "a") as fh:
            fh.write(f"{{os.getpid()}}\\n")
        from cfohlr.evaluate import evaluate_checkpoint
        report = evaluate_checkpoint({str(ck)!r}, split="train", goals=1, horizon=5,
                                     n_workers=1, progress=False, write=False)
        assert report["settings"]["n_workers"] == 1, report["settings"]
        print("RESULT", json.dumps(report["splits"]["train"]["mean"]))
        from cfohlr.analysis.latents import collect_latents
        latents = collect_latents({str(ck)!r}, split="train", goals=1, horizon=5, n_workers=1,
                                  cache=False)
        print("LATENTS", list(latents.z.shape))
        """))
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert len(result) == 1, proc.stdout
    mean = json.loads(result[0].removeprefix("RESULT "))
    assert mean["n_classes"] == 1 and len(mean["success"]) == 2, mean  # one class, two rollouts
    assert f"LATENTS [1, {2 * 5 + 1}," in proc.stdout, proc.stdout  # one task, z_0 .. z_T
    pids = runs.read_text().split()
    assert len(pids) == 1, f"the script's body ran in {len(pids)} processes ({pids}), not once"
