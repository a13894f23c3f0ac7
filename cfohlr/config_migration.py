"""Reading a checkpoint's config.json: the migration of older configs to today's Config, and
`read_config(folder)`, the one call every reader makes; and the old spellings of Config flags.

A config.json is kept as written; reading it sets the options a checkpoint predates to what it
used (`_ADDED_OPTIONS`), moves the launch fields into the launch section (`LAUNCH_MOVED`) and
options that were research levers to or from cfohlr.experimental, and refuses a checkpoint
trained with a lever since deleted. The command line takes the launch fields' old flags
(`--device`, `--env.n-workers`, ...) as aliases of today's (`upgrade_flags`). No torch.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cfohlr.config import Config, LaunchConfig, from_dict
from cfohlr.experimental import LEVERS

CONFIG_FILE = "config.json"


class ConfigFileError(ValueError):
    """A config.json that cannot give a Config (unreadable, of another version, or trained with a
    deleted lever); the message is one line saying what and how to fix."""


# Options added after checkpoints were shipped, with the value that reproduces those checkpoints
# (the dataclass default is what new runs get). The experimental levers declare their own
# (cfohlr.experimental: LEGACY, and defaults that are off).
_ADDED_OPTIONS: dict[tuple[str, str], Any] = {
    ("ppo", "norm_belief"): False,  # before it, the policy saw the raw belief
    ("ppo", "anneal_lr"): False,  # before it, the PPO learning rate was constant
    # Before the ELBO took VariBAD's convention and the contrastive means their printed form:
    ("vae", "reconstruction"): "mean",
    ("vae", "kl_to"): "prior",
    ("vae", "contrastive_mean"): "pooled",
    ("vae", "similarity"): "cosine",
    ("model", "gate_logit_scale"): 1.0,  # before it, the gate was eq. 4 as printed
    # Before the reference VAE settings became options (issue 32), the VAE ran as these say:
    ("vae", "reduction"): "ours",
    ("vae", "grad_clip"): 0.0,
    ("vae", "tbptt"): 0,
    ("vae", "decoder_next_state"): False,
    ("vae", "decoder_dropout"): 0.0,
    # Before SDVT's policy conditioning became options (issue 32 item 3): raw belief, free std.
    ("model", "action_std_min"): 0.0,
    ("model", "action_std_max"): 0.0,
    ("model", "belief_embed_dim"): 0,
}

LAUNCH_MOVED: dict[str, str] = {
    "device": "device",
    "env.n_workers": "n_workers",
    "env.backend": "backend",
    "env.ray_actors": "ray_actors",
    "train.checkpoint_every": "checkpoint_every",
    "train.torch_threads": "torch_threads",
    "train.update_threads": "update_threads",
}
"""Where each launch field was before the launch section (issue 33): the old "section.name" (or
top-level name) -> its LaunchConfig field. An older config.json's values move there (a checkpoint
that predates a field gets LaunchConfig's default: before the ray backend every run stepped
locally), and the old flags are aliases of `--launch.*`."""

_LAUNCH_FLAGS: dict[str, str] = {
    **{f"--{old}".replace("_", "-"): new for old, new in LAUNCH_MOVED.items()},
    **{f"--launch.{f.name}".replace("_", "-"): f.name for f in dataclasses.fields(LaunchConfig)},
}
"""Every flag of a launch field, old and new, in dashes -> the LaunchConfig field it sets."""


def launch_field_of(arg: str) -> str | None:
    """The LaunchConfig field a command-line token sets (`--launch.update-threads`, or an old
    spelling: `--train.update_threads`, `--device=cuda`), else None."""
    flag = arg.partition("=")[0]
    return _LAUNCH_FLAGS.get(flag.replace("_", "-")) if flag.startswith("--") else None


def upgrade_flags(args: Sequence[str]) -> list[str]:
    """Config flags with every launch flag spelled as today's `--launch.field-name` (the old ones,
    with dashes or underscores and in `--flag=value` form too, are aliases); the rest as given."""
    out = []
    for arg in args:
        name = launch_field_of(arg)
        _, eq, value = arg.partition("=")
        out.append(arg if name is None else f"--launch.{name.replace('_', '-')}{eq}{value}")
    return out


def _move_launch_fields(data: dict[str, Any]) -> None:
    """The launch fields of an older config.json moved into its "launch" section, every field
    spelled out (LaunchConfig's default where the checkpoint predates it)."""
    moved: dict[str, Any] = {}
    for old, new in LAUNCH_MOVED.items():
        section, _, name = old.rpartition(".")
        part = data.get(section) if section else data
        if isinstance(part, dict) and name in part:
            moved[new] = part.pop(name)
    launch = data.get("launch", {})
    if isinstance(launch, dict):
        data["launch"] = {**dataclasses.asdict(LaunchConfig()), **moved, **launch}


# Levers that became core options: (lever, field) -> (section, name). A config.json written while
# the option was a lever keeps its value.
_GRADUATED: dict[tuple[str, str], tuple[str, str]] = {
    ("gate_scale", "logit_scale"): ("model", "gate_logit_scale"),
}

# Research levers deleted in the redesign or after it (docs/notebook/README.md says what each
# did), with the value that meant "off": a checkpoint that used one cannot be rebuilt by this
# version.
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
    # Deleted after the redesign, once measured (a lever of cfohlr/experimental/: its settings).
    ("experimental", "vae_input_norm"): {"enabled": False},
    # Deleted by issue 33: no machine measured showed a gain (docs/notebook/README.md).
    ("train", "overlap_vae"): False,
    # Any value: it ordered the envs' stepping during training (per-row results equal to the
    # lock-step loop's to ~1e-7), so the weights load and evaluate as trained.
    ("env", "double_buffer"): ...,
}


def upgrade_config(data: dict[str, Any]) -> dict[str, Any]:
    """A config.json of an older checkpoint in today's layout: the options it predates set to
    what it used, launch fields moved under "launch", experimental options under "experimental".
    Raises ConfigFileError for a checkpoint trained with a lever that was deleted."""
    _move_launch_fields(data)
    experimental = data.get("experimental")
    for (lever_name, option), (section, name) in _GRADUATED.items():
        settings = experimental.get(lever_name) if isinstance(experimental, dict) else None
        part = data.get(section)
        if isinstance(settings, dict) and isinstance(part, dict) and option in settings:
            part.setdefault(name, settings[option])
        if isinstance(experimental, dict) and isinstance(settings, dict):
            settings.pop(option, None)
            if not settings:
                experimental.pop(lever_name)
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
        if isinstance(experimental, dict):  # every lever spelled out, off unless set
            experimental[lever.NAME] = {**dataclasses.asdict(lever.Settings()),
                                        **experimental.get(lever.NAME, {})}
    for (section, name), off in _REMOVED_OPTIONS.items():
        part = data.get(section)
        if not isinstance(part, dict) or name not in part:
            continue
        value = part.pop(name)
        if off is not ... and value != off:
            raise ConfigFileError(f"this checkpoint was trained with {section}.{name} = {value!r}, a "
                                  "research option since removed (docs/notebook/README.md); load it"
                                  " with cfohlr before that change (git log)")
    return data


def read_config(folder: str | Path) -> Config:
    """The Config of checkpoint folder `folder` (its config.json, upgraded to today's layout).
    Raises ConfigFileError with one line for a missing, unreadable or foreign file, or one of a
    checkpoint trained with a deleted lever. The values are not range-checked here
    (cfohlr.config.config_problems does that)."""
    file = Path(folder) / CONFIG_FILE
    data = read_json_object(file)
    try:
        return from_dict(upgrade_config(data))
    except ConfigFileError as e:
        raise ConfigFileError(f"{folder}: {e}") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise ConfigFileError(f"{file} does not match this cfohlr's Config ({e}); it was written "
                              "by another version") from None


def read_json_object(file: Path) -> dict[str, Any]:
    """A checkpoint's JSON file (config.json, meta.json) as a dict; ConfigFileError with one line
    for a file that is unreadable, not JSON, or not an object."""
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigFileError(f"{file} is unreadable or not JSON ({type(e).__name__}: {e}); the "
                              "checkpoint is corrupt, use an earlier one or retrain") from None
    if not isinstance(data, dict):
        raise ConfigFileError(f"{file} does not hold a JSON object; the checkpoint is corrupt")
    return data
