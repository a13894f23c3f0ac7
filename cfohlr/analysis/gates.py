"""Expert gates alpha = softmax(W z_instr) (paper eq. 4): per instruction of a benchmark, for
edited texts, differences between two texts, and counterfactual episodes (a task run with another
task's or an edited instruction, next to the original).

Shapes: N instructions, K experts. Entropies in nats (max log K: a uniform gate). Variants
without a language gate (no_c2f, varibad, gmvae) raise GateUnavailableError.
"""

from __future__ import annotations

import math
import unicodedata
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr.progress import Progress, step_counter
from cfohlr.tasks import TaskSelectionError, find_task, open_sampler

# torch and the acting loop are imported where they are used: a page that only shows stored
# views (the latent space on arrival) imports this module without paying for torch.
if TYPE_CHECKING:
    import torch

MAX_INSTRUCTION_CHARS = 2000
"""Longer instructions are cut here (and reported); the sentence model itself keeps 256 tokens."""


class GateUnavailableError(ValueError):
    """The checkpoint's variant has no instruction gate."""


class InstructionError(ValueError):
    """An instruction that cannot be embedded (empty, not text)."""


def require_gate(ck: ckpt_io.Checkpoint) -> None:
    """Raise GateUnavailableError unless the checkpoint's agent gates experts by language."""
    import torch

    if not ck.cfg.use_language or ck.agent.gate_weights(torch.zeros(1, ck.agent.instr_dim)) is None:
        raise GateUnavailableError(
            f"variant {ck.cfg.variant!r} has no instruction gate (its policy is one MLP on "
            "[s, z] and ignores the instruction); gates exist for the cfohlr and no_hlc variants")


def prepare_instruction(text: Any, max_chars: int = MAX_INSTRUCTION_CHARS
                        ) -> tuple[str, list[str]]:
    """A clean instruction and notes on what was changed: NFC-normalised, control characters
    replaced by spaces, whitespace collapsed, cut to max_chars. Empty -> InstructionError."""
    if not isinstance(text, str):
        raise InstructionError(f"an instruction must be text, got {type(text).__name__}")
    notes: list[str] = []
    clean = unicodedata.normalize("NFC", text)
    clean = "".join(" " if unicodedata.category(ch).startswith("C") else ch for ch in clean)
    clean = " ".join(clean.split())
    if not clean:
        raise InstructionError("the instruction is empty; write what the robot should do, "
                               "e.g. 'push the puck to the goal'")
    if len(clean) > max_chars:
        notes.append(f"instruction truncated from {len(clean)} to {max_chars} characters")
        clean = clean[:max_chars].rstrip()
    if not clean.isascii():
        notes.append("instruction has non-ASCII characters; the sentence model's vocabulary may "
                     "map some of them to [UNK]")
    return clean, notes


def load_encoder(name: str = "all-MiniLM-L6-v2") -> Any:
    """The frozen SentenceEncoder, loaded once per process (a few seconds the first time)."""
    from cfohlr.language import shared_encoder

    return shared_encoder(name)


def embed(ck: ckpt_io.Checkpoint, texts: Sequence[str], encoder: Any = None,
          names: Sequence[str] | None = None) -> tuple[torch.Tensor, list[str], list[str]]:
    """Embed instructions with the checkpoint's sentence model: (emb (N, D), clean texts, notes).
    Notes include the encoder's token truncation; with several texts each note starts with the
    text's name (names[i], as the reader knows it; "text i" without names)."""
    encoder = encoder or load_encoder(ck.cfg.model.sentence_encoder)
    if encoder.dim != ck.agent.instr_dim:
        raise InstructionError(f"sentence model {encoder.name!r} gives {encoder.dim}-wide "
                               f"embeddings, the checkpoint's gate takes {ck.agent.instr_dim}")
    clean, notes = [], []
    for i, t in enumerate(texts):
        c, n = prepare_instruction(t)
        clean.append(c)
        name = names[i] if names is not None else f"text {i}"
        notes += [f"{name}: {x}" if len(texts) > 1 else x for x in n]
    from cfohlr.rollout import torch_threads_set

    with warnings.catch_warnings(record=True) as caught, torch_threads_set(1):
        warnings.simplefilter("always")
        emb = encoder.encode(clean)
    notes += [str(w.message) for w in caught if "truncated" in str(w.message)]
    return emb.float().cpu(), clean, notes


def gate_entropy(alpha: np.ndarray) -> np.ndarray:
    """Entropy of gate rows: alpha (N, K) -> (N,) nats."""
    a = np.clip(np.asarray(alpha, np.float64), 1e-12, 1.0)
    return -(a * np.log(a)).sum(-1)


@dataclass
class GateTable:
    """Gate weights of N instructions."""

    labels: list[str]
    """N row names (class names, or "text 0", ...)."""
    texts: list[str]
    """N instructions as embedded."""
    alpha: np.ndarray
    """(N, K) float32, rows sum to 1."""
    notes: list[str] = field(default_factory=list)

    @property
    def entropy(self) -> np.ndarray:
        """(N,) nats."""
        return gate_entropy(self.alpha)

    @property
    def max_entropy(self) -> float:
        """log K: the entropy of a uniform gate."""
        return math.log(self.alpha.shape[1])

    def to_dict(self) -> dict[str, Any]:
        return {"labels": self.labels, "texts": self.texts, "alpha": self.alpha.tolist(),
                "entropy": self.entropy.tolist(), "max_entropy": self.max_entropy,
                "notes": self.notes}


def _load(checkpoint: str | Path | ckpt_io.Checkpoint) -> ckpt_io.Checkpoint:
    if isinstance(checkpoint, ckpt_io.Checkpoint):
        return checkpoint
    return ckpt_io.load(checkpoint, device="cpu")


def instruction_gates(checkpoint: str | Path | ckpt_io.Checkpoint, texts: Sequence[str],
                      labels: Sequence[str] | None = None, encoder: Any = None) -> GateTable:
    """Gate weights for arbitrary (e.g. edited) instructions."""
    import torch

    from cfohlr.rollout import torch_threads_set

    ck = _load(checkpoint)
    require_gate(ck)
    if not texts:
        raise InstructionError("no instructions given")
    emb, clean, notes = embed(ck, texts, encoder, labels)
    with torch_threads_set(1), torch.no_grad():
        alpha = ck.agent.gate_weights(emb.to(ck.cfg.launch.device)).cpu().numpy().astype(np.float32)
    names = list(labels) if labels is not None else [f"text {i}" for i in range(len(texts))]
    return GateTable(names, clean, alpha, notes)


def benchmark_gates(checkpoint: str | Path | ckpt_io.Checkpoint, encoder: Any = None,
                    splits: Sequence[str] = ("train", "test")) -> GateTable:
    """Gate weights of every class's instruction of the checkpoint's benchmark (train classes,
    then test classes not among them), labelled by class."""
    from cfohlr.tasks import load_benchmark

    ck = _load(checkpoint)
    require_gate(ck)
    bench = load_benchmark(ck.cfg.env)
    texts: dict[str, str] = {}
    for s in splits:
        for t in bench.tasks(s):
            texts.setdefault(t.category, t.instruction)
    return instruction_gates(ck, list(texts.values()), list(texts), encoder)


@dataclass
class GateDiff:
    """alpha of two texts and their difference (b - a)."""

    texts: tuple[str, str]
    alpha_a: np.ndarray
    """(K,)"""
    alpha_b: np.ndarray
    """(K,)"""
    notes: list[str] = field(default_factory=list)

    @property
    def diff(self) -> np.ndarray:
        """(K,) alpha_b - alpha_a."""
        return self.alpha_b - self.alpha_a

    @property
    def total_variation(self) -> float:
        """0.5 * sum |alpha_b - alpha_a| in [0, 1]."""
        return float(0.5 * np.abs(self.diff).sum())

    @property
    def entropies(self) -> tuple[float, float]:
        e = gate_entropy(np.stack([self.alpha_a, self.alpha_b]))
        return float(e[0]), float(e[1])

    def to_dict(self) -> dict[str, Any]:
        return {"texts": list(self.texts), "alpha_a": self.alpha_a.tolist(),
                "alpha_b": self.alpha_b.tolist(), "diff": self.diff.tolist(),
                "total_variation": self.total_variation, "entropy": list(self.entropies),
                "notes": self.notes}


def gate_difference(checkpoint: str | Path | ckpt_io.Checkpoint, text_a: str, text_b: str,
                    encoder: Any = None, names: tuple[str, str] = ("text A", "text B")
                    ) -> GateDiff:
    """Gate weights of two instructions and how they differ; `names` start their notes (a
    truncated or non-ASCII text), so a note says which text it is about."""
    table = instruction_gates(checkpoint, [text_a, text_b], list(names), encoder)
    return GateDiff((table.texts[0], table.texts[1]), table.alpha[0], table.alpha[1], table.notes)


@dataclass
class Counterfactual:
    """The same tasks run with their own and with another instruction."""

    task_ids: list[str]
    original: list[str]
    """Per task, its own instruction."""
    instruction: str
    """The instruction swapped in."""
    success: np.ndarray
    """(2, N, n_roll): [original, counterfactual] success per rollout."""
    returns: np.ndarray
    """(2, N, n_roll) raw returns."""
    alpha: np.ndarray
    """(2, N, K) gate weights [original, counterfactual]."""
    deterministic: bool
    horizon: int
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Means over tasks: success and return per rollout, original vs counterfactual."""
        out: dict[str, Any] = {"task_ids": self.task_ids, "instruction": self.instruction,
                               "original": sorted(set(self.original)), "notes": self.notes,
                               "deterministic": self.deterministic, "horizon": self.horizon}
        for i, name in enumerate(("original_run", "counterfactual_run")):
            out[name] = {"success": self.success[i].mean(0).tolist(),
                         "success_max": float(self.success[i].max(-1).mean()),
                         "return": self.returns[i].mean(0).tolist(),
                         "alpha": self.alpha[i].mean(0).tolist()}
        return out


def counterfactual(checkpoint: str | Path | ckpt_io.Checkpoint, task: str, instruction: str, *,
                   goals: int = 1, deterministic: bool = True, horizon: int | None = None,
                   seed: int = 0, n_workers: int | None = None, encoder: Any = None,
                   progress: bool | Progress | None = None) -> Counterfactual:
    """Run `task` ("push-v3/3", or a class name for its first `goals` instances) with its own
    instruction and with `instruction`, side by side (same goals, same seed). progress: as
    cfohlr.progress describes."""
    import torch

    from cfohlr.language import embed_instructions
    from cfohlr.rollout import run_meta_episodes
    from cfohlr.tasks import load_benchmark

    ck = _load(checkpoint)
    require_gate(ck)
    bench = load_benchmark(ck.cfg.env)
    if "/" in task.split(":")[-1]:
        specs = [find_task(bench, task)]
    else:
        prefix, _, name = task.rpartition(":")
        first = find_task(bench, f"{prefix + ':' if prefix else ''}{name}/0")
        specs = [t for t in bench.tasks(first.split) if t.category == name][:max(1, goals)]
    emb_new, clean, notes = embed(ck, [instruction], encoder)
    own, _ = embed_instructions(ck.cfg, bench.instructions)
    instr = torch.cat([torch.stack([own[t.category] for t in specs]),
                       emb_new.expand(len(specs), -1)])
    both = specs + specs
    H = horizon or ck.cfg.env.horizon
    with (step_counter(progress, len(both) * H * ck.cfg.env.n_roll, "counterfactual") as count,
          open_sampler(ck.cfg, len(both), n_workers=n_workers, horizon=horizon,
                       seed=seed) as sampler):
        res = run_meta_episodes(ck.agent, both, sampler, instr, ck.policy_obs_rms,
                                deterministic=deterministic, seed=seed, record_gates=True,
                                progress=count)
    n = len(specs)

    def split(a: np.ndarray) -> np.ndarray:  # rows: original, counterfactual
        return np.stack([a[:n], a[n:]])

    assert res.gates is not None
    return Counterfactual([t.task_id for t in specs], [t.instruction for t in specs], clean[0],
                          split(res.success), split(res.returns), split(res.gates),
                          deterministic, res.horizon, notes)


__all__ = [
    "MAX_INSTRUCTION_CHARS",
    "Counterfactual",
    "GateDiff",
    "GateTable",
    "GateUnavailableError",
    "InstructionError",
    "TaskSelectionError",
    "benchmark_gates",
    "counterfactual",
    "embed",
    "gate_difference",
    "gate_entropy",
    "instruction_gates",
    "load_encoder",
    "prepare_instruction",
    "require_gate",
]
