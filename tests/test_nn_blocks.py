"""Sequence blocks: causality, left-padding invariance, finiteness with fully padded rows."""

import pytest
import torch

from sb3_drdt3.nn import (
    AttentionMambaBlock,
    AttentionTTTBlock,
    CausalSelfAttention,
    GPTBlock,
    MambaLayer,
)

D, NH, L = 32, 2, 18


def _ttt_block():
    block = AttentionTTTBlock(D, NH, dropout=0.1, ttt_kwargs={"mini_batch_size": 8})
    with torch.no_grad():  # make the inner updates matter
        block.ttt.lr_bias.fill_(2.0)
        block.ttt.W0.normal_(0.0, 0.3)
    return block


FACTORIES = {
    "attention": lambda: CausalSelfAttention(D, NH, dropout=0.1),
    "attention_ttt": _ttt_block,
    "attention_ttt_mlp": lambda: AttentionTTTBlock(D, NH, 0.1, {"mini_batch_size": 8}, mlp=True),
    "attention_ttt_wx": lambda: AttentionTTTBlock(D, NH, 0.1, {"inner": "wx", "mini_batch_size": 18}),
    "gpt": lambda: GPTBlock(D, NH, dropout=0.1),
    "attention_mamba": lambda: AttentionMambaBlock(D, NH, dropout=0.1),
    "mamba": lambda: MambaLayer(D),
}


def make(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return FACTORIES[name]().eval()


@pytest.mark.parametrize("name", FACTORIES)
def test_causal(name):
    block = make(name)
    x = torch.randn(2, L, D)
    with torch.no_grad():
        base = block(x, None)
        for t in (0, 9, L - 1):
            x2 = x.clone()
            x2[:, t] += torch.randn(2, D)
            out = block(x2, None)
            torch.testing.assert_close(out[:, :t], base[:, :t], atol=1e-6, rtol=0)
            assert (out[:, t] - base[:, t]).abs().max() > 1e-4


@pytest.mark.parametrize("name", FACTORIES)
def test_left_padding_invariance(name):
    """Rows padded on the left with garbage by different amounts reproduce their unpadded runs."""
    block = make(name)
    lengths = [L, L - 1, 7, 1]
    mask = torch.stack([torch.arange(L) >= L - n for n in lengths])
    x = torch.where(mask[..., None], torch.randn(len(lengths), L, D), 10 * torch.randn(len(lengths), L, D))
    with torch.no_grad():
        out = block(x, mask)
        for r, n in enumerate(lengths):
            ref = block(x[r : r + 1, L - n :], None)
            torch.testing.assert_close(out[r : r + 1, L - n :], ref, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", FACTORIES)
def test_all_true_mask_equals_no_mask(name):
    block = make(name)
    x = torch.randn(3, L, D)
    with torch.no_grad():
        torch.testing.assert_close(
            block(x, torch.ones(3, L, dtype=torch.bool)), block(x, None), atol=1e-6, rtol=0
        )


@pytest.mark.parametrize("name", FACTORIES)
def test_fully_padded_rows_and_prefixes_are_finite(name):
    block = make(name).train()  # dropout on: the training path must be finite too
    x = torch.randn(3, L, D, requires_grad=True)
    mask = torch.zeros(3, L, dtype=torch.bool)
    mask[1, -1] = True  # only the newest token real
    mask[2, 5:] = True
    out = block(x, mask)
    assert torch.isfinite(out).all()
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in block.parameters())


def test_block_mlp_appends_an_add_and_norm_mlp():
    """mlp=True: the paper's block, then x = LN_3(x + MLP(x)) with GPT-2's MLP (Linear 4D, GELU, Linear),
    computed here from the weights by hand on top of the same block without the MLP."""
    torch.manual_seed(0)
    block = AttentionTTTBlock(D, NH, dropout=0.1, ttt_kwargs={"mini_batch_size": 8}, mlp=True).eval()
    with torch.no_grad():
        for p in block.parameters():
            p.add_(0.1 * torch.randn_like(p))  # (LayerNorms off their identity init too)
    paper = AttentionTTTBlock(D, NH, dropout=0.1, ttt_kwargs={"mini_batch_size": 8}).eval()
    missing, unexpected = paper.load_state_dict(block.state_dict(), strict=False)
    assert not missing and sorted({k.split(".")[0] for k in unexpected}) == ["ln_3", "mlp"]
    x, mask = torch.randn(3, L, D), torch.arange(L) >= torch.tensor([[0], [4], [11]])
    with torch.no_grad():
        y = paper(x, mask)
        fc, proj, ln = block.mlp.c_fc, block.mlp.c_proj, block.ln_3
        h = 0.5 * (y @ fc.weight.T + fc.bias) * (1 + torch.erf((y @ fc.weight.T + fc.bias) / 2**0.5))
        z = y + h @ proj.weight.T + proj.bias
        ref = (z - z.mean(-1, keepdim=True)) / torch.sqrt(z.var(-1, unbiased=False, keepdim=True) + ln.eps)
        torch.testing.assert_close(block(x, mask), ref * ln.weight + ln.bias, atol=1e-5, rtol=1e-5)


def _ln(z: torch.Tensor, ln: torch.nn.LayerNorm) -> torch.Tensor:
    mean, var = z.mean(-1, keepdim=True), z.var(-1, unbiased=False, keepdim=True)
    return (z - mean) / torch.sqrt(var + ln.eps) * ln.weight + ln.bias


def _perturbed(block: torch.nn.Module) -> torch.nn.Module:
    with torch.no_grad():
        for p in block.parameters():
            p.add_(0.1 * torch.randn_like(p))  # (LayerNorms off their identity init too)
    return block.double().eval()


def test_attention_is_masked_softmax_attention():
    """Multi-head attention written out: per head softmax(q k^T / sqrt(d)) v over the keys j <= i that are real
    (and the query's own key), then the output projection."""
    torch.manual_seed(0)
    attn = _perturbed(CausalSelfAttention(D, NH, dropout=0.1))
    x, mask = torch.randn(3, L, D, dtype=torch.float64), torch.arange(L) >= torch.tensor([[0], [5], [17]])
    d = D // NH
    q, k, v = (x @ attn.c_attn.weight.T + attn.c_attn.bias).split(D, dim=-1)
    heads = []
    for h in range(NH):
        qh, kh, vh = (t[..., h * d:(h + 1) * d] for t in (q, k, v))
        scores = qh @ kh.transpose(1, 2) / d**0.5
        allowed = (mask[:, None, :] | torch.eye(L, dtype=torch.bool)) & torch.ones(L, L, dtype=torch.bool).tril()
        heads.append(torch.softmax(scores.masked_fill(~allowed, float("-inf")), dim=-1) @ vh)
    expected = torch.cat(heads, dim=-1) @ attn.c_proj.weight.T + attn.c_proj.bias
    with torch.no_grad():
        torch.testing.assert_close(attn(x, mask), expected, atol=1e-10, rtol=0)


def test_block_orders_are_the_papers_post_norm_and_gpt2s_pre_norm():
    """The Attention-TTT block (paper Fig. 2) is post-norm, x = LN_1(x + Attn(x)); LN_2(x + TTT(x)), and DT's
    GPT-2 block pre-norm, x + Attn(LN_1 x), then + MLP(LN_2 x): each composed by hand from its sub-layers."""
    torch.manual_seed(0)
    x, mask = torch.randn(2, L, D, dtype=torch.float64), torch.arange(L) >= torch.tensor([[0], [7]])
    block = _ttt_block()
    block = _perturbed(block)
    gpt = _perturbed(GPTBlock(D, NH, dropout=0.1))
    with torch.no_grad():
        h = _ln(x + block.attn(x, mask), block.ln_1)
        torch.testing.assert_close(block(x, mask), _ln(h + block.ttt(h, mask), block.ln_2), atol=1e-10, rtol=0)
        h = x + gpt.attn(_ln(x, gpt.ln_1), mask)
        torch.testing.assert_close(gpt(x, mask), h + gpt.mlp(_ln(h, gpt.ln_2)), atol=1e-10, rtol=0)


def test_attention_never_attends_to_padding():
    """Padded keys get exactly zero weight: real outputs are bitwise unchanged by garbage values."""
    attn = make("attention")
    x = torch.randn(2, L, D)
    mask = torch.ones(2, L, dtype=torch.bool)
    mask[:, :6] = False
    x2 = x.clone()
    x2[:, :6] = 1e4 * torch.randn(2, 6, D)
    with torch.no_grad():
        torch.testing.assert_close(attn(x2, mask)[:, 6:], attn(x, mask)[:, 6:], atol=0, rtol=0)


def test_mamba_scan_matches_naive_recurrence():
    """h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t, y_t = <C_t, h_t> + D u_t, one scalar at a time."""
    torch.manual_seed(0)
    layer = MambaLayer(4, d_state=3).double()
    B, T, E, N = 2, 5, layer.d_inner, layer.d_state
    u, delta = torch.randn(B, T, E, dtype=torch.float64), torch.rand(B, T, E, dtype=torch.float64)
    Bm, Cm = torch.randn(B, T, N, dtype=torch.float64), torch.randn(B, T, N, dtype=torch.float64)
    A = -torch.exp(layer.A_log)
    expected = torch.zeros(B, T, E, dtype=torch.float64)
    for b in range(B):
        for e in range(E):
            h = [0.0] * N
            for t in range(T):
                for n in range(N):
                    h[n] = (
                        torch.exp(delta[b, t, e] * A[e, n]) * h[n] + delta[b, t, e] * Bm[b, t, n] * u[b, t, e]
                    )
                expected[b, t, e] = sum(Cm[b, t, n] * h[n] for n in range(N)) + layer.D[e] * u[b, t, e]
    torch.testing.assert_close(layer._scan(u, delta, Bm, Cm), expected, atol=1e-12, rtol=0)


def test_attention_longer_than_cached_masks():
    torch.manual_seed(0)
    short = CausalSelfAttention(D, NH, max_len=4).eval()
    full = CausalSelfAttention(D, NH).eval()
    full.load_state_dict(short.state_dict())
    x, mask = torch.randn(2, 9, D), torch.arange(9).expand(2, 9) >= torch.tensor([[0], [3]])
    with torch.no_grad():
        torch.testing.assert_close(short(x, mask), full(x, mask), atol=0, rtol=0)
