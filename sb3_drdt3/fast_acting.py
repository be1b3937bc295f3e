"""An inference-only fast path of one acting step, for eager (uncompiled) ``predict``.

At acting size (batch = n_envs, often 1) a step costs per-op overhead, not arithmetic: every
``nn.Module`` call, ``F.linear`` (a transpose plus ``addmm``) and Python-level tensor bookkeeping
adds microseconds to ops that compute for less than that. :class:`FastActor` computes the same
function as :meth:`sb3_drdt3.policies.SeqPolicy.act` (which stays the reference, and the path that
``policy.compile()`` and the ONNX export trace) with

* functional ops on weights prepared once per parameter version (pre-transposed for ``addmm``;
  the three token embeddings fused into one block-diagonal matmul; the adaLN modulations of all
  refiner layers in one matmul, ``1 + scale`` folded into the bias; the refiner's step embedding
  through the condition MLP's first layer precomputed; TTT's ``k W0 + b0``, ``q W0 + b0`` and the
  affine part of its inner gradient as extra columns of one input matmul, since its Q/K/V
  projections are linear; each reverse step's ``sqrt(1/abar - 1)`` folded into the refiner's final
  layer; for one env, adaLN's modulation applied as LayerNorm's own affine);
* the masks (attention, TTT's inner learning-rate mask and token scales) prepared once per
  pattern of window lengths;
* the input preprocessing in numpy (the same float32 arithmetic as the torch path).

It covers the default architectures (``sequence_model`` ``"attention_ttt"`` with one TTT chunk over
the whole context, with or without ``block_mlp``, or ``"gpt"``; the adaLN noise approximator, gated or plain MLP). Anything else,
training mode, autocast or a compiled policy is left to ``act`` (:func:`supported`). The results
match ``act`` to float rounding (``tests/test_fast_acting.py``), including the stochastic sampler's
draws: the same ``torch.randn`` call in the same order.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F

from sb3_drdt3.context import window_mask
from sb3_drdt3.nn.blocks import AttentionTTTBlock, GPTBlock
from sb3_drdt3.nn.noise_approximator import GatedMLP

_MAX_MASKS = 16  # mask sets kept per parameter version (one per distinct pattern of window lengths)


def supported(policy: Any) -> bool:
    """Whether :class:`FastActor` computes ``policy.act`` (else ``predict`` calls ``act``)."""
    dt3 = policy.dt3
    if policy.sequence_model == "attention_ttt":
        if any(block.ttt.mini_batch_size != 3 * policy.context_len for block in dt3.blocks):
            return False  # (several TTT chunks: the module path)
    elif policy.sequence_model != "gpt":
        return False
    refiner = policy.refiner
    return refiner is None or refiner.model.conditioning == "adaln"


_ACTORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def fast_actor(policy: Any) -> FastActor | None:
    """The policy's :class:`FastActor`, or ``None`` where ``predict`` must call ``act``: training mode,
    a compiled policy (``policy.compile()``), autocast on, or an architecture outside :func:`supported`."""
    if policy.training or getattr(policy, "_compiled_call_impl", None) is not None:
        return None
    if th.is_autocast_enabled("cpu") or th.is_autocast_enabled("cuda"):
        return None
    actor = _ACTORS.get(policy)
    if actor is None:
        if not supported(policy) or any(p.is_inference() for p in policy.parameters()):
            return None  # (inference tensors have no version counter to notice updates by)
        actor = _ACTORS[policy] = FastActor(policy)
    return actor


def forget_fast_actor(policy: Any) -> None:
    """Drop ``policy``'s :class:`FastActor` (its prepared weights): the next eager ``predict`` prepares them
    again from the parameters. The policy's own optimizer calls this after every step (a step post-hook),
    since an in-place update that moves no version counter (the fused AdamW step on CPU, writes through
    ``.data``) is invisible to the actor's own check."""
    _ACTORS.pop(policy, None)


def _t(linear: th.nn.Linear) -> th.Tensor:
    """A Linear's weight ``(out, in)`` as a contiguous ``(in, out)`` matrix for ``addmm``."""
    return linear.weight.detach().t().contiguous()


def _ln(norm: th.nn.LayerNorm) -> tuple:
    """A LayerNorm as ``F.layer_norm``'s arguments after the input."""
    return norm.normalized_shape, norm.weight.detach(), norm.bias.detach(), norm.eps


class FastActor:
    """Acts for a :class:`~sb3_drdt3.policies.SeqPolicy` from its numpy context; see the module docstring.

    Call it under ``torch.inference_mode()``. Prepared weights are rebuilt whenever a parameter or
    buffer of the policy moves its version counter or is replaced (``load_state_dict``, ``set_statistics``,
    ``.to``, most in-place updates), and after every step of the policy's own optimizer (the fused AdamW
    step moves no version counter: :func:`forget_fast_actor`). A parameter updated by other means that
    move no version counter (another fused optimizer, ``p.data`` writes) needs ``forget_fast_actor(policy)``.
    """

    def __init__(self, policy: Any) -> None:
        self._policy = weakref.ref(policy)  # (a weak reference: the actors are kept per policy in a weak mapping)
        self._key: tuple | None = None
        self._masks: dict[bytes, tuple] = {}

    # ------------------------------------------------------------------ prepared weights
    def _version_key(self) -> tuple | None:
        """Where and at which version the policy's tensors are now; None when its structure changed.

        Read through the modules' own slots (not a list of the tensors kept from the preparation), so a
        parameter or buffer replaced by another tensor (``load_state_dict(..., assign=True)``) counts as
        a change; a replaced submodule makes the key None. (Dict lookups: far cheaper than walking
        ``policy.parameters()`` at every step.)
        """
        if not all(modules.get(name) is child for modules, name, child in self._children):
            return None
        try:
            return tuple((t.data_ptr(), t._version) for t in [slots[name] for slots, name in self._slots])
        except (KeyError, AttributeError):  # a tensor deleted or set to None
            return None

    def _index(self, policy: Any) -> None:
        """Record the slots that hold the policy's tensors and submodules (for :meth:`_version_key`)."""
        self._slots, self._children = [], []
        for module in policy.modules():
            for slots in (module._parameters, module._buffers):
                self._slots += [(slots, name) for name, t in slots.items() if t is not None]
            self._children += [(module._modules, name, child) for name, child in module._modules.items()]

    def _prepare(self) -> None:
        policy = self._policy()
        self._index(policy)
        self._key = self._version_key()
        self._masks = {}
        dt3 = policy.dt3
        D = dt3.embed_dim
        # [rtg | state | action] (F = 1 + obs_dim + act_dim) -> the three tokens of a step (3D), block-diagonal.
        self.embed_w = th.block_diag(_t(dt3.embed_return), _t(dt3.embed_state), _t(dt3.embed_action))
        self.embed_b = th.cat((dt3.embed_return.bias, dt3.embed_state.bias, dt3.embed_action.bias)).detach()
        self.timestep_table = dt3.embed_timestep.weight.detach()
        self.embed_ln, self.ln_f = _ln(dt3.embed_ln), _ln(dt3.ln_f)
        self.head_w, self.head_b = _t(dt3.action_head), dt3.action_head.bias.detach()
        self.blocks = [self._prepare_block(block) for block in dt3.blocks]
        self.obs_mean = policy.obs_mean.detach().cpu().numpy()
        self.obs_std = policy.obs_std.detach().cpu().numpy()
        self.dim = D
        if policy.refiner is not None:
            self._prepare_refiner(policy.refiner)

    @staticmethod
    def _prepare_attention(attn: Any) -> dict:
        return {"qkv_w": _t(attn.c_attn), "qkv_b": attn.c_attn.bias.detach(), "proj_w": _t(attn.c_proj),
                "proj_b": attn.c_proj.bias.detach(), "heads": attn.n_heads}

    @staticmethod
    def _prepare_mlp(mlp: Any) -> dict:
        return {"fc_w": _t(mlp.c_fc), "fc_b": mlp.c_fc.bias.detach(), "proj_w": _t(mlp.c_proj),
                "proj_b": mlp.c_proj.bias.detach()}

    def _prepare_block(self, block: Any) -> dict:
        if isinstance(block, GPTBlock):
            return {"kind": "gpt", "attn": self._prepare_attention(block.attn), "ln_1": _ln(block.ln_1),
                    "ln_2": _ln(block.ln_2), "mlp": self._prepare_mlp(block.mlp)}
        assert isinstance(block, AttentionTTTBlock)
        ttt = block.ttt
        D, H, d = ttt.d_model, ttt.n_heads, ttt.head_dim
        assert ttt.qkv_proj.bias is None  # (the folds below need theta_Q/K/V linear)
        # One matmul gives every per-token input of the inner loop: theta_Q/K/V are linear (no bias), so
        # k W0 + b0 = x (theta_K W0) + b0 (and the same for q), and the affine pieces of the loss's
        # gradient fold into the columns too (see _ttt).
        Wq, Wk, Wv = (w.detach().t().reshape(D, H, d) for w in ttt.qkv_proj.weight.chunk(3, dim=0))  # (in, H, d)
        W0, b0 = ttt.W0.detach(), ttt.b0.detach().reshape(H, d)
        zk, zq = th.einsum("ihd,hde->ihe", Wk, W0), th.einsum("ihd,hde->ihe", Wq, W0)
        zeros = th.zeros(H, d, dtype=b0.dtype, device=b0.device)
        if ttt.inner == "ln_residual":
            w, b = ttt.ttt_norm_weight.detach().reshape(H, d), ttt.ttt_norm_bias.detach().reshape(H, d)
            # [q | k | w (b - (v - k)) | k W0 + b0 | q W0 + b0 | q + b]
            blocks = [(Wq, zeros), (Wk, zeros), (-(Wv - Wk) * w, w * b), (zk, b0), (zq, b0), (Wq, b)]
        else:
            blocks = [(Wq, zeros), (Wk, zeros), (zk - Wv, b0), (zq, b0)]  # [q | k | k W0 + b0 - v | q W0 + b0]
        prepared = {
            "kind": "ttt", "attn": self._prepare_attention(block.attn), "ln_1": _ln(block.ln_1), "ln_2": _ln(block.ln_2),
            "lr_w": ttt.lr_weight.detach().t().contiguous(), "lr_b": ttt.lr_bias.detach(),
            "in_w": th.cat([m.reshape(D, D) for m, _ in blocks], dim=1).contiguous(),
            "in_b": th.cat([v.reshape(D) for _, v in blocks]), "n_in": len(blocks),
            "o_w": _t(ttt.o_proj), "post_norm": _ln(ttt.post_norm),
            "heads": H, "token_idx": ttt.learnable_token_idx.detach(), "lr_scale": ttt.base_lr / ttt.head_dim,
            "ln_residual": ttt.inner == "ln_residual",
            "mlp": None if block.mlp is None else self._prepare_mlp(block.mlp),
            "ln_3": None if block.ln_3 is None else _ln(block.ln_3),
        }
        if ttt.inner == "ln_residual":
            prepared["norm_w"], prepared["norm_w2"] = ttt.ttt_norm_weight.detach(), ttt.ttt_norm_weight.detach().square()
        return prepared

    def _prepare_refiner(self, refiner: Any) -> None:
        model = refiner.model
        embed = model.cond_embed
        first, second = embed.mlp[0], embed.mlp[2]
        freq = embed.step_embed.dim  # (an odd dim has a zero column after its sin/cos pairs)
        steps = embed.step_embed(refiner.steps).to(first.weight.dtype)  # (N, freq)
        # c = Linear2(SiLU(Linear1([step, cond]))): the step's share of Linear1 is a constant (N, 1, H)
        self.cond_step = th.addmm(first.bias, steps, first.weight[:, :freq].t()).detach()[:, None]
        self.cond_w = first.weight[:, freq:].detach().t().contiguous()
        self.cond2_w, self.cond2_b = _t(second), second.bias.detach()
        # Every adaLN modulation reads SiLU(c): one matmul for all, (1 + scale) folded into the bias.
        mods, parts = [], []
        for layer, n_parts in [*((b.modulation[-1], 3) for b in model.blocks), (model.final.modulation[-1], 2)]:
            bias = layer.bias.detach().clone()
            H = bias.shape[0] // n_parts
            bias[H : 2 * H] += 1.0  # (shift, scale, gate): scale -> 1 + scale
            mods.append((_t(layer), bias))
            parts.append(n_parts)
        self.mod_w = th.cat([w for w, _ in mods], dim=1)
        self.mod_b = th.cat([b for _, b in mods])
        self.mod_parts = sum(parts)
        self.x_w, self.x_b = _t(model.x_embed), model.x_embed.bias.detach()
        self.ref_blocks = [
            (isinstance(b.mlp, GatedMLP), _t(b.mlp.fc_in), b.mlp.fc_in.bias.detach(), _t(b.mlp.fc_out),
             b.mlp.fc_out.bias.detach()) for b in model.blocks
        ]
        # The reverse step's sqrt(1/abar - 1) eps, folded into the final layer per step: -sqrt(1/abar - 1) (y W + b).
        final_w, final_b = _t(model.final.linear), model.final.linear.bias.detach()
        self.final_scaled = [(final_w * -coefs[1], final_b * -coefs[1]) for coefs in refiner._reverse_coefs]
        self.reverse_coefs = refiner._reverse_coefs
        self.n_steps, self.clip_denoised, self.act_dim = refiner.n_steps, refiner.clip_denoised, refiner.act_dim

    def _masks_for(self, lengths: np.ndarray, window: np.ndarray) -> tuple:
        """Per length pattern: attention's additive mask ``(n*H, L, L)`` per block kind, TTT's
        learning-rate mask ``(n, 1, L)`` and ``token_scale[i] * [j <= i]`` ``(n, 1, L, L)``."""
        key = lengths.tobytes()
        masks = self._masks.get(key)
        if masks is not None:
            return masks
        device = self.timestep_table.device
        n, L = window.shape[0], 3 * window.shape[1]
        real = th.as_tensor(window, device=device).repeat_interleave(3, dim=1)  # (n, L)
        eye = th.eye(L, dtype=th.bool, device=device)
        allowed = (real[:, None, :] | eye) & th.ones(L, L, dtype=th.bool, device=device).tril()
        additive = th.zeros(n, L, L, device=device).masked_fill_(~allowed, float("-inf"))
        masks = {}
        for block in self.blocks:
            heads = block["attn"]["heads"]
            masks.setdefault(("attn", heads), additive.repeat_interleave(heads, dim=0))
            if block["kind"] == "ttt":
                count = real.cumsum(dim=-1).clamp_min(1)  # real tokens so far
                scale = (1.0 / count.float() + block["token_idx"][count - 1]).clamp_min(0.0)
                lower = th.ones(L, L, device=device).tril()
                masks[("ttt", id(block))] = (
                    (real * block["lr_scale"]).float()[:, None], (scale[:, :, None] * lower)[:, None])
        if len(self._masks) >= _MAX_MASKS:
            self._masks.clear()
        self._masks[key] = masks
        return masks

    # ------------------------------------------------------------------ the step
    def __call__(self, context: Any, deterministic: bool) -> th.Tensor:
        """The newest step's action ``(n_envs, act_dim)`` in ``[-1, 1]`` for a :class:`SeqContext`."""
        if self._key is None or self._version_key() != self._key:
            self._prepare()
        policy = self._policy()
        states, actions, rtg, timesteps, lengths = context
        n, K = rtg.shape
        window = window_mask(lengths, K)  # (n, K) True on real steps (left padding)
        # Preprocess in numpy: the network's inputs [rtg / scale | normalised state | action], zero on padding.
        x = np.concatenate(
            (rtg[..., None] / np.float32(policy.return_scale), (states - self.obs_mean) / self.obs_std, actions), axis=-1
        )
        x[~window] = 0.0
        steps = np.where(window, np.clip(timesteps, 0, policy.max_timestep - 1), 0)
        device = self.timestep_table.device
        x_t, steps_t = th.from_numpy(x).to(device), th.from_numpy(steps).to(device)
        masks = self._masks_for(lengths, window)
        coarse, hidden = self._coarse(x_t, steps_t, masks, n, K)
        if policy.refiner is None:
            return coarse
        if policy.refiner_condition == "coarse_hidden":
            condition = th.cat((coarse, hidden), dim=-1)
        elif policy.refiner_condition == "coarse_state":
            condition = th.cat((coarse, x_t[:, -1, 1 : 1 + policy.obs_dim]), dim=-1)
        else:
            condition = coarse
        return self._sample(condition, deterministic)

    def _coarse(self, x: th.Tensor, steps: th.Tensor, masks: dict, n: int, K: int) -> tuple[th.Tensor, th.Tensor]:
        """DT3's coarse action ``(n, A)`` and normalised hidden state ``(n, D)`` at the newest state token."""
        D = self.dim
        L = 3 * K
        tokens = th.addmm(self.embed_b, x.view(n * K, -1), self.embed_w).view(n, K, 3, D)
        tokens = tokens + F.embedding(steps, self.timestep_table)[:, :, None]
        h = F.layer_norm(tokens.view(n * L, D), *self.embed_ln)
        for block in self.blocks:
            if block["kind"] == "ttt":
                h = F.layer_norm(h + self._attention(h, block["attn"], masks, n, L), *block["ln_1"])
                h = F.layer_norm(h + self._ttt(h, block, masks, n, L), *block["ln_2"])
                if block["mlp"] is not None:
                    h = F.layer_norm(self._mlp(h, block["mlp"]).add_(h), *block["ln_3"])
            else:
                h = h + self._attention(F.layer_norm(h, *block["ln_1"]), block["attn"], masks, n, L)
                h = self._mlp(F.layer_norm(h, *block["ln_2"]), block["mlp"]).add_(h)
        hidden = F.layer_norm(h.view(n, L, D)[:, L - 2], *self.ln_f)  # the newest state token
        return th.tanh(th.addmm(self.head_b, hidden, self.head_w)), hidden

    @staticmethod
    def _mlp(x: th.Tensor, mlp: dict) -> th.Tensor:
        """GPT-2's feed-forward (``blocks.MLP``, eval: no dropout) of x ``(n*L, D)``."""
        return th.addmm(mlp["proj_b"], F.gelu(th.addmm(mlp["fc_b"], x, mlp["fc_w"])), mlp["proj_w"])

    @staticmethod
    def _attention(x: th.Tensor, attn: dict, masks: dict, n: int, L: int) -> th.Tensor:
        """Masked causal self-attention (softmax(q k^T / sqrt(d) + mask) v, then c_proj) of x ``(n*L, D)``."""
        D, H = x.shape[1], attn["heads"]
        d = D // H
        qkv = th.addmm(attn["qkv_b"], x, attn["qkv_w"]).view(n, L, 3, H, d).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.reshape(3, n * H, L, d).unbind(0)
        weights = th.softmax(th.baddbmm(masks[("attn", H)], q, k.transpose(1, 2), alpha=d**-0.5), dim=-1)
        y = th.bmm(weights, v).view(n, H, L, d).transpose(1, 2).reshape(n * L, D)
        return th.addmm(attn["proj_b"], y, attn["proj_w"])

    @staticmethod
    def _ttt(x: th.Tensor, p: dict, masks: dict, n: int, L: int) -> th.Tensor:
        """TTT-Linear's dual form for one chunk holding the whole sequence (``TTTLinear.forward``) of x ``(n*L, D)``."""
        D, H = x.shape[1], p["heads"]
        d = D // H
        lr_mask, scale_lower = masks[("ttt", id(p))]
        lr = th.sigmoid(th.addmm(p["lr_b"], x, p["lr_w"])).view(n, L, H).transpose(1, 2) * lr_mask  # (n,H,L)
        # each (n,H,L,d); see _prepare_block for what the columns hold
        inputs = th.addmm(p["in_b"], x, p["in_w"]).view(n, L, p["n_in"], H, d).permute(2, 0, 3, 1, 4).unbind(0)
        eta = scale_lower * lr[:, :, None, :]  # (n,H,L,L): token_scale_i * lr_j for j <= i
        if p["ln_residual"]:
            q, k, affine, zk, zq, q_b = inputs
            # gradient of 0.5 ||LN(z) - (v - k)||^2 w.r.t. z = k W0 + b0, in closed form (ttt._layer_norm_l2_grad):
            # g = (w z_hat + b - (v - k)) w = w^2 z_hat + affine
            z_hat, _, rstd = th.native_layer_norm(zk, (d,), None, None, 1e-6)
            g = th.addcmul(affine, p["norm_w2"], z_hat)
            m1 = g.mean(dim=-1, keepdim=True)
            m2 = (g * z_hat).mean(dim=-1, keepdim=True)
            grad = th.addcmul(g.sub_(m1), z_hat, m2, value=-1.0).mul_(rstd)
        else:
            q, k, grad, zq = inputs
        # z_i = q_i W0 + b0 - sum_j eta_ij (q_i . k_j + 1) grad_j
        z = th.sub(zq, th.addcmul(eta, eta, q @ k.transpose(-1, -2)) @ grad)
        if p["ln_residual"]:
            z = th.addcmul(q_b, p["norm_w"], F.layer_norm(z, (d,), eps=1e-6))
        z = z.transpose(1, 2).reshape(n * L, D)
        return th.mm(F.layer_norm(z, *p["post_norm"]), p["o_w"])

    def _sample(self, condition: th.Tensor, deterministic: bool) -> th.Tensor:
        """The refiner's reverse chain (``DiffusionRefiner.sample``) for conditions ``(B, C)`` -> ``(B, A)``."""
        N, B, A = self.n_steps, condition.shape[0], self.act_dim
        c = F.silu(self.cond_step + th.mm(condition, self.cond_w))  # (N, B, H)
        H = c.shape[-1]
        c = th.addmm(self.cond2_b, c.view(N * B, H), self.cond2_w)
        mods = th.addmm(self.mod_b, F.silu(c), self.mod_w)  # (N*B, P*H): step-major, then row
        P, one_row = self.mod_parts, B == 1
        # parts[idx * P + j]: modulation j of step idx, (H,) for one row (LayerNorm's own affine takes it), else (B, H)
        parts = (mods.view(N * P, H) if one_row else mods.view(N, B, P, H).transpose(1, 2).reshape(N * P, B, H)).unbind(0)
        if deterministic:
            a = None
        else:
            z = th.randn((N, B, A), device=condition.device, dtype=condition.dtype)
            a = z[0]
        for idx in reversed(range(N)):
            recip, _, coef1, coef2, std = self.reverse_coefs[idx]
            mod = parts[idx * P : (idx + 1) * P]
            h = self.x_b.expand(B, H) if a is None else th.addmm(self.x_b, a, self.x_w)
            for j, (gated, w_in, b_in, w_out, b_out) in enumerate(self.ref_blocks):
                shift, scale, gate = mod[3 * j : 3 * j + 3]
                u = th.addmm(b_in, _modulated_norm(h, shift, scale, one_row), w_in)
                if gated:
                    left, right = u.chunk(2, dim=-1)
                    u = F.gelu(left).mul_(right)
                else:
                    u = F.gelu(u)
                h = th.addcmul(h, gate, th.addmm(b_out, u, w_out))
            # a0 = sqrt(1/abar) a - sqrt(1/abar - 1) eps, eps = y W + b (the scaled final layer: _prepare_refiner)
            final_w, final_b = self.final_scaled[idx]
            y = _modulated_norm(h, mod[-2], mod[-1], one_row)
            a0 = th.addmm(final_b if a is None else th.add(final_b, a, alpha=recip), y, final_w)
            if self.clip_denoised:
                a0 = a0.clamp_(-1.0, 1.0)
            a = a0.mul_(coef1) if a is None else th.add(a0.mul_(coef1), a, alpha=coef2)  # posterior mean
            if idx > 0 and not deterministic:
                a = a.add_(z[idx], alpha=std)
        return a.clamp(-1.0, 1.0)


def _modulated_norm(h: th.Tensor, shift: th.Tensor, scale: th.Tensor, one_row: bool) -> th.Tensor:
    """adaLN's ``LN(h) * (1 + scale) + shift`` of h ``(B, H)``; the modulations are ``(B, H)``, or ``(H,)`` for
    ``one_row`` (B = 1: LayerNorm's own affine applies them, one op). ``scale`` holds ``1 + scale`` already."""
    if one_row:
        return F.layer_norm(h, h.shape[-1:], scale, shift, eps=1e-6)
    return th.addcmul(shift, F.layer_norm(h, h.shape[-1:], eps=1e-6), scale)
