"""TTT-Linear: a sequence layer whose hidden state is a linear model trained at test time.

Follows the official PyTorch layer of Sun et al. (2024), "Learning to (Learn at Test Time)":
per head, the hidden state is ``(W, b)`` of an inner model ``f``; every token takes one step of
gradient descent on a self-supervised reconstruction loss, and the layer outputs ``f`` applied to
the query view of the token with the updated state.

Inner models (``inner=``):

* ``"ln_residual"`` (official layer): ``f(x) = x + LN(x W + b)`` with a per-head learnable LN.
  Loss ``0.5 * ||LN(K W + b) - (V - K)||^2``, output ``Z = Q + LN(Q W + b)``.
* ``"wx"`` (the paper's ``f(x) = W x``): ``f(x) = x W + b``. Loss ``0.5 * ||K W + b - V||^2``,
  output ``Z = Q W + b``. The bias is kept (initialised at zero, so at initialisation this *is*
  ``x W``) to mirror the official layer's state ``(W, b)``.

The factor 0.5 matches the official layer (its gradient is ``prediction - target``); any other
constant is absorbed into the learnable inner learning rate.

Mini-batch TTT: the sequence is cut into chunks of ``mini_batch_size`` tokens. Inside a chunk every
gradient is taken at the chunk's starting state ``(W0, b0)``; token ``i`` sees the accumulated
updates of tokens ``j <= i`` of its chunk; the state reached at the end of a chunk starts the next
one. As in the official layer, token ``i``'s accumulated update is scaled by ``1 / (i + 1)`` (plus
a learnable per-position offset, clamped at 0), i.e. it uses the running mean of the gradients.

Deviations from the official layer (all deliberate):

* no rotary embedding on Q/K and no causal convolution (contexts here are 18 tokens long and the
  model already has learnt timestep embeddings);
* padding: ``mask`` marks real tokens. Padded tokens get a zero inner learning rate (they never
  update the state), and the in-chunk index used for the ``1 / (i + 1)`` scaling counts *real*
  tokens only;
* chunks are aligned to the *end* of the sequence (the remainder chunk, if any, comes first, padded
  internally on the left with masked tokens), so that left padding never moves a chunk boundary.
  Together with the two points above, outputs at real positions are independent of any left
  padding. For the default DT3 context (18 tokens, one chunk) this is the official layer's dual
  form (without its rotary embedding and convolution, above).

Two computations of the same function are provided: ``form="dual"`` (matmuls only, the one to train
with) and ``form="primal"`` (loops over tokens and materialises ``W`` per token; for checking).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_LN_EPS = 1e-6


def _layer_norm_l2_grad(
    z: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """Gradient of ``0.5 * ||LN(z) - target||^2`` w.r.t. ``z`` (per token, closed form).

    With z_hat = (z - mean) / std and g = dloss/dz_hat = (weight * z_hat + bias - target) * weight:
    dloss/dz = (g - mean(g) - z_hat * mean(g * z_hat)) / std.  z, target (B,H,C,d); weight/bias (H,1,d).
    """
    zc = z - z.mean(dim=-1, keepdim=True)
    rstd = torch.rsqrt(zc.square().mean(dim=-1, keepdim=True) + _LN_EPS)  # (torch.var is slow on CPU)
    z_hat = zc * rstd
    g = torch.addcmul(bias - target, weight, z_hat) * weight
    # fold the per-token (...,1) factors first: fewer full-size ops on this hot path
    m1 = g.mean(dim=-1, keepdim=True) * rstd
    m2 = (g * z_hat).mean(dim=-1, keepdim=True) * rstd
    return torch.addcmul(-m1, g, rstd) - z_hat * m2


def _apply_state(x: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """x @ W per head. x (B,H,C,d); W (H,d,d) shared by the batch, or (B,H,d,d)."""
    if W.dim() == 4 or not (torch.is_grad_enabled() and W.requires_grad):
        return x @ W  # (broadcasting matmul: one cheap call when no gradient is needed)
    # einsum, not broadcasting matmul: the latter's backward materialises a (B,H,d,d) gradient
    return torch.einsum("bhcd,hde->bhce", x, W)


class TTTLinear(nn.Module):
    """Multi-head TTT-Linear layer.

    Args:
        d_model: model width D.
        n_heads: number of heads H (head_dim d = D / H).
        mini_batch_size: TTT mini-batch (chunk) size C.
        inner: ``"ln_residual"`` (official) or ``"wx"`` (paper's linear ``f``); see module docstring.
        base_lr: scale of the learnable inner learning rate
            ``eta = base_lr * sigmoid(x theta_lr + b_lr) / d`` (per token, per head).

    Shapes: ``forward(x (B,L,D), mask (B,L) bool | None, form) -> (B,L,D)``.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        mini_batch_size: int = 18,
        inner: str = "ln_residual",
        base_lr: float = 1.0,
    ) -> None:
        super().__init__()
        if d_model % n_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by n_heads={n_heads}")
        if inner not in ("ln_residual", "wx"):
            raise ValueError(f"inner must be 'ln_residual' or 'wx', got {inner!r}")
        if mini_batch_size < 1:
            raise ValueError("mini_batch_size must be >= 1")
        self.d_model = d_model
        self.n_heads = n_heads
        self.head_dim = d_model // n_heads
        self.mini_batch_size = mini_batch_size
        self.inner = inner
        self.base_lr = base_lr

        self.qkv_proj = nn.Linear(d_model, 3 * d_model, bias=False)  # theta_Q, theta_K, theta_V fused
        self.o_proj = nn.Linear(d_model, d_model, bias=False)

        # Initial inner state (W0, b0), one per head.
        self.W0 = nn.Parameter(torch.empty(n_heads, self.head_dim, self.head_dim))
        self.b0 = nn.Parameter(torch.zeros(n_heads, 1, self.head_dim))
        # Learnable inner learning-rate gate: eta_lr = base_lr * sigmoid(x @ theta_lr + b_lr) / d.
        self.lr_weight = nn.Parameter(torch.empty(n_heads, d_model))
        self.lr_bias = nn.Parameter(torch.zeros(n_heads))
        # Per-position scaling of the accumulated update: 1 / (i + 1) + learnable offset.
        self.learnable_token_idx = nn.Parameter(torch.zeros(mini_batch_size))
        future = torch.ones(mini_batch_size, mini_batch_size, dtype=torch.bool).triu(diagonal=1)
        self.register_buffer("future", future, persistent=False)  # (C,C): True where j > i
        if inner == "ln_residual":
            self.ttt_norm_weight = nn.Parameter(torch.ones(n_heads, 1, self.head_dim))
            self.ttt_norm_bias = nn.Parameter(torch.zeros(n_heads, 1, self.head_dim))
        self.post_norm = nn.LayerNorm(d_model, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.qkv_proj.weight, std=0.02)
        nn.init.normal_(self.o_proj.weight, std=0.02)
        nn.init.normal_(self.W0, std=0.02)
        nn.init.zeros_(self.b0)
        nn.init.normal_(self.lr_weight, std=0.02)
        nn.init.zeros_(self.lr_bias)
        nn.init.zeros_(self.learnable_token_idx)

    # ------------------------------------------------------------------ inputs of the inner loop
    def _inner_inputs(
        self, x: torch.Tensor, mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Chunked views of the inner-loop inputs.

        Returns q, k, v (B,H,n,C,d), lr (B,H,n,C) = per-token inner lr (0 at padded tokens) and
        token_scale (B,1,n,C) = clamp(1/c + offset[c-1], 0) where c counts the chunk's real tokens
        up to and including this one. The sequence is left-padded internally to n*C tokens.
        """
        B, L, _ = x.shape
        H, d, C = self.n_heads, self.head_dim, self.mini_batch_size
        n = -(-L // C)
        pad = n * C - L

        real = torch.ones(B, L, dtype=torch.bool, device=x.device) if mask is None else mask.bool()
        lr = torch.sigmoid(F.linear(x, self.lr_weight, self.lr_bias)).transpose(1, 2)  # (B,H,L)
        lr = torch.where(real[:, None, :], lr * (self.base_lr / d), 0.0)

        q, k, v = self.qkv_proj(x).view(B, L, 3, H, d).permute(2, 0, 3, 1, 4)  # 3 x (B,H,L,d)
        if pad:
            q, k, v = (F.pad(t, (0, 0, pad, 0)) for t in (q, k, v))
            lr = F.pad(lr, (pad, 0))
            real = F.pad(real, (pad, 0), value=False)
        q, k, v = (t.reshape(B, H, n, C, d) for t in (q, k, v))
        lr = lr.reshape(B, H, n, C)

        count = real.view(B, 1, n, C).cumsum(dim=-1).clamp_min(1)  # real tokens so far in the chunk
        token_scale = (1.0 / count.to(x.dtype) + self.learnable_token_idx[count - 1]).clamp_min(0.0)
        # Under bf16 autocast the projections come out in bf16: the inner loop then runs in bf16 too, with
        # its parameters cast once (mixed bf16/fp32 elementwise ops take torch's slow path on CPU).
        dtype = q.dtype
        return q, k, v, lr.to(dtype), token_scale.to(dtype)

    def _grad_wrt_z(self, z: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """dloss/dz for the pre-activation ``z = k W + b`` of the inner model. All (B,H,C,d)."""
        if self.inner == "ln_residual":
            return _layer_norm_l2_grad(z, v - k, self.ttt_norm_weight.to(z.dtype), self.ttt_norm_bias.to(z.dtype))
        return z - v

    def _readout(self, q: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Inner model output f(q) from its pre-activation ``z = q W + b``."""
        if self.inner == "ln_residual":
            weight, bias = self.ttt_norm_weight.to(q.dtype), self.ttt_norm_bias.to(q.dtype)
            return torch.addcmul(q + bias, weight, F.layer_norm(z, z.shape[-1:], eps=_LN_EPS).to(q.dtype))
        return z

    # ------------------------------------------------------------------ the two forms
    def _dual(self, q, k, v, lr, token_scale) -> torch.Tensor:
        """Mini-batch dual form: per chunk only matmuls. Returns f outputs (B,H,n,C,d)."""
        n = q.shape[2]
        W, b = self.W0.to(q.dtype), self.b0.to(q.dtype)  # broadcast over the batch until the first update
        outs = []
        # unbind (not indexing): its backward is one stack, not zero-filled buffers per chunk
        for c, (qc, kc, vc, lr_c, scale_c) in enumerate(
            zip(*(t.unbind(2) for t in (q, k, v, lr, token_scale)))
        ):
            grad = self._grad_wrt_z(_apply_state(kc, W) + b, kc, vc)  # (B,H,C,d), at the chunk's start
            # eta[i, j] = token_scale_i * lr_j for j <= i, else 0.  (B,H,C,C)
            eta = (scale_c[..., :, None] * lr_c[..., None, :]).masked_fill(self.future, 0.0)
            # z_i = q_i W_i + b_i with W_i = W - sum_j eta_ij k_j^T g_j, b_i = b - sum_j eta_ij g_j
            z = _apply_state(qc, W) + b - (eta * (qc @ kc.transpose(-1, -2) + 1.0)) @ grad
            outs.append(self._readout(qc, z))
            if c + 1 < n:
                eta_last = eta[..., -1, :, None]  # (B,H,C,1)
                W = W - (eta_last * kc).transpose(-1, -2) @ grad
                b = b - (eta_last * grad).sum(dim=-2, keepdim=True)
        return outs[0].unsqueeze(2) if n == 1 else torch.stack(outs, dim=2)

    def _primal(self, q, k, v, lr, token_scale) -> torch.Tensor:
        """Primal form: loops over tokens, materialising (W_i, b_i). Returns (B,H,n,C,d)."""
        B, H, n, C, d = q.shape
        W = self.W0.expand(B, H, d, d)
        b = self.b0.expand(B, H, 1, d)
        outs = []
        for c in range(n):
            grad_W_sum = torch.zeros_like(W)
            grad_b_sum = torch.zeros_like(b)
            W_i, b_i = W, b
            for i in range(C):
                ki, vi, qi = k[:, :, c, i : i + 1], v[:, :, c, i : i + 1], q[:, :, c, i : i + 1]  # (B,H,1,d)
                g = self._grad_wrt_z(ki @ W + b, ki, vi)  # gradient at the chunk's starting state
                lr_i = lr[:, :, c, i, None, None]
                grad_W_sum = grad_W_sum + lr_i * (ki.transpose(-1, -2) @ g)
                grad_b_sum = grad_b_sum + lr_i * g
                scale = token_scale[:, :, c, i, None, None]
                W_i = W - scale * grad_W_sum
                b_i = b - scale * grad_b_sum
                outs.append(self._readout(qi, qi @ W_i + b_i))
            W, b = W_i, b_i
        return torch.cat(outs, dim=2).view(B, H, n, C, d)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, form: str = "dual") -> torch.Tensor:
        """x (B,L,D), mask (B,L) bool (True = real token) -> (B,L,D)."""
        B, L, D = x.shape
        inputs = self._inner_inputs(x, mask)
        if form == "dual":
            z = self._dual(*inputs)
        elif form == "primal":
            z = self._primal(*inputs)
        else:
            raise ValueError(f"form must be 'dual' or 'primal', got {form!r}")
        n, C = z.shape[2], z.shape[3]
        z = z.reshape(B, self.n_heads, n * C, self.head_dim)[:, :, n * C - L :]
        z = z.transpose(1, 2).reshape(B, L, D)
        return self.o_proj(self.post_norm(z))

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, n_heads={self.n_heads}, mini_batch_size={self.mini_batch_size}, "
            f"inner={self.inner!r}, base_lr={self.base_lr}"
        )
