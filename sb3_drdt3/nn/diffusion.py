"""Conditional DDPM that refines DT3's coarse action, with the gated-MLP noise approximator.

Noise approximator (paper Fig. 2, right): the condition c = MLP([step embedding of i, coarse
action]) drives DiT-style adaptive LayerNorm: for every residual block an MLP (SiLU, Linear) of c
gives (shift, scale, gate) and ``h = h + gate * MLP(LN(h) * (1 + scale) + shift)``, where MLP is the
gated MLP ``Linear_out(GELU(Linear_a(u)) * Linear_b(u))`` with expansion M. adaLN-Zero (DiT): the
modulations' last Linear and the output Linear start at zero, so at initialisation every block is
the identity and the predicted noise is exactly 0.

Ablations (paper Table "noise approximator"): ``mlp="plain"`` (w/o gated MLP: ``Linear(GELU(Linear(u)))``
of the same expansion) and ``conditioning="in_context"`` (w/o adaLN: c is concatenated to the noisy
action at the input and the blocks use plain pre-norm LayerNorm).

All networks act row-wise (no batch statistics), so row b's output depends only on row b.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


def vp_beta_schedule(n_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> torch.Tensor:
    """Discretised VP-SDE schedule: beta_i = 1 - exp(-beta_min/N - 0.5 (beta_max - beta_min)(2i - 1)/N^2).

    Returns (N,) float32 for i = 1..N (N=5: [0.196, 0.459, 0.636, 0.755, 0.835]).
    """
    i = torch.arange(1, n_steps + 1, dtype=torch.float64)
    alphas = torch.exp(-beta_min / n_steps - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n_steps**2)
    return (1.0 - alphas).float()


def _norm(x: torch.Tensor) -> torch.Tensor:
    """DiT's LayerNorm without affine parameters (adaLN supplies scale and shift), eps 1e-6."""
    return F.layer_norm(x, x.shape[-1:], eps=1e-6)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale_plus_one: torch.Tensor) -> torch.Tensor:
    """adaLN modulation ``x * (1 + scale) + shift``; takes ``1 + scale`` (precomputed once per condition)."""
    return torch.addcmul(shift, x, scale_plus_one)


class SinusoidalEmbedding(nn.Module):
    """Fixed sinusoidal embedding of a diffusion step: (B,) -> (B, dim)."""

    def __init__(self, dim: int = 16, max_period: float = 10000.0) -> None:
        super().__init__()
        half = dim // 2
        self.register_buffer(
            "freqs", torch.exp(-math.log(max_period) * torch.arange(half) / half), persistent=False
        )

    def forward(self, i: torch.Tensor) -> torch.Tensor:
        args = i.to(self.freqs.dtype)[:, None] * self.freqs[None]
        return torch.cat((torch.sin(args), torch.cos(args)), dim=-1)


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
        """The conditions of every step for every row: steps (N,), coarse (B,A) -> (N, B, hidden)."""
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
        mlp: ``"gated"`` (paper) or ``"plain"`` (ablation); aliases ``"gated_mlp"`` / ``"mlp"``.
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
        mlp = {"gated_mlp": "gated", "mlp": "plain"}.get(mlp, mlp)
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


class GatedMLPNoiseApproximator(NoiseApproximator):
    """The paper's noise approximator: gated MLP blocks (``conditioning`` picks adaLN / in-context)."""

    def __init__(
        self,
        act_dim: int,
        hidden_dim: int = 64,
        n_blocks: int = 1,
        expansion: int = 2,
        conditioning: str = "adaln",
        freq_dim: int = 16,
    ) -> None:
        super().__init__(act_dim, hidden_dim, n_blocks, expansion, "gated", conditioning, freq_dim)


class MLPNoiseApproximator(NoiseApproximator):
    """The "w/o gated MLP" ablation: plain GELU MLP blocks (``conditioning`` picks adaLN / in-context)."""

    def __init__(
        self,
        act_dim: int,
        hidden_dim: int = 64,
        n_blocks: int = 1,
        expansion: int = 2,
        conditioning: str = "adaln",
        freq_dim: int = 16,
    ) -> None:
        super().__init__(act_dim, hidden_dim, n_blocks, expansion, "plain", conditioning, freq_dim)


class DiffusionRefiner(nn.Module):
    """Conditional DDPM over normalised actions in [-1, 1], conditioned on DT3's coarse action.

    Args:
        act_dim: action size A.
        n_steps: diffusion steps N (paper: 5), VP schedule from ``beta_min``/``beta_max``.
        clip_denoised: clamp the predicted a^0 to [-1, 1] at every reverse step (Diffusion-QL).
        approximator_kwargs / **kwargs: merged and passed to :class:`NoiseApproximator`
            (``hidden_dim``, ``n_blocks``, ``expansion``, ``mlp``, ``conditioning``, ``freq_dim``).

    Reverse steps use the DDPM posterior q(a^{i-1} | a^i, a^0_hat) with its standard deviation
    (as DDPM / Diffusion-QL; the paper's Algorithm 2 writes ``beta_i * eps``), and no noise at i = 1.
    """

    def __init__(
        self,
        act_dim: int,
        n_steps: int = 5,
        beta_min: float = 0.1,
        beta_max: float = 10.0,
        clip_denoised: bool = True,
        approximator_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__()
        self.act_dim, self.n_steps, self.clip_denoised = act_dim, n_steps, clip_denoised
        self.model = NoiseApproximator(act_dim, **{**(approximator_kwargs or {}), **kwargs})

        betas = vp_beta_schedule(n_steps, beta_min, beta_max).double()
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = torch.cat((torch.ones(1, dtype=abar.dtype), abar[:-1]))
        buffers = {
            "betas": betas,
            "alphas": alphas,
            "alphas_cumprod": abar,
            "alphas_cumprod_prev": abar_prev,
            "sqrt_alphas_cumprod": abar.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - abar).sqrt(),
            "sqrt_recip_alphas_cumprod": abar.rsqrt(),
            "sqrt_recipm1_alphas_cumprod": (1.0 / abar - 1.0).sqrt(),
            "posterior_variance": betas * (1.0 - abar_prev) / (1.0 - abar),
            "posterior_mean_coef1": betas * abar_prev.sqrt() / (1.0 - abar),
            "posterior_mean_coef2": (1.0 - abar_prev) * alphas.sqrt() / (1.0 - abar),
        }
        buffers["posterior_std"] = buffers["posterior_variance"].sqrt()
        for name, value in buffers.items():
            self.register_buffer(name, value.float())
        self.register_buffer("steps", torch.arange(1, n_steps + 1), persistent=False)
        # The reverse chain's per-step constants as Python floats: a scalar op instead of an index op.
        # (They follow from the constructor's arguments, as the buffers above do.)
        self._reverse_coefs = [
            tuple(float(buffers[name][idx]) for name in (
                "sqrt_recip_alphas_cumprod", "sqrt_recipm1_alphas_cumprod",
                "posterior_mean_coef1", "posterior_mean_coef2", "posterior_std"))
            for idx in range(n_steps)
        ]

    def q_sample(self, a0: torch.Tensor, i: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """a^i = sqrt(abar_i) a^0 + sqrt(1 - abar_i) eps. a0, noise (B,A); i (B,) in 1..N."""
        idx = i - 1
        return (
            self.sqrt_alphas_cumprod[idx, None] * a0 + self.sqrt_one_minus_alphas_cumprod[idx, None] * noise
        )

    def loss(
        self,
        actions: torch.Tensor,
        coarse: torch.Tensor,
        noise: torch.Tensor | None = None,
        i: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """mean ||eps - eps_theta(a^i, i, coarse)||^2 with i ~ U{1..N}, eps ~ N(0, I).

        actions (B,A) in [-1, 1], coarse (B,C) the condition (see :meth:`sample`) -> scalar.
        Gradients flow into ``coarse`` (not detached).
        """
        if noise is None:
            noise = torch.randn_like(actions)
        if i is None:
            i = torch.randint(1, self.n_steps + 1, (actions.shape[0],), device=actions.device)
        # (.float(): under bf16 autocast the network runs in bf16, the loss stays fp32)
        return F.mse_loss(self.model(self.q_sample(actions, i, noise), i, coarse).float(), noise)

    def sample(
        self,
        coarse: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Reverse chain a^N -> a^0 conditioned on ``coarse`` (B,C); returns a^0 (B,A) in [-1, 1].

        ``coarse`` is the refiner's condition: the coarse action (C = A), or the coarse action
        followed by extra features (``cond_dim`` of the approximator; see ``SeqPolicy.refiner_condition``).

        ``deterministic=True`` follows the chain's mean path: a^N = 0 and no noise at any step, so
        the output is a fixed function of ``coarse`` (reproducible, independent of the batch).
        ``noise`` (N,B,A): the standard-normal draws of a stochastic chain, given instead of drawn
        (``noise[0]`` starts the chain, ``noise[idx]`` is added after reverse step idx; all zeros
        gives the deterministic mean path). It makes the sampler a pure function (ONNX export).
        """
        N = self.n_steps
        if noise is not None and (deterministic or generator is not None):
            raise ValueError("noise= replaces the random draws: pass it with deterministic=False and no generator.")
        shape = (coarse.shape[0], self.act_dim)  # (B, A): the condition may be wider than an action
        if noise is not None and tuple(noise.shape) != (N, *shape):
            raise ValueError(f"noise must have shape (N, B, A) = {(N, *shape)}, got {tuple(noise.shape)}.")
        # The condition of every step, and its adaLN modulations, in one batched call each:
        # (N, B, H) -> N tensors (B, H), one per step.
        c_all = self.model.cond_embed.all_steps(self.steps, coarse)
        c_per_step = c_all.unbind(0)
        # per_layer[layer][part][idx]: a layer's (shift, 1 + scale[, gate]) at step idx (empty without adaLN)
        per_layer = [[t.unbind(0) for t in mod] for mod in self.model.modulations(c_all)]
        if deterministic:
            a = coarse.new_zeros(shape)
        else:
            # z[0] starts the chain; z[idx] (idx = 1..N-1) is added after reverse step idx.
            if noise is None:
                noise = torch.randn((N, *shape), generator=generator, device=coarse.device, dtype=coarse.dtype)
            z = noise
            a = z[0]
        for idx in reversed(range(N)):
            recip, recipm1, coef1, coef2, std = self._reverse_coefs[idx]
            mods = [tuple(part[idx] for part in mod) for mod in per_layer] or None
            eps = self.model.denoise(a, c_per_step[idx], mods)
            a0 = torch.add(a, eps, alpha=-recipm1 / recip).mul_(recip)  # sqrt(1/abar) a - sqrt(1/abar - 1) eps
            if self.clip_denoised:
                a0 = a0.clamp_(-1.0, 1.0)
            a = torch.add(a0.mul_(coef1), a, alpha=coef2)  # posterior mean
            if idx > 0 and not deterministic:
                a = a.add_(z[idx], alpha=std)
        return a.clamp(-1.0, 1.0)
