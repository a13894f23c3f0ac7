"""Command line: `cfohlr train | info | evaluate | latents | export-figures | ship | report`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = """usage: cfohlr COMMAND [...]

commands:
  train           train a variant on a benchmark preset (cfohlr train --help)
  info            describe a checkpoint, or a variant's parameter counts (cfohlr info --help)
  evaluate        zero-shot success and return per task and rollout; writes eval.json
  latents         collect task latents z_t, print separation scores, draw 2-D views
  export-figures  write the paper's figure set (PNG, SVG, PDF) for a checkpoint
  ship            copy a run's checkpoint for shipping, evaluate it, write its model card
  report          the results report (markdown + learning curves) of shipped checkpoints
"""

# Train classes of each benchmark (Meta-World's definitions), so `info --variant` need not build one.
TRAIN_CLASSES = {"smoke": 1, "ml1": 1, "ml10": 10, "ml45": 45}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP)
        return 0
    command, rest = argv[0], argv[1:]
    commands = {"train": cmd_train, "info": cmd_info, "evaluate": cmd_evaluate,
                "latents": cmd_latents, "export-figures": cmd_export_figures,
                "ship": cmd_ship, "report": cmd_report}
    if command not in commands:
        print(f"cfohlr: unknown command {command!r}\n\n{HELP}", file=sys.stderr)
        return 2
    return commands[command](rest)


def cmd_train(argv: list[str]) -> int:
    import tyro

    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import PRESETS, Config, from_dict, preset
    from cfohlr.train import CHECKPOINT_DIR, train

    parser = argparse.ArgumentParser(
        prog="cfohlr train", add_help=False,
        description="Train CFOHLR or an ablation. Any Config field can be set after these options "
                    "(--variant, --seed, --device, --env.n-envs, --train.total-env-steps, ...).")
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS),
                        help="named config to start from (default ml10)")
    parser.add_argument("--out", default=None, help="run folder (default runs/PRESET-VARIANT-sSEED)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (its saved config "
                             "is the default; only train.* and --device may change)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("-h", "--help", action="store_true")
    known, rest = parser.parse_known_args(argv)
    if known.help:
        parser.print_help()
        print("\nConfig fields:")
        tyro.cli(Config, default=preset(known.preset), args=["--help"], prog="cfohlr train")
        return 0
    default = preset(known.preset)
    if known.resume:
        if known.out is None:
            print("cfohlr train: --resume needs --out RUN_FOLDER", file=sys.stderr)
            return 2
        saved = Path(known.out) / CHECKPOINT_DIR / "config.json"
        if not saved.exists():
            print(f"cfohlr train: nothing to resume in {known.out} (no {saved}); "
                  "drop --resume to start a new run", file=sys.stderr)
            return 2
        default = from_dict(ckpt_io.upgrade_config(json.loads(saved.read_text())))
    cfg = tyro.cli(Config, default=default, args=rest, prog="cfohlr train")
    out = known.out or f"runs/{known.preset}-{cfg.variant}-s{cfg.seed}"
    try:
        path = train(cfg, out, resume=known.resume, quiet=known.quiet)
    except ckpt_io.CheckpointError as e:
        print(f"cfohlr train: {e}", file=sys.stderr)
        return 1
    print(f"checkpoint: {path}")
    return 0


def cmd_info(argv: list[str]) -> int:
    from cfohlr.config import PRESETS, VARIANTS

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


# Analysis commands: implemented (argument parsing included) in their modules.
def cmd_evaluate(argv: list[str]) -> int:
    from cfohlr.evaluate import main as evaluate_main

    return evaluate_main(argv)


def cmd_latents(argv: list[str]) -> int:
    from cfohlr.analysis.latents import main as latents_main

    return latents_main(argv)


def cmd_export_figures(argv: list[str]) -> int:
    from cfohlr.analysis.figures import main as figures_main

    return figures_main(argv)


def cmd_ship(argv: list[str]) -> int:
    from cfohlr.ship import main as ship_main

    return ship_main(argv)


def cmd_report(argv: list[str]) -> int:
    from cfohlr.report import main as report_main

    return report_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
