"""Conditional DDPM that refines DT3's coarse action (the diffusion process: schedule, loss, sampler).

The network it trains, the noise approximator, lives in :mod:`sb3_drdt3.nn.noise_approximator`.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# (AdaLNBlock, GatedMLP, PlainMLP, PreNormBlock re-exported for code that reads them from this module)
from .noise_approximator import AdaLNBlock, GatedMLP, NoiseApproximator, PlainMLP, PreNormBlock  # noqa: F401


def vp_beta_schedule(n_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> torch.Tensor:
    """Discretised VP-SDE schedule: beta_i = 1 - exp(-beta_min/N - 0.5 (beta_max - beta_min)(2i - 1)/N^2).

    Returns (N,) float32 for i = 1..N (N=5: [0.196, 0.459, 0.636, 0.755, 0.835]).
    """
    i = torch.arange(1, n_steps + 1, dtype=torch.float64)
    alphas = torch.exp(-beta_min / n_steps - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n_steps**2)
    return (1.0 - alphas).float()


class DiffusionRefiner(nn.Module):
    """Conditional DDPM over normalised actions in [-1, 1], conditioned on DT3's coarse action.

    Args:
        act_dim: action size A.
        n_steps: diffusion steps N (paper: 5), VP schedule from ``beta_min``/``beta_max``.
        clip_denoised: clamp the predicted a^0 to [-1, 1] at every reverse step (Diffusion-QL).
        approximator_kwargs / **kwargs: merged and passed to :class:`NoiseApproximator`
            (``hidden_dim``, ``n_blocks``, ``expansion``, ``mlp``, ``conditioning``, ``freq_dim``,
            ``cond_dim``).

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
                # (generator=None spelled out picks randn's generator overload, which dynamo cannot trace with a
                # symbolic batch size: a compiled policy acting for a second number of envs would fail)
                draw = {} if generator is None else {"generator": generator}
                noise = torch.randn((N, *shape), device=coarse.device, dtype=coarse.dtype, **draw)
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
