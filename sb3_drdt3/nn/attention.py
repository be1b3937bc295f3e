"""Causal multi-head self-attention with a key-padding mask (nanoGPT style)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .dropout import Dropout


class CausalSelfAttention(nn.Module):
    """Masked multi-head self-attention over a left-padded sequence.

    A query at position i attends to keys j <= i that are real tokens. Every query also attends to
    itself, so a padded query (whose earlier keys are all padding) never has an empty row: its
    output is finite garbage, and no real query ever attends to a padded key.

    Shapes: ``forward(x (B,L,D), mask (B,L) bool | None) -> (B,L,D)``.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0, max_len: int = 256) -> None:
        super().__init__()
        if d_model % n_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by n_heads={n_heads}")
        self.n_heads = n_heads
        self.dropout = dropout
        self.c_attn = nn.Linear(d_model, 3 * d_model)
        self.c_proj = nn.Linear(d_model, d_model)
        self.resid_dropout = Dropout(dropout)
        self.register_buffer(
            "causal", torch.ones(max_len, max_len, dtype=torch.bool).tril(), persistent=False
        )
        self.register_buffer("eye", torch.eye(max_len, dtype=torch.bool), persistent=False)
        # (weights: DT3Network._init_weights, nanoGPT's N(0, 0.02))

    def _attn_mask(self, mask: torch.Tensor) -> torch.Tensor:
        """(B,L) key-padding mask -> (B,1,L,L) boolean mask, True = may attend."""
        L = mask.shape[1]
        if L <= self.causal.shape[0]:
            causal, eye = self.causal[:L, :L], self.eye[:L, :L]
        else:  # longer than the cached masks: build them for this call
            causal = torch.ones(L, L, dtype=torch.bool, device=mask.device).tril()
            eye = torch.eye(L, dtype=torch.bool, device=mask.device)
        return (mask[:, None, None, :] | eye) & causal

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.c_attn(x).view(B, L, 3, self.n_heads, D // self.n_heads).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # CPU SDPA in bf16 is ~4x slower than fp32 at these short sequences (benchmarks/README.md):
            # the projections run in bf16, the attention itself in fp32.
            with torch.autocast("cpu", enabled=False):
                y = self._attend(q.float(), k.float(), v.float(), mask, p)
        else:
            y = self._attend(q, k, v, mask, p)
        return self.resid_dropout(self.c_proj(y.transpose(1, 2).reshape(B, L, D)))

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, p: float):
        """SDPA of q, k, v (B,H,L,d) with the causal/key-padding mask -> (B,H,L,d)."""
        if mask is None:
            return F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True)
        return F.scaled_dot_product_attention(q, k, v, attn_mask=self._attn_mask(mask.bool()), dropout_p=p)
