"""The checkpoints shipped in the repository's checkpoints/: every folder loads, is labelled
(card.md, eval.json, the card saying what eval.json says), carries no resume state, the whole
folder stays under 50 MB, and (slow) one of them re-evaluates to its eval.json.

$CFOHLR_SHIPPED_ROOT points these tests at another folder of shipped checkpoints (default: the
repository's checkpoints/). With nothing shipped yet, the tests skip and say so.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate import evaluate_checkpoint, is_stale, read_eval
from cfohlr.ship import CARD_FILE, EXCLUDED_FILES, card_numbers, eval_numbers

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = Path(os.environ.get("CFOHLR_SHIPPED_ROOT", "") or ROOT / "checkpoints")
MAX_TOTAL_BYTES = 50_000_000  # 50 MB
NONE_SHIPPED = (f"no checkpoints shipped yet in {SHIPPED} "
                f"(ship one with `cfohlr ship RUN --out {SHIPPED}/NAME`)")


EXPERIMENTS = "experiments"
"""checkpoints/experiments/: checkpoints of research levers (cfohlr/experimental/)."""


def shipped_folders() -> list[Path]:
    """The shipped checkpoint folders: the non-hidden subfolders of checkpoints/ and of
    checkpoints/experiments/."""
    if not SHIPPED.is_dir():
        return []

    def children(folder: Path) -> list[Path]:
        return [p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")]

    main = [p for p in children(SHIPPED) if p.name != EXPERIMENTS]
    extra = children(SHIPPED / EXPERIMENTS) if (SHIPPED / EXPERIMENTS).is_dir() else []
    return sorted(main) + sorted(extra)


FOLDERS = shipped_folders()
PARAMS = ([pytest.param(p, id=str(p.relative_to(SHIPPED))) for p in FOLDERS]
          or [pytest.param(None, id="none", marks=pytest.mark.skip(reason=NONE_SHIPPED))])


@pytest.mark.parametrize("folder", PARAMS)
def test_shipped_checkpoint_loads_and_is_labelled(folder: Path) -> None:
    ck = ckpt_io.load(folder, device="cpu")
    assert ck.path == folder
    assert (folder / CARD_FILE).is_file(), f"{folder.name}: no card.md"
    assert (folder / "eval.json").is_file(), f"{folder.name}: no eval.json"
    report = read_eval(folder)
    assert not is_stale(report, ck.meta), f"{folder.name}: eval.json is not of these weights"
    assert card_numbers((folder / CARD_FILE).read_text()) == eval_numbers(report)
    resume_state = [p.name for p in folder.rglob("*") if p.name in EXCLUDED_FILES]
    assert not resume_state, f"{folder.name} ships resume state: {resume_state}"


def test_shipped_checkpoints_fit_in_50_mb() -> None:
    if not FOLDERS:
        pytest.skip(NONE_SHIPPED)
    # checkpoints/*/cache/ (latents and recordings made by the workbench) and */evals/ (its
    # evaluations) are git-ignored: not shipped.
    files = [p for p in SHIPPED.rglob("*") if p.is_file()
             and not {"cache", "evals"} & set(p.relative_to(SHIPPED).parts)]
    total = sum(p.stat().st_size for p in files)
    assert total < MAX_TOTAL_BYTES, f"checkpoints/ holds {total / 1e6:.1f} MB, over 50 MB"


@pytest.mark.slow
def test_the_cheapest_shipped_checkpoint_reproduces_its_eval_json() -> None:
    """Re-run the evaluation of the shipped checkpoint whose eval.json took the fewest env steps.

    Tolerance: the evaluation uses the mean action (or seeded sampling) on Meta-World's
    deterministic resets, so on the machine and torch build that wrote eval.json it repeats
    exactly. Elsewhere, other BLAS kernels or thread counts change float sums at the 1e-6 level,
    which can flip the success of an episode that ends right at the success threshold. So we admit
    one flipped episode per task class (1 / n_episodes of its success rate, and the same of the
    mean over classes), and returns within 2% (+1 reward unit) of eval.json's.
    """
    if not FOLDERS:
        pytest.skip(NONE_SHIPPED)
    folder = min(FOLDERS, key=lambda p: (read_eval(p)["timing"]["env_steps"], p.name))
    saved = read_eval(folder)
    st = saved["settings"]
    split = st["splits"][0] if len(st["splits"]) == 1 else "both"
    again = evaluate_checkpoint(folder, split=split, goals=st["goals"], seeds=st["seeds"],
                                deterministic=st["deterministic"], classes=st["classes"],
                                horizon=st["horizon"], progress=False, write=False)
    assert again["settings"]["splits"] == st["splits"]
    for s, block in saved["splits"].items():
        new = again["splits"][s]
        assert set(new["classes"]) == set(block["classes"])
        min_eps = min(c["n_episodes"] for c in block["classes"].values())
        for c, score in [*block["classes"].items(), ("mean", block["mean"])]:
            got = new["mean"] if c == "mean" else new["classes"][c]
            tol = 1.0 / (min_eps if c == "mean" else score["n_episodes"]) + 1e-9
            np.testing.assert_allclose(got["success"], score["success"], rtol=0, atol=tol,
                                       err_msg=f"{folder.name} {s}/{c} success")
            assert abs(got["success_max"] - score["success_max"]) <= tol, f"{s}/{c} success_max"
            np.testing.assert_allclose(got["return"], score["return"], rtol=0.02, atol=1.0,
                                       err_msg=f"{folder.name} {s}/{c} return")
