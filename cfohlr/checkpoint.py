"""Checkpoint folders: tensors in safetensors, config and metadata in JSON, no pickle.

A checkpoint is a folder:
    model.safetensors   agent weights ("agent.*") and normaliser statistics ("obs_rms.*", ...)
    config.json         the full Config (cfohlr.config.to_dict)
    meta.json           format, variant, benchmark, sizes, env steps, wall time, seed, versions, commit
    optim.pt            optional: optimiser states and RNG states for --resume (weights_only load)
    vae_buffer.safetensors  optional: the VAE's recent meta-episodes, so --resume continues exactly
    progress.csv        optional: one row per training iteration
    eval.json, card.md  optional: written by `cfohlr evaluate` / by hand
It is written to a temporary sibling folder and renamed into place, so a process killed in the
middle of a save leaves the previous checkpoint loadable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from cfohlr.config import Config, from_dict, to_dict
from cfohlr.experimental import LEVERS
from cfohlr.models.agent import Agent
from cfohlr.models.factory import build_modules
from cfohlr.models.normalization import RewardScaler, RunningMeanStd

FORMAT = "cfohlr-checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("model.safetensors", "config.json", "meta.json")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded; the message is one line saying what and how to fix."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the agent (eval mode), its config, metadata and normalisers."""

    path: Path
    cfg: Config
    meta: dict[str, Any]
    agent: Agent
    obs_rms: RunningMeanStd
    reward_scaler: RewardScaler
    optim_state: dict[str, Any] | None = field(default=None, repr=False)
    resume_tensors: dict[str, torch.Tensor] | None = field(default=None, repr=False)


def git_commit() -> str | None:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    import metaworld  # noqa: F401  (imported only for its version)

    out = {}
    for pkg in ("cfohlr", "torch", "metaworld", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def save(path: str | Path, cfg: Config, meta: dict[str, Any], agent: Agent, obs_rms: RunningMeanStd,
         reward_scaler: RewardScaler, optim_state: dict[str, Any] | None = None,
         copy_in: dict[str, Path] | None = None,
         resume_tensors: dict[str, torch.Tensor] | None = None,
         keep_files: tuple[str, ...] = ()) -> Path:
    """Write the checkpoint folder atomically (temp folder, then rename). Returns the path.

    `meta` must hold obs_dim, act_dim, instr_dim and n_components; format fields are added here.
    `copy_in` maps file names to files copied into the new folder (e.g. the live progress.csv);
    files named in `keep_files` that exist in the old folder and are not copied in are carried over.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp"
    old = path.parent / f".{path.name}.old"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    tensors = {f"agent.{k}": v for k, v in agent.state_dict().items()}
    tensors |= {f"obs_rms.{k}": v for k, v in obs_rms.state_dict().items()}
    tensors |= {f"reward_scaler.{k}": v for k, v in reward_scaler.state_dict().items()}
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tmp / "model.safetensors")
    (tmp / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    full_meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "saved_at": time.time(), **meta}
    (tmp / "meta.json").write_text(json.dumps(full_meta, indent=2))
    if optim_state is not None:
        torch.save(optim_state, tmp / "optim.pt")
    if resume_tensors:
        save_file({k: v.contiguous() for k, v in resume_tensors.items()}, tmp / "vae_buffer.safetensors")
    for name, src in (copy_in or {}).items():
        if Path(src).exists():
            shutil.copy2(src, tmp / name)
    for name in keep_files:
        if (path / name).exists() and not (tmp / name).exists():
            shutil.copy2(path / name, tmp / name)
    _fsync_dir(tmp)
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        os.rename(path, old)
    os.rename(tmp, path)
    if old.exists():
        shutil.rmtree(old)
    return path


def _fsync_dir(folder: Path) -> None:
    for f in folder.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def recover(path: str | Path) -> Path:
    """If a save was killed between its two renames, put the previous checkpoint back."""
    path = Path(path)
    old = path.parent / f".{path.name}.old"
    if not path.exists() and old.exists():
        os.rename(old, path)
    return path


def resolve(path: str | Path) -> Path:
    """The checkpoint folder for a checkpoint folder or a run folder (runs/NAME -> its checkpoint/)."""
    path = Path(path)
    if not (path / "meta.json").exists() and (path / "checkpoint").is_dir():
        return recover(path / "checkpoint")
    return recover(path)


def read_meta(path: str | Path) -> dict[str, Any]:
    """meta.json of a checkpoint (or run) folder, checked for format; raises CheckpointError."""
    path = resolve(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}: the folder does not exist "
                              "(train one with `cfohlr train --preset smoke --out runs/smoke`)")
    if not path.is_dir():
        raise CheckpointError(f"{path} is a file; a checkpoint is a folder holding {', '.join(REQUIRED)}")
    missing = [name for name in REQUIRED if not (path / name).exists()]
    if missing:
        raise CheckpointError(f"{path} is not a complete checkpoint: missing {', '.join(missing)}")
    meta = _read_json(path / "meta.json")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a CFOHLR checkpoint (meta.json format is "
                              f"{meta.get('format')!r}, expected {FORMAT!r})")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {meta['format_version']}, newer than this "
                              f"cfohlr reads ({FORMAT_VERSION}): upgrade cfohlr")
    return meta


def _read_json(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{file} is unreadable or not JSON ({type(e).__name__}: {e}); "
                              "the checkpoint is corrupt, use an earlier one or retrain") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{file} does not hold a JSON object; the checkpoint is corrupt")
    return data


# Options added after checkpoints were shipped, with the value that reproduces those checkpoints
# (the dataclass default is what new runs get). The experimental levers declare their own
# (cfohlr.experimental: LEGACY, and defaults that are off).
_ADDED_OPTIONS: dict[tuple[str, str], Any] = {
    ("ppo", "norm_belief"): False,  # before it, the policy saw the raw belief
    ("ppo", "anneal_lr"): False,  # before it, the PPO learning rate was constant
}

# Research levers deleted in the redesign (docs/notebook/README.md says what each did), with the
# value that meant "off": a checkpoint that used one cannot be rebuilt by this version.
_REMOVED_OPTIONS: dict[tuple[str, str], Any] = {
    ("env", "hide_objects"): False,
    ("model", "reward_decoder_input"): "transition",
    ("model", "policy_belief"): "posterior",
    ("ppo", "info_gain_coef"): 0.0,
    ("ppo", "success_bonus"): 0.0,
    ("ppo", "target_distance_coef"): 0.0,
    ("vae", "norm_obs"): False,
    ("train", "anneal_action_std_from"): None,
    ("train", "final_action_std"): ...,  # any value: it was read only with the line above
}


def upgrade_config(data: dict[str, Any]) -> dict[str, Any]:
    """A config.json of an older checkpoint in today's layout: the options it predates set to
    what it used, experimental options moved under "experimental". Raises CheckpointError for a
    checkpoint trained with a lever that was deleted."""
    for (section, name), value in _ADDED_OPTIONS.items():
        part = data.get(section)
        if isinstance(part, dict) and name not in part:
            part[name] = value
    experimental = data.setdefault("experimental", {})
    for lever in LEVERS:
        for old, new in lever.LEGACY.items():
            section, name = old.split(".")
            part = data.get(section)
            if isinstance(part, dict) and name in part:
                experimental.setdefault(lever.NAME, {})[new] = part.pop(name)
    for (section, name), off in _REMOVED_OPTIONS.items():
        part = data.get(section)
        if not isinstance(part, dict) or name not in part:
            continue
        value = part.pop(name)
        if off is not ... and value != off:
            raise CheckpointError(f"this checkpoint was trained with {section}.{name} = {value!r}, a "
                                  "research option removed in the redesign (docs/notebook/README.md);"
                                  " load it with cfohlr before that change (git log)")
    return data


def _upgrade_tensor_names(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Tensor names of older checkpoints in today's layout (the levers' LEGACY_TENSORS: exact
    names, or prefixes ending in '.')."""
    renames = {old: new for lever in LEVERS for old, new in getattr(lever, "LEGACY_TENSORS", {}).items()}
    if not renames:
        return tensors
    out = {}
    for key, value in tensors.items():
        for old, new in renames.items():
            if key == old or (old.endswith(".") and key.startswith(old)):
                key = new + key[len(old):]
                break
        out[key] = value
    return out


def load(path: str | Path, device: str | None = None, with_optim: bool = False) -> Checkpoint:
    """Rebuild agent and normalisers from a checkpoint folder without pickle.

    device overrides the saved config's device (e.g. "cpu" for a checkpoint trained on cuda).
    Raises CheckpointError with one line for a missing, truncated, foreign or newer checkpoint.
    """
    path = resolve(path)
    meta = read_meta(path)
    try:
        cfg = from_dict(upgrade_config(_read_json(path / "config.json")))
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}/config.json does not match this cfohlr's Config ({e}); "
                              "it was written by another version") from None
    if device is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, device=device)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise CheckpointError(f"{path} asks for device {cfg.device!r} but CUDA is not available; "
                              "load it with device='cpu' (CLI: --device cpu)")
    try:
        sizes = {k: int(meta[k]) for k in ("obs_dim", "act_dim", "instr_dim", "n_components")}
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}/meta.json lacks the model sizes ({e})") from None
    try:
        tensors = _upgrade_tensor_names(load_file(path / "model.safetensors", device="cpu"))
    except Exception as e:  # safetensors raises its own error types for truncated headers/data
        raise CheckpointError(f"{path}/model.safetensors is truncated or corrupt ({type(e).__name__}: "
                              f"{e}); use an earlier checkpoint or retrain") from None
    agent, obs_rms, reward_scaler = build_modules(cfg, **sizes)
    for prefix, module in (("agent.", agent), ("obs_rms.", obs_rms), ("reward_scaler.", reward_scaler)):
        part = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        try:
            module.load_state_dict(part, strict=True)
        except RuntimeError as e:
            first = str(e).strip().splitlines()[0]
            raise CheckpointError(f"{path}/model.safetensors does not fit the {cfg.variant} model "
                                  f"({first}); it was written by another version") from None
    agent.eval()
    optim_state = None
    if with_optim and (path / "optim.pt").exists():
        try:
            optim_state = torch.load(path / "optim.pt", map_location=cfg.device, weights_only=True)
        except Exception as e:
            raise CheckpointError(f"{path}/optim.pt is corrupt ({type(e).__name__}); delete it to "
                                  "load the weights without optimiser state") from None
    resume_tensors = None
    if with_optim and (path / "vae_buffer.safetensors").exists():
        try:
            resume_tensors = load_file(path / "vae_buffer.safetensors", device="cpu")
        except Exception as e:
            raise CheckpointError(f"{path}/vae_buffer.safetensors is corrupt ({type(e).__name__}); "
                                  "delete it to resume with an empty VAE buffer") from None
    return Checkpoint(path=path, cfg=cfg, meta=meta, agent=agent, obs_rms=obs_rms,
                      reward_scaler=reward_scaler, optim_state=optim_state,
                      resume_tensors=resume_tensors)
