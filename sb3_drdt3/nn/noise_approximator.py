"""The refiner's network: the noise approximator eps_theta(a^i, i, condition) (paper Fig. 2, right).

The diffusion process that trains and samples with it lives in :mod:`sb3_drdt3.nn.diffusion` (as
DiT keeps ``models.py`` apart from ``gaussian_diffusion.py``).

The condition c = MLP([step embedding of i, condition]) drives DiT-style adaptive LayerNorm: for every
residual block an MLP (SiLU, Linear) of c gives (shift, scale, gate) and
``h = h + gate * MLP(LN(h) * (1 + scale) + shift)``, where MLP is the gated MLP
``Linear_out(GELU(Linear_a(u)) * Linear_b(u))`` with expansion M. adaLN-Zero (DiT): the modulations'
last Linear and the output Linear start at zero, so at initialisation every block is the identity and
the predicted noise is exactly 0.

Ablations (paper Table "noise approximator"): ``mlp="plain"`` (w/o gated MLP: ``Linear(GELU(Linear(u)))``
of the same expansion) and ``conditioning="in_context"`` (w/o adaLN: c is concatenated to the noisy
action at the input and the blocks use plain pre-norm LayerNorm).

All networks act row-wise (no batch statistics), so row b's output depends only on row b.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _norm(x: torch.Tensor) -> torch.Tensor:
    """DiT's LayerNorm without affine parameters (adaLN supplies scale and shift), eps 1e-6."""
    return F.layer_norm(x, x.shape[-1:], eps=1e-6)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale_plus_one: torch.Tensor) -> torch.Tensor:
    """adaLN modulation ``x * (1 + scale) + shift``; takes ``1 + scale`` (precomputed once per condition)."""
    return torch.addcmul(shift, x, scale_plus_one)


class SinusoidalEmbedding(nn.Module):
    """Fixed sinusoidal embedding of a diffusion step: (B,) -> (B, dim) (an odd ``dim`` ends with a zero
    column, as DiT's ``timestep_embedding``)."""

    def __init__(self, dim: int = 16, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"freq_dim must be a positive integer, got {dim!r}")
        self.dim, half = dim, dim // 2
        self.register_buffer(
            "freqs", torch.exp(-math.log(max_period) * torch.arange(half) / max(half, 1)), persistent=False
        )

    def forward(self, i: torch.Tensor) -> torch.Tensor:
        args = i.to(self.freqs.dtype)[:, None] * self.freqs[None]
        emb = torch.cat((torch.sin(args), torch.cos(args)), dim=-1)
        if self.dim % 2:
            emb = torch.cat((emb, emb.new_zeros(emb.shape[0], 1)), dim=-1)
        return emb


class ConditionEmbedder(nn.Module):
    """c = MLP([sinusoidal(i), condition]): (B,), (B,C) -> (B, hidden). ``act_dim`` is C, the condition's width."""

    def __init__(self, act_dim: int, hidden_dim: int, freq_dim: int = 16) -> None:
        super().__init__()
        self.step_embed = SinusoidalEmbedding(freq_dim)
        self.mlp = nn.Sequential(
            nn.Linear(freq_dim + act_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )

    def forward(self, i: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat((self.step_embed(i).to(coarse.dtype), coarse), dim=-1))

    def all_steps(self, steps: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        """The conditions of every step for every row: steps (N,), coarse (B,C) -> (N, B, hidden)."""
        N, B = steps.shape[0], coarse.shape[0]
        step = self.step_embed(steps).to(coarse.dtype)[:, None].expand(N, B, -1)
        return self.mlp(torch.cat((step, coarse.expand(N, B, -1)), dim=-1))


class GatedMLP(nn.Module):
    """Linear_out(GELU(Linear_a(u)) * Linear_b(u)), width dim -> M*dim -> dim.

    ``Linear_a`` and ``Linear_b`` are the two halves of one ``fc_in`` (one matmul for both).
    """

    def __init__(self, dim: int, expansion: int = 2) -> None:
        super().__init__()
        self.fc_in = nn.Linear(dim, 2 * expansion * dim)  # [Linear_a; Linear_b]
        self.fc_out = nn.Linear(expansion * dim, dim)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        a, b = self.fc_in(u).chunk(2, dim=-1)
        return self.fc_out(F.gelu(a) * b)


class PlainMLP(nn.Module):
    """Linear_out(GELU(Linear_in(u))), width dim -> M*dim -> dim (the "w/o gated MLP" ablation)."""

    def __init__(self, dim: int, expansion: int = 2) -> None:
        super().__init__()
        self.fc_in = nn.Linear(dim, expansion * dim)
        self.fc_out = nn.Linear(expansion * dim, dim)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.fc_out(F.gelu(self.fc_in(u)))


def _make_mlp(mlp: str, dim: int, expansion: int) -> nn.Module:
    return GatedMLP(dim, expansion) if mlp == "gated" else PlainMLP(dim, expansion)


Modulation = tuple[torch.Tensor, ...]


class AdaLNBlock(nn.Module):
    """h + gate(c) * MLP(LN(h) * (1 + scale(c)) + shift(c)). h, c (B,H) -> (B,H)."""

    def __init__(self, hidden_dim: int, mlp: nn.Module) -> None:
        super().__init__()
        self.mlp = mlp
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 3 * hidden_dim))

    def modulate_params(self, c: torch.Tensor) -> Modulation:
        """``(shift, 1 + scale, gate)``, each (..., H), for conditions c (..., H)."""
        shift, scale, gate = self.modulation(c).chunk(3, dim=-1)
        return shift, 1.0 + scale, gate

    def forward(self, h: torch.Tensor, c: torch.Tensor, mod: Modulation | None = None) -> torch.Tensor:
        """``mod``: ``self.modulate_params(c)`` when already computed (the sampler batches it)."""
        shift, scale_plus_one, gate = self.modulate_params(c) if mod is None else mod
        return torch.addcmul(h, gate, self.mlp(modulate(_norm(h), shift, scale_plus_one)))


class PreNormBlock(nn.Module):
    """h + MLP(LN(h)) (in-context conditioning: c is already in h). h (B,H) -> (B,H)."""

    def __init__(self, hidden_dim: int, mlp: nn.Module) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden_dim)
        self.mlp = mlp

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.mlp(self.norm(h))


class AdaLNFinalLayer(nn.Module):
    """Linear(LN(h) * (1 + scale(c)) + shift(c)): (B,H), (B,H) -> (B,A)."""

    def __init__(self, hidden_dim: int, act_dim: int) -> None:
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 2 * hidden_dim))
        self.linear = nn.Linear(hidden_dim, act_dim)

    def modulate_params(self, c: torch.Tensor) -> Modulation:
        """``(shift, 1 + scale)``, each (..., H), for conditions c (..., H)."""
        shift, scale = self.modulation(c).chunk(2, dim=-1)
        return shift, 1.0 + scale

    def forward(self, h: torch.Tensor, c: torch.Tensor, mod: Modulation | None = None) -> torch.Tensor:
        shift, scale_plus_one = self.modulate_params(c) if mod is None else mod
        return self.linear(modulate(_norm(h), shift, scale_plus_one))


class NoiseApproximator(nn.Module):
    """eps_theta(a^i, i, coarse).

    Args:
        hidden_dim: width H of the residual stream.
        n_blocks: number of residual blocks.
        expansion: M, the MLP's expansion factor.
        mlp: ``"gated"`` (paper) or ``"plain"`` (ablation).
        conditioning: ``"adaln"`` (paper, adaLN-Zero) or ``"in_context"`` (ablation).
        freq_dim: size of the sinusoidal step embedding.
        cond_dim: width C of the condition (``None``: A, the coarse action alone).

    Shapes: ``forward(x (B,A), i (B,) long in 1..N, cond (B,C)) -> eps_hat (B,A)``.
    """

    def __init__(
        self,
        act_dim: int,
        hidden_dim: int = 64,
        n_blocks: int = 1,
        expansion: int = 2,
        mlp: str = "gated",
        conditioning: str = "adaln",
        freq_dim: int = 16,
        cond_dim: int | None = None,
    ) -> None:
        super().__init__()
        if mlp not in ("gated", "plain"):
            raise ValueError(f"mlp must be 'gated' or 'plain', got {mlp!r}")
        if conditioning not in ("adaln", "in_context"):
            raise ValueError(f"conditioning must be 'adaln' or 'in_context', got {conditioning!r}")
        self.mlp_type, self.conditioning = mlp, conditioning
        self.cond_embed = ConditionEmbedder(cond_dim or act_dim, hidden_dim, freq_dim)
        if conditioning == "adaln":
            self.x_embed = nn.Linear(act_dim, hidden_dim)
            self.blocks = nn.ModuleList(
                AdaLNBlock(hidden_dim, _make_mlp(mlp, hidden_dim, expansion)) for _ in range(n_blocks)
            )
            self.final = AdaLNFinalLayer(hidden_dim, act_dim)
        else:
            self.x_embed = nn.Linear(act_dim + hidden_dim, hidden_dim)
            self.blocks = nn.ModuleList(
                PreNormBlock(hidden_dim, _make_mlp(mlp, hidden_dim, expansion)) for _ in range(n_blocks)
            )
            self.final = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, act_dim))
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT init: xavier Linear, zero modulations and output (adaLN-Zero).

        Unlike DiT's timestep MLP (N(0, 0.02)), the condition MLP keeps xavier init: the coarse action
        it carries is the refiner's main input, and a 0.02-scale condition leaves the modulations
        nearly blind to it for thousands of steps (refined actions then follow the marginal action
        distribution instead of the coarse action).
        """
        gated_inputs = {id(m.fc_in) for m in self.modules() if isinstance(m, GatedMLP)}
        for module in self.modules():
            if isinstance(module, nn.Linear):
                # GatedMLP's fused [Linear_a; Linear_b]: xavier per half, as two separate layers
                for weight in module.weight.chunk(2) if id(module) in gated_inputs else [module.weight]:
                    nn.init.xavier_uniform_(weight)
                nn.init.zeros_(module.bias)
        zero = [self.final[-1]] if self.conditioning == "in_context" else [self.final.linear]
        if self.conditioning == "adaln":
            zero += [block.modulation[-1] for block in self.blocks] + [self.final.modulation[-1]]
        for lin in zero:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, i: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, self.cond_embed(i, cond))

    def modulations(self, c: torch.Tensor) -> list[Modulation]:
        """The adaLN modulations of every block and the final layer for conditions c (..., H).

        They depend on the condition only, so the sampler computes them once for all steps.
        """
        if self.conditioning != "adaln":
            return []
        return [block.modulate_params(c) for block in self.blocks] + [self.final.modulate_params(c)]

    def denoise(
        self, x: torch.Tensor, c: torch.Tensor, mods: list[Modulation] | None = None
    ) -> torch.Tensor:
        """eps_hat (B,A) from the noisy action x (B,A) and the embedded condition c (B,H).

        ``mods``: precomputed :meth:`modulations` of ``c`` (``None``: computed here).
        """
        if self.conditioning == "adaln":
            mods = mods or [None] * (len(self.blocks) + 1)
            h = self.x_embed(x)
            for block, mod in zip(self.blocks, mods):
                h = block(h, c, mod)
            return self.final(h, c, mods[-1])
        h = self.x_embed(torch.cat((x, c), dim=-1))
        for block in self.blocks:
            h = block(h)
        return self.final(h)
