"""Loss terms of the T-Voxel VAE (the paper's Sec. 3.2): BCE pruning, asymmetric vertex loss, BCE
connections, KL.

Each term is averaged over the elements of each batch item, then over the items
(:func:`item_mean`), so a batch's loss is the mean of its items' losses: a global batch split
across data-parallel ranks gives the same loss and gradients as one process holding it all.

Every term is computed in float32 at least: under bf16 autocast the logits arrive in bfloat16, and
a bf16 sum over thousands of elements drops the small ones (:func:`full_precision`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def full_precision(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 when it is a narrower float (bf16 / fp16 from autocast), else ``x`` itself."""
    return x.float() if x.is_floating_point() and x.dtype.itemsize < 4 else x


def item_mean(values: torch.Tensor, item: torch.Tensor, n_items: int) -> torch.Tensor:
    """Mean over items of the per-item mean of (N,) ``values`` grouped by (N,) int64 ``item``.
    An item with no elements contributes 0."""
    values = full_precision(values)
    sums = values.new_zeros(n_items).index_add(0, item, values)
    counts = torch.bincount(item, minlength=n_items).clamp(min=1).to(values.dtype)
    return (sums / counts).mean()


def balanced_item_mean(values: torch.Tensor, targets: torch.Tensor, item: torch.Tensor, n_items: int) -> torch.Tensor:
    """Like :func:`item_mean`, but within each item the positives' mean and the negatives' mean
    weigh half each (class-balanced; an item with one class only takes that class's mean). Recall at
    the coarse levels matters more than precision: a missed parent loses all its vertices, while an
    extra one is pruned a level below."""
    values = full_precision(values)
    pos = targets > 0.5
    zeros = values.new_zeros(n_items)
    s_pos = zeros.index_add(0, item, torch.where(pos, values, 0.0))
    s_neg = zeros.index_add(0, item, torch.where(pos, 0.0, values))
    n_pos = torch.bincount(item[pos], minlength=n_items).to(values.dtype)
    n_neg = torch.bincount(item[~pos], minlength=n_items).to(values.dtype)
    m_pos, m_neg = s_pos / n_pos.clamp(min=1), s_neg / n_neg.clamp(min=1)
    both = (n_pos > 0) & (n_neg > 0)
    per_item = torch.where(both, 0.5 * (m_pos + m_neg), m_pos + m_neg)
    return per_item.mean()


def asymmetric_loss(logits: torch.Tensor, targets: torch.Tensor, gamma_neg: float = 4.0, gamma_pos: float = 0.0,
                    clip: float = 0.0) -> torch.Tensor:
    """(N,) Asymmetric Loss (Ridnik et al. 2021) of (N,) logits against (N,) {0, 1} targets:
    -[y (1-p)^γ+ log p + (1-y) p_m^γ- log(1-p_m)], p = sigmoid(logit), p_m = max(p - clip, 0).
    γ− = 4, γ+ = 0 as the paper; the released code uses γ+ = 1, clip = 0.05."""
    logits = full_precision(logits)
    p = torch.sigmoid(logits)
    log_p = F.logsigmoid(logits)
    if clip > 0:
        p_neg = (p - clip).clamp(min=0)
        log_1mp = torch.log((1 - p_neg).clamp(min=1e-8))
    else:
        p_neg, log_1mp = p, F.logsigmoid(-logits)
    pos = log_p * (1 - p) ** gamma_pos if gamma_pos else log_p
    neg = log_1mp * p_neg ** gamma_neg if gamma_neg else log_1mp
    return -(targets * pos + (1 - targets) * neg)


def bce(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(N,) binary cross-entropy with logits."""
    logits = full_precision(logits)
    return F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none")


def kl_divergence(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """(N,) KL(N(mean, exp(logvar)) || N(0, 1)) per row, averaged over channels (TRELLIS's sparse VAEs
    average over all elements)."""
    mean, logvar = full_precision(mean), full_precision(logvar)
    return 0.5 * (mean.square() + logvar.exp() - 1.0 - logvar).mean(dim=1)
