"""Mamba (S6) layer in pure PyTorch, for the Attention-Mamba ablation.

Same parameterisation as Gu & Dao (2023), ``mamba_simple.Mamba``: input projection to (x, z),
causal depthwise convolution on x, input-dependent (delta, B, C), diagonal A = -exp(A_log), skip D,
output gate SiLU(z). The selective scan runs sequentially over L (contexts are ~18 tokens); no CUDA
kernels are needed. Without the fused kernel, training keeps one (B, 2D, d_state) state per token
for backward, so this ablation is several times slower per sample than the Attention-TTT block on CPU.

Padding (left padding, ``mask`` True = real token): x is zeroed at padded positions before the
causal convolution (exactly what the convolution's own zero padding gives an unpadded sequence),
and the scan input and step size are zeroed at padded positions after it, so a padded prefix leaves
the state at 0 and real outputs do not depend on padding.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class MambaLayer(nn.Module):
    """Selective state-space layer.

    Shapes: ``forward(x (B,L,D), mask (B,L) bool | None) -> (B,L,D)``.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
    ) -> None:
        super().__init__()
        self.d_inner = expand * d_model
        self.d_state = d_state
        self.dt_rank = math.ceil(d_model / 16)
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.conv1d = nn.Conv1d(self.d_inner, self.d_inner, d_conv, groups=self.d_inner, padding=d_conv - 1)
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner)
        self.A_log = nn.Parameter(
            torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(self.d_inner, 1)
        )
        self.D = nn.Parameter(torch.ones(self.d_inner))
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)
        self.dt_min, self.dt_max = dt_min, dt_max
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Mamba's init: PyTorch's default for the projections and the convolution, A = -(1..N) per
        channel, D = 1, and S4D-style step sizes: ``delta = softplus(dt_proj.bias)`` log-uniform in
        ``[dt_min, dt_max]``."""
        for module in (self.in_proj, self.conv1d, self.x_proj, self.out_proj):
            module.reset_parameters()
        with torch.no_grad():
            self.A_log.copy_(torch.log(torch.arange(1, self.d_state + 1, dtype=torch.float32)).repeat(self.d_inner, 1))
            self.D.fill_(1.0)
        nn.init.uniform_(self.dt_proj.weight, -(self.dt_rank**-0.5), self.dt_rank**-0.5)
        log_min, log_max = math.log(self.dt_min), math.log(self.dt_max)
        dt = torch.exp(torch.rand(self.d_inner) * (log_max - log_min) + log_min).clamp_min(1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus

    def _scan(self, u: torch.Tensor, delta: torch.Tensor, Bm: torch.Tensor, Cm: torch.Tensor) -> torch.Tensor:
        """h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t ;  y_t = C_t h_t + D u_t.

        u, delta (B,L,E); Bm, Cm (B,L,N) -> y (B,L,E). The (B,E,N) step tensors are built inside
        the loop rather than for all L at once: same arithmetic, far less memory traffic.
        """
        A = -torch.exp(self.A_log)  # (E,N)
        du = delta * u
        h = torch.zeros(u.shape[0], self.d_inner, self.d_state, dtype=u.dtype, device=u.device)
        ys = []
        for t in range(u.shape[1]):
            dA = torch.exp(delta[:, t, :, None] * A)  # (B,E,N)
            h = torch.addcmul(du[:, t, :, None] * Bm[:, t, None, :], dA, h)
            ys.append(h @ Cm[:, t, :, None])  # (B,E,1)
        return torch.cat(ys, dim=-1).transpose(1, 2) + u * self.D

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        L = x.shape[1]
        xz = self.in_proj(x)
        u, z = xz.chunk(2, dim=-1)  # (B,L,E) each
        keep = None if mask is None else mask.bool().unsqueeze(-1)
        if keep is not None:
            u = u.masked_fill(~keep, 0.0)
        u = F.silu(self.conv1d(u.transpose(1, 2))[..., :L].transpose(1, 2))
        dt, Bm, Cm = self.x_proj(u).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.softplus(self.dt_proj(dt))
        if keep is not None:
            u = u.masked_fill(~keep, 0.0)
            delta = delta.masked_fill(~keep, 0.0)
        y = self._scan(u, delta, Bm, Cm)
        return self.out_proj(y * F.silu(z))
