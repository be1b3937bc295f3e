"""Sequence blocks of DT3 and its ablations. All: ``forward(x (B,L,D), mask (B,L) bool | None) -> (B,L,D)``.

* :class:`AttentionTTTBlock` (DRDT3): masked attention -> Add & Norm -> TTT-Linear -> Add & Norm
  (``mlp=True``, beyond the paper: -> GPT-2's 4x GELU MLP -> Add & Norm).
* :class:`GPTBlock` (Decision Transformer): pre-norm GPT-2 block, attention + 4x GELU MLP.
* :class:`AttentionMambaBlock` (ablation): masked attention -> Add & Norm -> Mamba -> Add & Norm.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .attention import CausalSelfAttention
from .dropout import Dropout
from .mamba import MambaLayer
from .ttt import TTTLinear


class MLP(nn.Module):
    """GPT-2 feed-forward: Linear(D, 4D) -> GELU -> Linear(4D, D) -> dropout. (B,L,D) -> (B,L,D)."""

    def __init__(self, d_model: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.c_fc = nn.Linear(d_model, 4 * d_model)
        self.gelu = nn.GELU()
        self.c_proj = nn.Linear(4 * d_model, d_model)
        self.dropout = Dropout(dropout)  # (weights: DT3Network._init_weights, nanoGPT's N(0, 0.02))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(self.gelu(self.c_fc(x))))


class GPTBlock(nn.Module):
    """Pre-norm GPT-2 block: x += Attn(LN(x)); x += MLP(LN(x))."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.1) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(d_model)
        self.attn = CausalSelfAttention(d_model, n_heads, dropout)
        self.ln_2 = nn.LayerNorm(d_model)
        self.mlp = MLP(d_model, dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        x = x + self.mlp(self.ln_2(x))
        return x


class AttentionTTTBlock(nn.Module):
    """Post-norm Attention-TTT block (paper Fig. 2): x = LN(x + Attn(x)); x = LN(x + TTT(x)).

    ``ttt_kwargs`` go to :class:`TTTLinear` (``mini_batch_size``, ``inner``, ``base_lr``; ``n_heads``
    defaults to the attention's). ``mlp=True`` (beyond the paper, whose block has no feed-forward: its
    only per-token non-linearity is TTT's LayerNorm) appends GPT-2's MLP: x = LN(x + MLP(x)).
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        dropout: float = 0.1,
        ttt_kwargs: dict[str, Any] | None = None,
        mlp: bool = False,
    ) -> None:
        super().__init__()
        ttt_kwargs = {"n_heads": n_heads, **(ttt_kwargs or {})}
        self.attn = CausalSelfAttention(d_model, n_heads, dropout)
        self.ln_1 = nn.LayerNorm(d_model)
        self.ttt = TTTLinear(d_model, **ttt_kwargs)
        self.dropout = Dropout(dropout)
        self.ln_2 = nn.LayerNorm(d_model)
        # (plain None attributes when off, not registered None slots: a registered slot would make a strict
        # load_state_dict accept, and drop, the weights of a block that has the MLP)
        self.mlp = MLP(d_model, dropout) if mlp else None
        self.ln_3 = nn.LayerNorm(d_model) if mlp else None

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.ln_1(x + self.attn(x, mask))
        x = self.ln_2(x + self.dropout(self.ttt(x, mask)))
        if self.mlp is not None:
            x = self.ln_3(x + self.mlp(x))
        return x


class AttentionMambaBlock(nn.Module):
    """Post-norm Attention-Mamba block: x = LN(x + Attn(x)); x = LN(x + Mamba(x))."""

    def __init__(
        self, d_model: int, n_heads: int, dropout: float = 0.1, mamba_kwargs: dict[str, Any] | None = None
    ) -> None:
        super().__init__()
        self.attn = CausalSelfAttention(d_model, n_heads, dropout)
        self.ln_1 = nn.LayerNorm(d_model)
        self.mamba = MambaLayer(d_model, **(mamba_kwargs or {}))
        self.dropout = Dropout(dropout)
        self.ln_2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.ln_1(x + self.attn(x, mask))
        x = self.ln_2(x + self.dropout(self.mamba(x, mask)))
        return x
