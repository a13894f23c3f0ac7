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
middle of a save leaves the previous checkpoint loadable; `recover` finishes a save killed between
its two renames. meta.json, written last, holds the sha256 of each tensor file, which `load`
checks, and `load` refuses tensors that are not finite. A trainer holds `RunLock` on the
checkpoint for the whole run (a `.NAME.lock` file beside it), so two never write one folder.

Importing this module costs no torch: the JSON side (resolve, read_meta; the config's migration
in cfohlr.config_migration, the lock in cfohlr.run_lock) serves readers that never build an
agent, such as the workbench's first page; torch, safetensors and the models are imported by
the functions that move tensors.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cfohlr import experimental
from cfohlr.config import Config, to_dict
from cfohlr.config_migration import ConfigFileError, read_config, read_json_object
from cfohlr.run_lock import lock_holder

if TYPE_CHECKING:
    import torch

    from cfohlr.models.agent import Agent
    from cfohlr.models.normalization import RewardScaler, RunningMeanStd

FORMAT = "cfohlr-checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("model.safetensors", "config.json", "meta.json")
TENSOR_FILES = ("model.safetensors", "optim.pt", "vae_buffer.safetensors")
"""The files whose sha256 meta.json's "checksums" holds."""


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

    @property
    def policy_obs_rms(self) -> RunningMeanStd | None:
        """The observation normaliser the policy acts with: obs_rms when the config normalises
        the policy's observations (ppo.norm_obs), else None (it acts on raw observations)."""
        return self.obs_rms if self.cfg.ppo.norm_obs else None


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
    import torch
    from safetensors.torch import save_file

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
    if optim_state is not None:
        torch.save(optim_state, tmp / "optim.pt")
    if resume_tensors:
        save_file({k: v.contiguous() for k, v in resume_tensors.items()}, tmp / "vae_buffer.safetensors")
    (tmp / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    for name, src in (copy_in or {}).items():
        if Path(src).exists():
            shutil.copy2(src, tmp / name)
    for name in keep_files:
        if (path / name).exists() and not (tmp / name).exists():
            shutil.copy2(path / name, tmp / name)
    # meta.json last: a folder with a readable meta.json whose checksums match is complete.
    checksums = {name: _sha256(tmp / name) for name in TENSOR_FILES if (tmp / name).exists()}
    full_meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "saved_at": time.time(), **meta,
                 "checksums": checksums}
    (tmp / "meta.json").write_text(json.dumps(full_meta, indent=2))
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


def _sha256(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _complete(folder: Path) -> bool:
    """Whether a checkpoint folder was written to its end: the required files, a CFOHLR
    meta.json, and every checksum it lists matching (folders without checksums, from before
    them, are not trusted: their meta.json was not written last)."""
    if not folder.is_dir() or not all((folder / name).is_file() for name in REQUIRED):
        return False
    try:
        meta = json.loads((folder / "meta.json").read_text())
        sums = meta["checksums"]
        return meta.get("format") == FORMAT and all(
            (folder / name).is_file() and _sha256(folder / name) == digest
            for name, digest in sums.items())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def recover(path: str | Path, owner: bool = False) -> Path:
    """Finish a save killed between its two renames (the checkpoint renamed to .NAME.old, the
    new copy still .NAME.tmp): the new copy when it is complete, else the previous one, is put
    back at `path`. Returns path. Only `owner` (the caller holds the checkpoint's RunLock) may
    do so while a live trainer holds the lock: it may be between the renames right now."""
    path = Path(path)
    if path.exists():
        return path
    tmp, old = path.parent / f".{path.name}.tmp", path.parent / f".{path.name}.old"
    if not (tmp.exists() or old.exists()) or (not owner and lock_holder(path) is not None):
        return path
    try:
        if _complete(tmp):
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        elif old.is_dir():
            os.rename(old, path)
    except OSError:
        if not path.is_dir():  # not another process recovering it first: a real failure
            raise
    return path


def resolve(path: str | Path) -> Path:
    """The checkpoint folder for a checkpoint folder or a run folder (runs/NAME -> its checkpoint/),
    recovered if a save was killed between its renames."""
    path = Path(path)
    inner = path / "checkpoint"
    if not (path / "meta.json").exists() and (
            inner.is_dir() or (path / ".checkpoint.old").is_dir() or (path / ".checkpoint.tmp").is_dir()):
        return recover(inner)
    return recover(path)


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint folder says of itself without loading its weights (no torch): enough
    to name its caches and the views shipped beside it."""

    path: Path
    cfg: Config
    meta: dict[str, Any]


def describe(path: str | Path) -> CheckpointInfo:
    """The folder's config and meta.json, checked as load checks them; raises CheckpointError."""
    path = resolve(path)
    meta = read_meta(path)
    try:
        return CheckpointInfo(path, read_config(path), meta)
    except ConfigFileError as e:
        raise CheckpointError(str(e)) from None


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
    if not isinstance(meta.get("format_version", 0), int):
        raise CheckpointError(f"{path}/meta.json has format_version {meta['format_version']!r}, not an "
                              "integer; the checkpoint is corrupt, use an earlier one or retrain")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {meta['format_version']}, newer than this "
                              f"cfohlr reads ({FORMAT_VERSION}): upgrade cfohlr")
    for key, kind in _META_FIELDS.items():
        value = meta.get(key)
        if key not in meta:
            why = "lacks"
        elif isinstance(value, bool) or not isinstance(value, kind) or (
                not isinstance(value, str) and value < 0):
            why = f"has a bad {key} ({value!r}) in place of"
        else:
            continue
        raise CheckpointError(f"{path}/meta.json {why} {key}; the checkpoint is corrupt or was not "
                              "written by cfohlr: use an earlier one or retrain")
    return meta


# The meta.json fields every reader relies on, with their types (numbers are >= 0).
_META_FIELDS: dict[str, type | tuple[type, ...]] = {
    "variant": str, "benchmark": str, "seed": int, "iteration": int, "env_steps": int,
    "wall_time_s": (int, float), "obs_dim": int, "act_dim": int, "instr_dim": int,
    "n_components": int}


def _read_json(file: Path) -> dict[str, Any]:
    try:
        return read_json_object(file)
    except ConfigFileError as e:
        raise CheckpointError(str(e)) from None


def _upgrade_tensor_names(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Tensor names of older checkpoints in today's layout (the levers' LEGACY_TENSORS: exact
    names, or prefixes ending in '.')."""
    renames = experimental.legacy_tensors()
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
    import torch
    from safetensors.torch import load_file

    from cfohlr.models.factory import build_modules

    path = resolve(path)
    meta = read_meta(path)
    try:
        cfg = read_config(path)
    except ConfigFileError as e:
        raise CheckpointError(str(e)) from None
    from cfohlr.config import config_problems
    from cfohlr.tasks.instructions import ALL_CLASSES

    problems = config_problems(cfg, ALL_CLASSES)
    if problems:
        raise CheckpointError(f"{path}/config.json has a bad value: {problems[0]}; the checkpoint "
                              "is corrupt or was edited, use an earlier one or retrain")
    if device is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, device=device))
    if cfg.launch.device.startswith("cuda") and not torch.cuda.is_available():
        raise CheckpointError(f"{path} asks for device {cfg.launch.device!r} but CUDA is not "
                              "available; load it with device='cpu' (CLI: --device cpu)")
    try:
        sizes = {k: int(meta[k]) for k in ("obs_dim", "act_dim", "instr_dim", "n_components")}
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}/meta.json lacks the model sizes ({e})") from None
    checksums = meta.get("checksums") if isinstance(meta.get("checksums"), dict) else {}
    _verify(path, "model.safetensors", checksums)
    try:
        tensors = _upgrade_tensor_names(load_file(path / "model.safetensors", device="cpu"))
    except Exception as e:  # safetensors raises its own error types for truncated headers/data
        raise CheckpointError(f"{path}/model.safetensors is truncated or corrupt ({type(e).__name__}: "
                              f"{e}); use an earlier checkpoint or retrain") from None
    bad = first_non_finite(tensors)
    if bad is not None:
        raise CheckpointError(f"{path}/model.safetensors holds non-finite values (NaN or inf) in {bad}: "
                              "the run that wrote it diverged; use an earlier checkpoint or retrain "
                              "(e.g. with smaller learning rates)")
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
        _verify(path, "optim.pt", checksums)
        try:
            optim_state = torch.load(path / "optim.pt", map_location=cfg.launch.device,
                                     weights_only=True)
        except Exception as e:
            raise CheckpointError(f"{path}/optim.pt is corrupt ({type(e).__name__}); delete it to "
                                  "load the weights without optimiser state") from None
    resume_tensors = None
    if with_optim and (path / "vae_buffer.safetensors").exists():
        _verify(path, "vae_buffer.safetensors", checksums)
        try:
            resume_tensors = load_file(path / "vae_buffer.safetensors", device="cpu")
        except Exception as e:
            raise CheckpointError(f"{path}/vae_buffer.safetensors is corrupt ({type(e).__name__}); "
                                  "delete it to resume with an empty VAE buffer") from None
    return Checkpoint(path=path, cfg=cfg, meta=meta, agent=agent, obs_rms=obs_rms,
                      reward_scaler=reward_scaler, optim_state=optim_state,
                      resume_tensors=resume_tensors)


def _verify(path: Path, name: str, checksums: dict[str, Any]) -> None:
    """Raise CheckpointError when meta.json lists a sha256 for `name` that the file does not have
    (checkpoints from before checksums list none and pass)."""
    expected = checksums.get(name)
    if expected is not None and _sha256(path / name) != expected:
        raise CheckpointError(f"{path}/{name} is truncated or corrupt: its sha256 is not the one "
                              "meta.json recorded when it was saved; use an earlier checkpoint or "
                              "retrain")


def first_non_finite(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first floating-point tensor holding NaN or inf, or None."""
    import torch

    for name, value in tensors.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            return name
    return None
