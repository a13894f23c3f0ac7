"""`cfohlr info CHECKPOINT` (what a checkpoint is) or `cfohlr info --variant V` (its sizes)."""

from __future__ import annotations

import argparse
import json
import sys

from cfohlr.config import PRESETS, VARIANTS

# Train classes of each benchmark (Meta-World's definitions), so `info --variant` need not build one.
TRAIN_CLASSES = {"smoke": 1, "ml1": 1, "ml10": 10, "ml45": 45}


def main(argv: list[str]) -> int:
    """Describe a checkpoint or count a variant's parameters; 0 done, 1 unreadable checkpoint."""
    parser = argparse.ArgumentParser(prog="cfohlr info",
                                     description="Describe a checkpoint, or count a variant's parameters.")
    parser.add_argument("path", nargs="?", help="checkpoint or run folder")
    parser.add_argument("--variant", choices=VARIANTS, help="count parameters of a fresh model")
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS),
                        help="preset whose sizes --variant uses (default ml10)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    if (args.path is None) == (args.variant is None):
        parser.error("give a checkpoint PATH or --variant NAME")
    if args.variant:
        return _info_variant(args.variant, args.preset, args.json)
    return _info_checkpoint(args.path, args.json)


def _info_variant(variant: str, preset_name: str, as_json: bool) -> int:
    import dataclasses

    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules

    cfg = dataclasses.replace(preset(preset_name), variant=variant)
    instr_dim = 384 if cfg.use_language else 0  # the default all-MiniLM-L6-v2 width
    if cfg.use_language and cfg.model.sentence_encoder != "all-MiniLM-L6-v2":
        from cfohlr.language import SentenceEncoder

        instr_dim = SentenceEncoder(cfg.model.sentence_encoder).dim
    agent, _, _ = build_modules(cfg, 39, 4, instr_dim, cfg.n_components_for(TRAIN_CLASSES[cfg.env.benchmark]))
    counts = agent.parameter_counts()
    if as_json:
        print(json.dumps({"variant": variant, "preset": preset_name, "parameters": counts}, indent=2))
        return 0
    print(f"variant {variant} (preset {preset_name}): {counts['total']:,} parameters "
          f"(task encoder side {counts['vae']:,}, policy side {counts['policy']:,})")
    for part, n in counts.items():
        if part not in ("vae", "policy", "total"):
            print(f"  {part:<16} {n:>10,}")
    return 0


def _info_checkpoint(path: str, as_json: bool) -> int:
    from cfohlr import checkpoint as ckpt_io

    try:
        ck = ckpt_io.load(path, device="cpu")
    except ckpt_io.CheckpointError as e:
        print(f"cfohlr info: {e}", file=sys.stderr)
        return 1
    counts = ck.agent.parameter_counts()
    meta = ck.meta
    if as_json:
        print(json.dumps({"path": str(ck.path), "meta": meta, "parameters": counts}, indent=2))
        return 0
    print(f"checkpoint   {ck.path}")
    print(f"variant      {meta['variant']}")
    bench = meta["benchmark"]
    if ck.cfg.env.benchmark in ("ml1", "smoke"):
        bench += f" {ck.cfg.env.ml1_class}"
    print(f"benchmark    {bench}  (H={ck.cfg.env.horizon}, n_roll={ck.cfg.env.n_roll})")
    print(f"trained      {meta['env_steps']:,} env steps, {meta['iteration']} iterations, "
          f"{meta['wall_time_s'] / 3600:.2f} h on {meta.get('device', '?')}")
    print(f"seed         {meta['seed']}")
    print(f"parameters   {counts['total']:,}")
    print(f"versions     {', '.join(f'{k} {v}' for k, v in meta.get('versions', {}).items())}")
    print(f"git commit   {meta.get('git_commit')}")
    eval_file = ck.path / "eval.json"
    print(f"evaluation   {'eval.json present' if eval_file.exists() else 'none (run cfohlr evaluate)'}")
    return 0
