"""TTT-Linear: dual == primal, hand-derived gradients == autograd, causality, padding invariance."""

import pytest
import torch
import torch.nn.functional as F

from sb3_drdt3.nn import TTTLinear

D, H = 16, 2


def make_layer(inner: str, mini_batch_size: int, seed: int = 0) -> TTTLinear:
    """A float64 layer whose inner updates are large enough to matter (O(1) outputs, big lr)."""
    torch.manual_seed(seed)
    layer = TTTLinear(D, H, mini_batch_size=mini_batch_size, inner=inner, base_lr=4.0).double()
    with torch.no_grad():
        layer.W0.normal_(0.0, 0.3)
        layer.b0.normal_(0.0, 0.3)
        layer.lr_weight.normal_(0.0, 0.3)
        layer.lr_bias.fill_(1.0)
        layer.learnable_token_idx.uniform_(-0.04, 0.04)  # keeps 1/c + offset > 0
        layer.o_proj.weight.copy_(torch.eye(D))
        layer.qkv_proj.weight.normal_(0.0, 0.5)
        if inner == "ln_residual":
            layer.ttt_norm_weight.uniform_(0.5, 1.5)
            layer.ttt_norm_bias.normal_(0.0, 0.2)
    return layer


def left_pad_mask(lengths: list[int], L: int) -> torch.Tensor:
    return torch.stack([torch.arange(L) >= L - n for n in lengths])


def naive_ttt(layer: TTTLinear, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Loop-everything reference: per row, head and token, inner gradients by torch.autograd.grad.

    Mini-batch semantics: chunks of C tokens aligned to the end of the sequence; inside a chunk the
    gradient of every real token's loss is taken at the chunk's starting (W, b); token t uses
    W_t = W_start - s_t * sum_{real j <= t in chunk} lr_j grad_j with s_t = max(1/c + offset[c-1], 0),
    c = number of real tokens of the chunk up to t.
    """
    B, L, _ = x.shape
    d, C = layer.head_dim, layer.mini_batch_size
    q, k, v = (x @ layer.qkv_proj.weight.T).view(B, L, 3, H, d).unbind(2)
    real = torch.ones(B, L, dtype=torch.bool) if mask is None else mask
    starts = list(range(L - C, -C, -C))[::-1]  # chunk start positions (first may be negative)
    out = torch.zeros(B, L, H, d, dtype=x.dtype)

    def pre(W, b, u):
        return u @ W + b

    def loss_fn(W, b, kt, vt, h):
        if layer.inner == "ln_residual":
            w, beta = layer.ttt_norm_weight[h, 0], layer.ttt_norm_bias[h, 0]
            return 0.5 * (F.layer_norm(pre(W, b, kt), (d,), w, beta, eps=1e-6) - (vt - kt)).pow(2).sum()
        return 0.5 * (pre(W, b, kt) - vt).pow(2).sum()

    def readout(W, b, qt, h):
        if layer.inner == "ln_residual":
            w, beta = layer.ttt_norm_weight[h, 0], layer.ttt_norm_bias[h, 0]
            return qt + F.layer_norm(pre(W, b, qt), (d,), w, beta, eps=1e-6)
        return pre(W, b, qt)

    for row in range(B):
        for h in range(H):
            W, b = layer.W0[h], layer.b0[h, 0]
            for s in starts:
                W_start, b_start = W, b
                acc_W, acc_b, count = torch.zeros_like(W), torch.zeros_like(b), 0
                for t in range(max(s, 0), s + C):
                    if real[row, t]:
                        count += 1
                        Wv = W_start.detach().requires_grad_(True)
                        bv = b_start.detach().requires_grad_(True)
                        gW, gb = torch.autograd.grad(loss_fn(Wv, bv, k[row, t, h], v[row, t, h], h), (Wv, bv))
                        gate = torch.sigmoid(x[row, t] @ layer.lr_weight[h] + layer.lr_bias[h])
                        lr = layer.base_lr * gate / d
                        acc_W, acc_b = acc_W + lr * gW, acc_b + lr * gb
                    idx = max(count, 1) - 1
                    scale = torch.clamp_min(1.0 / max(count, 1) + layer.learnable_token_idx[idx], 0.0)
                    W, b = W_start - scale * acc_W, b_start - scale * acc_b
                    out[row, t, h] = readout(W, b, q[row, t, h], h)
    return layer.o_proj(layer.post_norm(out.reshape(B, L, D)))


CASES = [(18, 18), (23, 8), (16, 8), (5, 8)]


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
@pytest.mark.parametrize("L,mb", CASES)
@pytest.mark.parametrize("padded", [False, True])
def test_dual_equals_primal_float64(inner, L, mb, padded):
    layer = make_layer(inner, mb)
    x = torch.randn(4, L, D, dtype=torch.float64)
    mask = left_pad_mask([L, L - 3, 1, 0], L) if padded else None
    with torch.no_grad():
        dual = layer(x, mask, form="dual")
        primal = layer(x, mask, form="primal")
        # the inner updates must matter, or this comparison would be vacuous
        layer.lr_bias.fill_(-1e4)
        frozen = layer(x, mask, form="dual")
    torch.testing.assert_close(dual, primal, atol=1e-10, rtol=0)
    assert (dual - frozen).abs().max() > 1e-2


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
@pytest.mark.parametrize("L,mb", [(18, 18), (23, 8)])
@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("clamped", [False, True])
def test_forms_match_naive_autograd_reference(inner, L, mb, padded, clamped):
    """``clamped``: every other in-chunk offset below -1/c, so those tokens' scale is clamped to 0."""
    layer = make_layer(inner, mb, seed=1)
    if clamped:
        with torch.no_grad():
            layer.learnable_token_idx[1::2] = -1.5
    x = torch.randn(3, L, D, dtype=torch.float64)
    mask = left_pad_mask([L, L - 5, 2], L) if padded else None
    expected = naive_ttt(layer, x, mask)
    real = torch.ones(3, L, dtype=torch.bool) if mask is None else mask
    with torch.no_grad():
        for form in ("primal", "dual"):
            got = layer(x, mask, form=form)
            torch.testing.assert_close(got[real], expected.detach()[real], atol=1e-8, rtol=0)


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
def test_backward_through_dual_matches_primal(inner):
    """The outer loop differentiates through the inner gradient: both forms give the same grads."""
    layer = make_layer(inner, 8)
    x = torch.randn(2, 13, D, dtype=torch.float64)
    mask = left_pad_mask([13, 9], 13)
    grads = []
    for form in ("dual", "primal"):
        layer.zero_grad()
        layer(x, mask, form=form).pow(2).sum().backward()
        grads.append({n: p.grad.clone() for n, p in layer.named_parameters()})
    for name, g in grads[0].items():
        torch.testing.assert_close(g, grads[1][name], atol=1e-8, rtol=1e-6, msg=name)
        assert g.abs().sum() > 0, f"no gradient reaches {name}"


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
@pytest.mark.parametrize("L,mb", [(18, 18), (23, 8)])
def test_causal(inner, L, mb):
    layer = make_layer(inner, mb)
    x = torch.randn(2, L, D, dtype=torch.float64)
    with torch.no_grad():
        base = layer(x)
        for t in (0, 7, L - 1):
            x2 = x.clone()
            x2[:, t] += torch.randn(2, D, dtype=torch.float64)
            out = layer(x2)
            torch.testing.assert_close(out[:, :t], base[:, :t], atol=1e-12, rtol=0)
            change = (out[:, t:] - base[:, t:]).abs().amax(dim=(0, 2))
            assert change.min() > 1e-6  # every later token feels it


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
@pytest.mark.parametrize("L,mb", [(18, 18), (13, 8), (23, 8)])
def test_left_padding_invariance(inner, L, mb):
    """Each row, left-padded with garbage by a different amount, reproduces its unpadded run."""
    layer = make_layer(inner, mb).float()
    torch.manual_seed(3)
    lengths = [L, L - 1, L - 5, 3]
    Lp = L + 4
    xp = 10 * torch.randn(len(lengths), Lp, D)  # garbage everywhere, real tokens at the end
    mask = left_pad_mask(lengths, Lp)
    with torch.no_grad():
        for form in ("dual", "primal"):
            out = layer(xp, mask, form=form)
            for r, n in enumerate(lengths):
                ref = layer(xp[r : r + 1, Lp - n :], form=form)
                # (fp32 sums of another length round differently: 1.7e-6 seen on an AMD EPYC)
                torch.testing.assert_close(out[r : r + 1, Lp - n :], ref, atol=1e-5, rtol=0)


def test_fully_padded_rows_are_finite():
    layer = make_layer("ln_residual", 8).float()
    x = torch.randn(3, 18, D, requires_grad=True)
    mask = left_pad_mask([0, 1, 18], 18)
    out = layer(x, mask)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in layer.parameters())


def test_default_context_is_one_chunk_and_matches_official_dual_formula():
    """18 tokens, chunk 18: Z = Q W0 + b0 - (eta * tril(Q K^T + 1)) G (official dual form)."""
    layer = make_layer("ln_residual", 18)
    x = torch.randn(2, 18, D, dtype=torch.float64)
    d = layer.head_dim
    q, k, v = (x @ layer.qkv_proj.weight.T).view(2, 18, 3, H, d).permute(2, 0, 3, 1, 4)
    w, beta = layer.ttt_norm_weight, layer.ttt_norm_bias
    z1 = k @ layer.W0 + layer.b0
    Z1 = z1.detach().requires_grad_(True)
    (0.5 * (F.layer_norm(Z1, (d,), eps=1e-6) * w + beta - (v - k)).pow(2).sum()).backward()
    G = Z1.grad  # dloss/dZ by autograd
    lr = torch.sigmoid(torch.einsum("bld,hd->bhl", x, layer.lr_weight) + layer.lr_bias[:, None]) * 4.0 / d
    token = (1.0 / torch.arange(1, 19, dtype=torch.float64) + layer.learnable_token_idx).clamp_min(0)
    eta = torch.tril(token[:, None] * lr[:, :, None, :])
    Z = q @ layer.W0 + layer.b0 - (eta * (q @ k.transpose(-1, -2) + 1)) @ G
    Z = q + F.layer_norm(Z, (d,), eps=1e-6) * w + beta
    expected = layer.o_proj(layer.post_norm(Z.transpose(1, 2).reshape(2, 18, D)))
    torch.testing.assert_close(layer(x), expected, atol=1e-10, rtol=0)
