"""Rectified-flow matching as TRELLIS trains it (paper Sec. 3.3).

The path runs from data at t = 0 to noise at t = 1::

    x_t = (1 - t) * x0 + (sigma + (1 - sigma) * t) * eps,      sigma = 1e-5
    v   = d x_t / d t = (1 - sigma) * eps - x0                    (the regression target)

The loss is the plain MSE between the predicted and target velocity (over every element of a dense
grid, over every feature row of a sparse latent). Training times come from a logit-normal
``t = sigmoid(N(m, s))`` with m = s = 1 (median t ~ 0.73, weighted towards noise), and the
condition of a row is swapped for the "null" condition with probability ``p_uncond`` so that one
network gives both the conditional and the unconditional velocity (classifier-free guidance).
"""

from __future__ import annotations

import torch

from lato_model.configs import SIGMA_MIN, FlowConfig


def _per_row(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Broadcast t of shape (B,) (one time per sample) or (N,) (one per row) against x (N, ...)."""
    if t.ndim != 1 or t.shape[0] != x.shape[0]:
        raise ValueError(f"t must have shape ({x.shape[0]},) to match x {tuple(x.shape)}, got {tuple(t.shape)}")
    return t.to(x.dtype).reshape(-1, *([1] * (x.ndim - 1)))


def noise_path(x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, sigma_min: float = SIGMA_MIN) -> torch.Tensor:
    """x_t = (1 - t) x0 + (sigma + (1 - sigma) t) eps.

    x0, eps: (N, ...) data and standard-normal noise of the same shape; t: (N,) in [0, 1].
    Returns x_t with the shape of x0: x0 at t = 0, eps at t = 1.
    """
    if x0.shape != eps.shape:
        raise ValueError(f"x0 {tuple(x0.shape)} and eps {tuple(eps.shape)} must have the same shape")
    tt = _per_row(t, x0)
    return (1.0 - tt) * x0 + (sigma_min + (1.0 - sigma_min) * tt) * eps


def velocity_target(x0: torch.Tensor, eps: torch.Tensor, sigma_min: float = SIGMA_MIN) -> torch.Tensor:
    """The velocity of the path, (1 - sigma) eps - x0 (independent of t). Shape of x0."""
    return (1.0 - sigma_min) * eps - x0


def flow_loss(v_pred: torch.Tensor, v_target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every element (a scalar)."""
    if v_pred.shape != v_target.shape:
        raise ValueError(f"prediction {tuple(v_pred.shape)} and target {tuple(v_target.shape)} differ in shape")
    return torch.mean((v_pred.float() - v_target.float()) ** 2)


def sample_t(n: int, *, mean: float = 1.0, std: float = 1.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n,) float32 training times t = sigmoid(N(mean, std))."""
    return torch.sigmoid(mean + std * torch.randn(n, generator=generator))


def drop_mask(n: int, p_uncond: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n,) bool, True where a sample's condition is replaced by the null condition."""
    if p_uncond <= 0:
        return torch.zeros(n, dtype=torch.bool)
    return torch.rand(n, generator=generator) < p_uncond


def flow_matching_loss(velocity, x0: torch.Tensor, n_samples: int, config: FlowConfig, generator: torch.Generator,
                       cond: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
    """One rectified-flow training loss over a batch of ``n_samples`` (B) samples.

    velocity(x_t, t, cond, drop) -> v: the model; x0: (B, ...) dense data, or (N, C) rows of B sparse
    samples with ``rows`` (N,) int64 the sample of each row; cond: (B,) condition or None. Draws
    t ~ logitNormal(m, s) per sample, eps ~ N(0, 1) and the dropped conditions from ``generator``.
    Returns the scalar MSE against (1 - sigma) eps - x0. The path and the target are float32 at
    least (x0 may come from a bf16 autocast encoder).
    """
    x0 = x0.to(torch.promote_types(x0.dtype, torch.float32))
    t = sample_t(n_samples, mean=config.t_mean, std=config.t_std, generator=generator).to(x0.device)
    eps = torch.randn(x0.shape, generator=generator).to(device=x0.device, dtype=x0.dtype)
    drop = drop_mask(n_samples, config.p_uncond, generator).to(x0.device) if cond is not None else None
    x_t = noise_path(x0, eps, t if rows is None else t[rows], config.sigma_min)
    return flow_loss(velocity(x_t, t, cond, drop), velocity_target(x0, eps, config.sigma_min))
