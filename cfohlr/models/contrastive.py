"""Holistic (category-level) and local (instance-level) contrastive losses on task representations
(paper eq. 6-8).

A batch of representations is `reps (B, M, L)`: M time steps (queries) of B meta-episodes, each
meta-episode labelled with its category (Meta-World class) and its task id (distinct per task).
Similarity is s(u, v) = cos(u, v) / tau ("cosine", the default) or u . v / tau ("dot", as eq. 7-8
print it).

Averaging (`mean`): "per_category" follows the printed equations: eq. 7 is 1/N_cat sum_i over
categories of the mean over category i's queries; eq. 8 averages each task's (query, positive)
terms, then the tasks of a category, then the categories. "pooled" takes one mean over all
queries (HCR) or all (query, positive) pairs (LCR), which weights categories by how many
meta-episodes the batch happens to hold of each.

Two forms of the InfoNCE ratio (`form`):
- "paper": the denominator sums over the negatives only, as eq. 7-8 are written:
      l = -log( exp(s_pos) / sum_neg exp(s_neg) )
- "standard": the positive is in the denominator too (InfoNCE, SimCLR):
      l = -log( exp(s_pos) / (exp(s_pos) + sum_neg exp(s_neg)) )
With cosine similarities both are bounded: "paper" >= log(n_neg) - 2 / tau (it can be negative),
"standard" >= 0; with dot products "paper" is unbounded below. A query with no negative (or no
positive) contributes nothing; when nothing contributes the loss is 0, still attached to the
graph of `reps`.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

InfoNCEForm = Literal["paper", "standard"]
Mean = Literal["per_category", "pooled"]
Similarity = Literal["cosine", "dot"]


def _check(reps: Tensor, form: str, tau: float, mean: str, similarity: str) -> None:
    if reps.dim() != 3:
        raise ValueError(f"reps must be (B, M, L), got shape {tuple(reps.shape)}")
    if form not in ("paper", "standard"):
        raise ValueError(f"infonce form must be 'paper' or 'standard', got {form!r}")
    if mean not in ("per_category", "pooled"):
        raise ValueError(f"contrastive mean must be 'per_category' or 'pooled', got {mean!r}")
    if similarity not in ("cosine", "dot"):
        raise ValueError(f"similarity must be 'cosine' or 'dot', got {similarity!r}")
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")


def _unit(x: Tensor, similarity: str) -> Tensor:
    return F.normalize(x, dim=-1) if similarity == "cosine" else x


def _group_mean(values: Tensor, group: Tensor) -> Tensor:
    """Mean over groups of the mean within each group: values (N,), group (N,) long -> scalar."""
    ids, inverse = torch.unique(group, return_inverse=True)
    sums = values.new_zeros(ids.numel()).index_add(0, inverse, values)
    counts = values.new_zeros(ids.numel()).index_add(0, inverse, torch.ones_like(values))
    return (sums / counts).mean()


def _nce(s_pos: Tensor, lse_neg: Tensor, form: str) -> Tensor:
    # log-ratio with the negatives' log-sum-exp already reduced; stays finite for any tau.
    if form == "paper":
        return lse_neg - s_pos
    return torch.logaddexp(s_pos, lse_neg) - s_pos


def holistic_contrastive_loss(reps: Tensor, category: Tensor, tau: float,
                              form: InfoNCEForm = "paper", mean: Mean = "per_category",
                              similarity: Similarity = "cosine") -> Tensor:
    """L_HCR (eq. 6-7): every query reps[b, t] against the category prototypes.

    c_i = mean of reps over all meta-episodes of category i in the batch and all M steps (eq. 6).
    Positive: the query's own prototype; negatives: the prototypes of the other categories
    present. reps (B, M, L), category (B,) long -> scalar: the mean over categories of their
    queries' mean ("per_category") or the mean over all queries ("pooled"). 0 when the batch
    holds a single category.
    """
    _check(reps, form, tau, mean, similarity)
    b, m, _ = reps.shape
    cats, inverse = torch.unique(category, return_inverse=True)
    n_cat = cats.numel()
    if n_cat < 2:
        return reps.sum() * 0.0
    onehot = F.one_hot(inverse, n_cat).to(reps.dtype)                     # (B, C)
    proto = (onehot.T @ reps.mean(1)) / onehot.sum(0).unsqueeze(-1)       # (C, L)
    q = _unit(reps.reshape(b * m, -1), similarity)
    sims = q @ _unit(proto, similarity).T / tau                            # (B*M, C)
    own = inverse.repeat_interleave(m)                                     # (B*M,)
    s_pos = sims.gather(1, own.unsqueeze(1)).squeeze(1)
    neg = sims.masked_fill(F.one_hot(own, n_cat).bool(), float("-inf"))
    terms = _nce(s_pos, torch.logsumexp(neg, dim=1), form)                 # (B*M,)
    return _group_mean(terms, own) if mean == "per_category" else terms.mean()


def local_contrastive_loss(reps: Tensor, category: Tensor, task_id: Tensor, tau: float,
                           form: InfoNCEForm = "paper", mean: Mean = "per_category",
                           similarity: Similarity = "cosine") -> Tensor:
    """L_LCR (eq. 8): instance discrimination within each category.

    For a query reps[b, t], every representation of the same task at another time step
    (reps[b', t'] with task_id[b'] == task_id[b], (b', t') != (b, t)) is a positive; the
    negatives are all representations of the other tasks of the same category (every meta-episode
    b'' with category[b''] == category[b], task_id[b''] != task_id[b], all M steps). Each
    (query, positive) pair gives one term; "per_category" averages them per task, then over the
    tasks of each category, then over categories; "pooled" takes their plain mean. A query with
    no negative (its category has one task in the batch) contributes nothing.
    reps (B, M, L), category (B,), task_id (B,) long -> scalar.
    """
    _check(reps, form, tau, mean, similarity)
    b, m, _ = reps.shape
    q = _unit(reps.reshape(b * m, -1), similarity)
    sims = q @ q.T / tau                                                   # (N, N)
    cat = category.repeat_interleave(m)
    task = task_id.repeat_interleave(m)
    same_task = task.unsqueeze(0) == task.unsqueeze(1)
    neg = (cat.unsqueeze(0) == cat.unsqueeze(1)) & ~same_task
    pos = same_task & ~torch.eye(b * m, dtype=torch.bool, device=reps.device)
    has_neg = neg.any(1)
    pos = pos & has_neg.unsqueeze(1)
    n_terms = pos.sum()
    if n_terms == 0:
        return reps.sum() * 0.0
    # Rows without negatives keep their raw similarities: their log-sum-exp is unused (masked out
    # of pos) but finite, so no -inf - -inf turns into NaN gradients.
    hide = ~neg & has_neg.unsqueeze(1)
    lse_neg = torch.logsumexp(sims.masked_fill(hide, float("-inf")), dim=1, keepdim=True)
    terms = _nce(sims, lse_neg, form)                                      # (N, N)
    if mean == "pooled":
        return (terms * pos).sum() / n_terms
    # The pair terms' sum and count per task, then the mean per task, per category.
    row_sum, row_n = (terms * pos).sum(1), pos.sum(1).to(terms.dtype)
    rows = row_n > 0
    t = _dense(task)[rows]
    task_sum = row_sum.new_zeros(b * m).index_add(0, t, row_sum[rows])
    task_n = row_n.new_zeros(b * m).index_add(0, t, row_n[rows])
    cat_of_task = cat.new_full((b * m,), -1)
    cat_of_task[t] = cat[rows]
    has = task_n > 0
    return _group_mean(task_sum[has] / task_n[has], cat_of_task[has])


def _dense(ids: Tensor) -> Tensor:
    """ids (N,) -> the same grouping as 0..G-1."""
    return torch.unique(ids, return_inverse=True)[1]
