"""Euler sampler for rectified flows, with a timestep shift and classifier-free guidance.

TRELLIS's ``FlowEulerSampler``: ``t`` runs over ``linspace(1, 0, steps + 1)`` remapped by the shift
``t' = s t / (1 + (s - 1) t)`` (s > 1 spends more steps near the noise end), and each step is
``x <- x - (t - t_next) * v(x, t)``. Guidance is the v1 convention ``(1 + w) v_c - w v_u``; with
w = 0 the unconditional branch is never evaluated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import torch

# velocity(x, t, cond) -> v; x (N, ...), t (B,) one time per sample, cond as the model takes it
# (None: the null / unconditional input)
VelocityFn = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]


@dataclass(frozen=True)
class SamplerConfig:
    steps: int = 25
    shift: float = 3.0
    guidance: float = 0.0  # w; 0 = conditional velocity only

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.shift <= 0:
            raise ValueError(f"shift must be > 0, got {self.shift}")

    def to_dict(self) -> dict:
        return asdict(self)


def shift_times(t: torch.Tensor, shift: float) -> torch.Tensor:
    """t' = s t / (1 + (s - 1) t): keeps 0 and 1 fixed, s = 1 is the identity."""
    return shift * t / (1.0 + (shift - 1.0) * t)


def time_grid(steps: int, shift: float) -> torch.Tensor:
    """(steps + 1,) float64 times from 1 down to 0, shifted."""
    return shift_times(torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64), shift)


def guided_velocity(velocity: VelocityFn, x: torch.Tensor, t: torch.Tensor, cond: Any, uncond: Any,
                    guidance: float) -> torch.Tensor:
    """(1 + w) v(x, t, cond) - w v(x, t, uncond); exactly v(x, t, cond) when w = 0."""
    v_c = velocity(x, t, cond)
    if guidance == 0.0:
        return v_c
    return (1.0 + guidance) * v_c - guidance * velocity(x, t, uncond)


@torch.no_grad()
def euler_sample(velocity: VelocityFn, noise: torch.Tensor, n_samples: int, config: SamplerConfig = SamplerConfig(),
                 cond: Any = None, uncond: Any = None) -> torch.Tensor:
    """Integrate dx/dt = v from t = 1 (x = noise) to t = 0.

    velocity: the model's velocity function; noise: (N, ...) the start (a dense batch has N = B, a
    sparse one N rows for B samples); n_samples: B, the length of the time vector passed to
    ``velocity``. Returns x at t = 0, the shape of noise. Deterministic for a given noise tensor.
    """
    x = noise
    ts = time_grid(config.steps, config.shift)
    for i in range(config.steps):
        t, t_next = float(ts[i]), float(ts[i + 1])
        tv = torch.full((n_samples,), t, dtype=noise.dtype)
        v = guided_velocity(velocity, x, tv, cond, uncond, config.guidance)
        x = x - (t - t_next) * v
    return x
