"""The command line's own behaviour (training runs are in test_train.py)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def cfohlr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cfohlr", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("variant", ["cfohlr", "no_c2f", "varibad"])
def test_info_variant_counts_add_up(variant):
    proc = cfohlr("info", "--variant", variant, "--json")
    assert proc.returncode == 0, proc.stderr
    counts = json.loads(proc.stdout)["parameters"]
    parts = {k: v for k, v in counts.items() if k not in ("vae", "policy", "total")}
    assert counts["total"] == sum(parts.values()) == counts["vae"] + counts["policy"]
    if variant == "varibad":
        assert counts["experts"] == counts["gate"] == counts["hypernet"] == 0


def test_bad_input_gives_one_line_errors(tmp_path):
    proc = cfohlr("info", str(tmp_path / "missing"))
    assert proc.returncode == 1 and "does not exist" in proc.stderr and "Traceback" not in proc.stderr
    proc = cfohlr("frobnicate")
    assert proc.returncode == 2 and "unknown command" in proc.stderr
    proc = cfohlr("train", "--out", str(tmp_path / "nothing"), "--resume")
    assert proc.returncode == 2 and "nothing to resume" in proc.stderr
    proc = cfohlr("train", "--preset", "ml99")
    assert proc.returncode == 2 and "ml99" in proc.stderr


# ------------------------------------------------- Config fields tyro cannot parse: one line, exit 2
@pytest.mark.parametrize("args, expected", [
    (["--env.n-envs", "abc"], "--env.n-envs: invalid literal for int()"),
    (["--variant", "foo"], "--variant: 'foo' is not one of cfohlr, no_c2f"),
    (["--env.n-env", "3"], "did you mean --env.n-envs?"),
    (["--ppo.lr"], "--ppo.lr: needs a value"),
    (["--ppo.anneal-lr", "true"], "a bool field takes no value"),
])
def test_unparsable_config_fields_give_one_line_and_exit_2(args, expected, capsys):
    from cfohlr.cli import main

    assert main(["train", "--preset", "smoke", *args]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("cfohlr train: "), err
    assert expected in err and "╭" not in err, err


def test_the_sweep_reports_an_unparsable_trial_field_in_one_line(tmp_path, capsys):
    from cfohlr.cli import main

    assert main(["sweep", "--variants", "cfohlr", "--seeds", "0", "--budget", "100", "--preset",
                 "smoke", "--out", str(tmp_path), "--", "--env.n-envs", "abc"]) == 2
    out, err = capsys.readouterr()
    assert err == "cfohlr sweep: --env.n-envs: invalid literal for int() with base 10: 'abc' (expects INT)\n"
    assert not any(tmp_path.iterdir())  # refused before any trial was planned


def test_a_bad_value_from_the_real_command_is_exactly_one_stderr_line():
    proc = cfohlr("train", "--preset", "smoke", "--env.n-envs", "abc")
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert proc.stderr.splitlines() == [
        "cfohlr train: --env.n-envs: invalid literal for int() with base 10: 'abc' (expects INT)"]


def test_train_help_still_lists_the_config_fields(capsys):
    from cfohlr.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["train", "--preset", "smoke", "--help"])
    assert exit_.value.code in (0, None)
    out = capsys.readouterr().out
    assert "--preset" in out and "--env.n-envs INT" in out


def test_the_launch_fields_old_flags_are_aliases_of_launch():
    """Each launch field's old flag (`--device`, `--env.n-workers`, `--train.update-threads`, ...:
    issue 33 moved them into the launch section), with dashes or underscores, `--flag value` or
    `--flag=value`, gives the Config its `--launch.*` flag gives; all of them at once too."""
    import dataclasses

    from cfohlr.cli.config_args import parse_config
    from cfohlr.config import LaunchConfig, preset
    from cfohlr.config_migration import LAUNCH_MOVED

    assert sorted(LAUNCH_MOVED.values()) == sorted(f.name for f in dataclasses.fields(LaunchConfig))
    default = preset("smoke")
    values = {"device": "cuda", "n_workers": "3", "backend": "ray", "ray_actors": "2",
              "checkpoint_every": "7", "torch_threads": "2", "update_threads": "1"}
    new_args = [a for name, v in values.items() for a in (f"--launch.{name.replace('_', '-')}", v)]
    expected = parse_config(default, new_args, prog="t")
    assert expected == dataclasses.replace(default, launch=LaunchConfig(
        device="cuda", n_workers=3, backend="ray", ray_actors=2, checkpoint_every=7,
        torch_threads=2, update_threads=1))
    old_args = []
    for old, name in LAUNCH_MOVED.items():
        want = getattr(expected.launch, name)
        for flag in {f"--{old}".replace("_", "-"), f"--{old}"}:
            for args in ([flag, values[name]], [f"{flag}={values[name]}"]):
                got = parse_config(default, args, prog="t")
                assert got == dataclasses.replace(default, launch=dataclasses.replace(
                    default.launch, **{name: want})), args
        old_args += [f"--{old}", values[name]]
    assert parse_config(default, old_args, prog="t") == expected


# tyro 1.0.17's box for `--env.n-envs abc`, as it prints it where stdout is UTF-8.
UTF8_BOX = """\
╭─ Value error ────────────────────────────────────────────────────────────────╮
│ Error parsing --env.n-envs: invalid literal for int() with base 10: 'abc'    │
│ ──────────────────────────────────────────────────────────────────────────── │
│ Argument helptext:                                                           │
│     --env.n-envs INT                                                         │
│     B: environments stepped in lock-step, each on its own task (SDVT ML10:   │
│     10 processes). (default: 4)                                              │
│ ──────────────────────────────────────────────────────────────────────────── │
│ For full helptext, see cfohlr train --help                                   │
╰──────────────────────────────────────────────────────────────────────────────╯
"""


def test_the_tyro_box_fallback_keeps_its_first_sentence(capsys):
    """Where tyro's hook is missing (tyro < 1.0) or a failure is of a kind not described, tyro's
    own box is condensed: checked on a UTF-8 box and on the plain one this tyro prints here."""
    import tyro

    from cfohlr.cli.config_args import condense_box
    from cfohlr.config import Config, preset

    assert condense_box(UTF8_BOX) == ("Error parsing --env.n-envs: invalid literal for int() with "
                                      "base 10: 'abc'")
    with pytest.raises(SystemExit):
        tyro.cli(Config, default=preset("smoke"), args=["--variant", "foo"], prog="cfohlr train")
    box = capsys.readouterr().err
    assert len(box.splitlines()) > 3  # the box this replaces
    assert condense_box(box) == ("invalid choice 'foo' for argument '--variant'. Expected one of "
                                 "('cfohlr', 'no_c2f', 'no_hlc', 'varibad', 'gmvae', 'sdvt', 'ldm', "
                                 "'million').")


# --------------------------------------------------------------------- --quiet is quiet
def test_quiet_training_prints_only_the_checkpoint_line(tmp_path, capfd):
    """The cfohlr variant loads the sentence encoder, whose "Loading weights" bar used to print
    under --quiet. In-process (the imports are paid already): one iteration of 4 envs x 2 x 5
    steps, with the encoder cache emptied so that this run loads it."""
    from transformers.utils import logging as hf_logging

    from cfohlr.cli import main
    from cfohlr.language import shared_encoder

    shared_encoder.cache_clear()
    assert hf_logging.is_progress_bar_enabled()  # else the check below could not fail
    out = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--variant", "cfohlr", "--quiet", "--env.horizon", "5",
                 "--train.total-env-steps", "40", "--out", str(out)]) == 0
    stdout, stderr = capfd.readouterr()
    assert stdout == f"checkpoint: {out / 'checkpoint'}\n", stdout
    assert stderr == "", stderr  # no bar ("Loading weights", "it/s", \r), no warning
    assert hf_logging.is_progress_bar_enabled()  # silenced for the load only
