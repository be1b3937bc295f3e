"""DT3: shapes, token causality (R, s, a order), padding invariance, timestep clamping, finiteness."""

import pytest
import torch

from sb3_drdt3.nn import DT3Network

OBS, ACT, K = 5, 3, 6
MODELS = ["attention_ttt", "gpt", "attention_mamba"]


def make(sequence_model: str, **kwargs) -> DT3Network:
    torch.manual_seed(0)
    kwargs = {"embed_dim": 32, "n_heads": 2, "n_layers": 2, "max_timestep": 50, **kwargs}
    return DT3Network(OBS, ACT, context_len=K, sequence_model=sequence_model, **kwargs).eval()


def batch(B: int = 3, k: int = K, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, k, OBS, generator=g),
        torch.rand(B, k, ACT, generator=g) * 2 - 1,
        torch.randn(B, k, generator=g),
        torch.randint(0, 40, (B, k), generator=g),
    )


@pytest.mark.parametrize("sequence_model", MODELS)
def test_shape_and_range(sequence_model):
    model = make(sequence_model)
    s, a, r, t = batch()
    with torch.no_grad():
        out = model(s, a, r, t, torch.ones(3, K, dtype=torch.bool))
    assert out.shape == (3, K, ACT)
    assert out.abs().max() <= 1.0
    torch.testing.assert_close(out, model(s, a, r, t).detach())  # mask=None == all real
    mask = torch.ones(3, K, dtype=torch.bool)
    mask[0, :2] = False
    with torch.no_grad():  # the acting path (head on the newest state token only) == the full output's last step
        torch.testing.assert_close(model(s, a, r, t, mask, last_only=True), model(s, a, r, t, mask)[:, -1])


@pytest.mark.parametrize("sequence_model", MODELS)
def test_token_causality(sequence_model):
    """Coarse action at step t sees R_<=t, s_<=t, a_<t: never a_t, never anything later."""
    model = make(sequence_model)
    s, a, r, t = batch()
    with torch.no_grad():
        base = model(s, a, r, t)
        for step in range(K):
            a2 = a.clone()
            a2[:, step] = torch.rand(3, ACT) * 2 - 1
            out = model(s, a2, r, t)
            torch.testing.assert_close(out[:, : step + 1], base[:, : step + 1], atol=1e-6, rtol=0)
            if step + 1 < K:
                assert (out[:, step + 1] - base[:, step + 1]).abs().max() > 1e-5

            s2 = s.clone()
            s2[:, step] += torch.randn(3, OBS)
            out = model(s2, a, r, t)
            torch.testing.assert_close(out[:, :step], base[:, :step], atol=1e-6, rtol=0)
            assert (out[:, step] - base[:, step]).abs().max() > 1e-5

            r2 = r.clone()
            r2[:, step] += 1.0
            out = model(s, a, r2, t)
            torch.testing.assert_close(out[:, :step], base[:, :step], atol=1e-6, rtol=0)
            assert (out[:, step] - base[:, step]).abs().max() > 1e-5


@pytest.mark.parametrize(
    "sequence_model,options",
    [
        ("attention_ttt", {}),
        ("attention_ttt", {"ttt_mini_batch_size": 4}),
        ("attention_ttt", {"ttt_inner": "wx"}),
        ("attention_ttt", {"block_mlp": True}),
        ("gpt", {}),
        ("attention_mamba", {}),
    ],
)
def test_left_padding_invariance(sequence_model, options):
    """Shorter histories left-padded with garbage (NaN included) give their unpadded outputs."""
    model = make(sequence_model, **options)
    lengths = [K, 5, 2, 1]
    B = len(lengths)
    s, a, r, t = batch(B)
    mask = torch.stack([torch.arange(K) >= K - n for n in lengths])
    garbage = ~mask
    s[garbage], a[garbage], r[garbage] = float("nan"), 1e6, -1e6
    t[garbage] = 10_000
    with torch.no_grad():
        out = model(s, a, r, t, mask)
        assert torch.isfinite(out).all()
        for row, n in enumerate(lengths):
            sl = slice(K - n, K)
            ref = model(
                s[row : row + 1, sl], a[row : row + 1, sl], r[row : row + 1, sl], t[row : row + 1, sl]
            )
            torch.testing.assert_close(out[row, sl], ref[0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("sequence_model", MODELS)
def test_fully_padded_rows_train_finite(sequence_model):
    model = make(sequence_model).train()
    s, a, r, t = batch(3)
    mask = torch.zeros(3, K, dtype=torch.bool)
    mask[1, -1] = True
    mask[2, 2:] = True
    out = model(s, a, r, t, mask)
    assert torch.isfinite(out).all()
    ((out - a).abs() * mask[..., None]).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name


def test_timesteps_beyond_table_are_clamped():
    model = make("attention_ttt")
    s, a, r, t = batch()
    t_big, t_last = t.clone(), t.clone()
    t_big[:, -1], t_last[:, -1] = 10_000, model.max_timestep - 1
    with torch.no_grad():
        torch.testing.assert_close(model(s, a, r, t_big), model(s, a, r, t_last))


def test_dt3_learns_to_imitate():
    """A few hundred steps fit a deterministic state -> action map (loss must drop a lot)."""
    model = make("attention_ttt", n_layers=1, dropout=0.0).train()
    W = torch.randn(OBS, ACT)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for step in range(150):
        s, _, r, t = batch(64, seed=100 + step)
        a = torch.tanh(s @ W)
        loss = (model(s, a, r, t) - a).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-10:]) / 10 < 0.35 * sum(losses[:10]) / 10


@pytest.mark.parametrize("sequence_model, options", [("attention_ttt", {}), ("attention_ttt", {"block_mlp": True}),
                                                     ("gpt", {})])
def test_init_is_nanogpt_for_every_linear_and_embedding(sequence_model, options):
    net = make(sequence_model, embed_dim=64, max_timestep=500, **options)
    checked = 0
    for name, module in net.named_modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.Embedding)):
            w = module.weight.detach()
            tol = 5 * 0.02 / w.numel() ** 0.5  # 5 standard errors of N(0, 0.02) samples
            assert abs(float(w.std()) - 0.02) < tol and abs(float(w.mean())) < tol, name
            bias = getattr(module, "bias", None)
            assert bias is None or torch.equal(bias, torch.zeros_like(bias)), name
            checked += 1
    assert checked >= 6  # embeddings (3 Linear + timestep table), attention, head, ...


def test_block_mlp_is_an_option_of_the_attention_ttt_block_only():
    """block_mlp puts GPT-2's MLP (c_fc, c_proj) and a third LayerNorm in every Attention-TTT block; for
    blocks that have no such slot the option is refused with what to do instead."""
    net = make("attention_ttt", block_mlp=True)
    assert all(b.mlp.c_fc.out_features == 4 * 32 and b.ln_3.normalized_shape == (32,) for b in net.blocks)
    assert all(b.mlp is None and b.ln_3 is None for b in make("attention_ttt").blocks)
    for other in ("gpt", "attention_mamba"):
        with pytest.raises(ValueError, match=f"sequence_model={other!r} has no such block.*Drop block_mlp"):
            make(other, block_mlp=True)


def test_mamba_keeps_its_own_init():
    net = make("attention_mamba", embed_dim=64)
    mamba = net.blocks[0].mamba
    fan_in = mamba.in_proj.in_features
    # PyTorch's default Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), std 1/sqrt(3 fan_in) (not 0.02)
    assert abs(float(mamba.in_proj.weight.std()) - (3 * fan_in) ** -0.5) < 0.01
    delta = torch.nn.functional.softplus(mamba.dt_proj.bias.detach())
    assert float(delta.min()) >= 1e-3 * 0.999 and float(delta.max()) <= 0.1 * 1.001
    assert torch.allclose(-torch.exp(mamba.A_log[0]), -torch.arange(1.0, mamba.d_state + 1))
    # the attention in front of it follows the stack's init
    assert abs(float(net.blocks[0].attn.c_attn.weight.std()) - 0.02) < 0.003
