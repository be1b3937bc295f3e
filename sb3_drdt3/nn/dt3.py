"""DT3Network: Decision-Transformer token layout with Attention-TTT blocks; predicts coarse actions."""

from __future__ import annotations

import torch
from torch import nn

from .blocks import AttentionMambaBlock, AttentionTTTBlock, GPTBlock
from .dropout import Dropout
from .mamba import MambaLayer
from .ttt import TTTLinear
from .utils import num_parameters

SEQUENCE_MODELS = ("attention_ttt", "gpt", "attention_mamba")


class DT3Network(nn.Module):
    """Return-conditioned sequence model over (R_1, s_1, a_1, ..., R_K, s_K, a_K).

    Every token type has its own linear embedding; a learnt timestep embedding is added to all
    three tokens of a step; then embedding LayerNorm and dropout (as DT), ``n_layers`` blocks,
    a final LayerNorm, and the coarse action ``tanh(Linear(h_state))`` read from each *state*
    token, so the prediction at step t sees R_<=t, s_<=t and a_<t only (never a_t: at inference the
    newest action slot holds a zero placeholder).

    Args:
        sequence_model: ``"attention_ttt"`` (DT3/DRDT3), ``"gpt"`` (DT), ``"attention_mamba"``.
        ttt_mini_batch_size: TTT chunk size; ``None`` = ``3 * context_len`` (the whole context is
            one chunk).
        ttt_n_heads: TTT heads (``None``: as many as the attention's ``n_heads``; the TTT head dim
            ``embed_dim / ttt_n_heads`` sets the inner model's size and its learning-rate scale ``1/d``).
        block_mlp: append GPT-2's 4x GELU MLP (with Add & Norm) to every Attention-TTT block; beyond
            the paper, whose block has none (``"attention_ttt"`` only: GPT-2 blocks have theirs).
        max_timestep: size of the timestep table; larger timesteps are clamped to
            ``max_timestep - 1`` (and negative ones to 0).
        dropout: dropout rate of the embeddings, attention, TTT / Mamba and MLP outputs.
        ttt_inner: TTT's inner model, ``"ln_residual"`` (the official layer's ``x + LN(x W + b)``) or
            ``"wx"`` (the paper's linear ``f``): :class:`sb3_drdt3.nn.TTTLinear`'s ``inner``.
        ttt_base_lr: scale of TTT's learnable inner learning rate (its ``base_lr``).

    All actions are normalised to [-1, 1]; the policy maps them to the environment's bounds. (The
    network of the algorithms :class:`sb3_drdt3.DT3` / ``DRDT3``; ``SeqPolicy.dt3`` holds it.)
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        context_len: int = 6,
        embed_dim: int = 128,
        n_layers: int = 1,
        n_heads: int = 4,
        max_timestep: int = 1000,
        sequence_model: str = "attention_ttt",
        dropout: float = 0.1,
        ttt_inner: str = "ln_residual",
        ttt_mini_batch_size: int | None = None,
        ttt_base_lr: float = 1.0,
        ttt_n_heads: int | None = None,
        block_mlp: bool = False,
    ) -> None:
        super().__init__()
        if sequence_model not in SEQUENCE_MODELS:
            raise ValueError(f"sequence_model must be one of {SEQUENCE_MODELS}, got {sequence_model!r}")
        if block_mlp and sequence_model != "attention_ttt":
            why = " (GPT-2 blocks have their MLP already: DT needs no block_mlp)" if sequence_model == "gpt" else ""
            raise ValueError(
                f"block_mlp=True adds an MLP to the Attention-TTT block of DT3/DRDT3 (sequence_model='attention_ttt'); "
                f"sequence_model={sequence_model!r} has no such block{why}. Drop block_mlp, or use DT3/DRDT3 with "
                "their Attention-TTT blocks."
            )
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.context_len, self.embed_dim = context_len, embed_dim
        self.max_timestep = max_timestep
        self.sequence_model = sequence_model

        self.embed_return = nn.Linear(1, embed_dim)
        self.embed_state = nn.Linear(obs_dim, embed_dim)
        self.embed_action = nn.Linear(act_dim, embed_dim)
        self.embed_timestep = nn.Embedding(max_timestep, embed_dim)
        self.embed_ln = nn.LayerNorm(embed_dim)
        self.drop = Dropout(dropout)

        if sequence_model == "attention_ttt":
            ttt_kwargs = {
                "mini_batch_size": ttt_mini_batch_size or 3 * context_len,
                "inner": ttt_inner,
                "base_lr": ttt_base_lr,
                "n_heads": ttt_n_heads or n_heads,
            }
            blocks = [AttentionTTTBlock(embed_dim, n_heads, dropout, ttt_kwargs, block_mlp) for _ in range(n_layers)]
        elif sequence_model == "gpt":
            blocks = [GPTBlock(embed_dim, n_heads, dropout) for _ in range(n_layers)]
        else:
            blocks = [AttentionMambaBlock(embed_dim, n_heads, dropout) for _ in range(n_layers)]
        self.blocks = nn.ModuleList(blocks)
        self.ln_f = nn.LayerNorm(embed_dim)
        self.action_head = nn.Linear(embed_dim, act_dim)
        self.apply(self._init_weights)
        for module in self.modules():
            if isinstance(module, (TTTLinear, MambaLayer)):
                module.reset_parameters()  # their own init: TTT's inner state, Mamba's S4D step sizes

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        """N(0, 0.02) weights of every Linear and Embedding, zero biases: nanoGPT's (and GPT-2's) base init,
        without their extra 1/sqrt(2 n_layer) scaling of the residual projections (``c_proj``).

        (TTT-Linear and Mamba layers are reset with their own init afterwards; the refiner's DiT-style
        adaLN-Zero init is :meth:`sb3_drdt3.nn.NoiseApproximator.initialize_weights`.)
        """
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)

    def embed(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Interleaved token embeddings (B, 3K, D).

        Inputs of padded steps are replaced by zeros first, so padding garbage (even NaN) can
        reach neither the outputs nor the gradients.
        """
        B, K = states.shape[:2]
        timesteps = timesteps.long().clamp(0, self.max_timestep - 1)
        if mask is not None:
            keep = mask.bool()
            states = torch.where(keep[..., None], states, 0.0)
            actions = torch.where(keep[..., None], actions, 0.0)
            returns_to_go = torch.where(keep, returns_to_go, 0.0)
            timesteps = torch.where(keep, timesteps, 0)
        t = self.embed_timestep(timesteps)
        tokens = torch.stack(
            (
                self.embed_return(returns_to_go.unsqueeze(-1)) + t,
                self.embed_state(states) + t,
                self.embed_action(actions) + t,
            ),
            dim=2,
        )  # (B,K,3,D): R_t, s_t, a_t
        return self.drop(self.embed_ln(tokens.reshape(B, 3 * K, self.embed_dim)))

    def forward(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
        mask: torch.Tensor | None = None,
        last_only: bool = False,
        return_hidden: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """states (B,K,obs_dim), actions (B,K,act_dim) in [-1,1], returns_to_go (B,K), timesteps (B,K)
        long, mask (B,K) bool (True = real step; left padding) -> coarse actions (B,K,act_dim) in [-1,1],
        or with ``last_only`` only the newest step's (B,act_dim) (acting: the head runs on one token).
        ``return_hidden``: also return the normalised hidden state the head reads, (B,K,D) or (B,D).
        """
        B, K = states.shape[:2]
        token_mask = None if mask is None else mask.bool().repeat_interleave(3, dim=1)  # (B,3K)
        h = self.embed(states, actions, returns_to_go, timesteps, mask)
        for block in self.blocks:
            h = block(h, token_mask)
        h_state = h.reshape(B, K, 3, self.embed_dim)[:, -1 if last_only else slice(None), 1]  # state tokens
        h_state = self.ln_f(h_state)
        actions = torch.tanh(self.action_head(h_state))
        return (actions, h_state) if return_hidden else actions

    def num_parameters(self, trainable_only: bool = True) -> int:
        return num_parameters(self, trainable_only)
