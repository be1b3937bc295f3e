"""Diffusion refiner: VP schedule, DDPM algebra, adaLN-Zero, sampling contract, and learning."""

import math

import pytest
import torch

from sb3_drdt3.nn import DiffusionRefiner, vp_beta_schedule
from sb3_drdt3.nn.noise_approximator import (
    AdaLNBlock,
    GatedMLP,
    NoiseApproximator,
    PlainMLP,
    SinusoidalEmbedding,
)

A = 3


def perturb(module: torch.nn.Module, std: float = 0.3, seed: int = 0) -> None:
    """Move every parameter off its (partly zero) initialisation."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(std * torch.randn(p.shape, generator=g))


def test_vp_schedule_values():
    betas = vp_beta_schedule(5)
    torch.testing.assert_close(betas, torch.tensor([0.196, 0.459, 0.636, 0.755, 0.835]), atol=1e-3, rtol=0)
    for n, (bmin, bmax) in [(5, (0.1, 10.0)), (20, (0.5, 4.0))]:
        expected = [
            1 - math.exp(-bmin / n - 0.5 * (bmax - bmin) * (2 * i - 1) / n**2) for i in range(1, n + 1)
        ]
        torch.testing.assert_close(vp_beta_schedule(n, bmin, bmax), torch.tensor(expected), atol=1e-7, rtol=0)
    abar = DiffusionRefiner(A).alphas_cumprod
    torch.testing.assert_close(abar, torch.tensor([0.804, 0.435, 0.159, 0.039, 0.0064]), atol=1e-3, rtol=0)


def test_posterior_mean_is_the_papers_update():
    """mu(a^i, a^0_hat(eps)) == (a^i - beta_i / sqrt(1 - abar_i) eps) / sqrt(alpha_i) (paper eq. 12)."""
    ref = DiffusionRefiner(A, n_steps=5).double()
    a, eps = torch.randn(7, A, dtype=torch.float64), torch.randn(7, A, dtype=torch.float64)
    for k in range(5):
        a0 = ref.sqrt_recip_alphas_cumprod[k] * a - ref.sqrt_recipm1_alphas_cumprod[k] * eps
        mu = ref.posterior_mean_coef1[k] * a0 + ref.posterior_mean_coef2[k] * a
        beta, abar = ref.betas[k], ref.alphas_cumprod[k]
        paper = (a - beta / torch.sqrt(1 - abar) * eps) / torch.sqrt(1 - beta)
        torch.testing.assert_close(mu, paper, atol=1e-6, rtol=1e-6)
    assert ref.posterior_variance[0] == 0.0  # last reverse step is noise-free


def test_q_sample_and_loss_formula():
    ref = DiffusionRefiner(A)
    perturb(ref.model)
    a, c, eps = torch.rand(6, A) * 2 - 1, torch.rand(6, A) * 2 - 1, torch.randn(6, A)
    i = torch.tensor([1, 2, 3, 4, 5, 5])
    abar = ref.alphas_cumprod[i - 1, None]
    x_i = abar.sqrt() * a + (1 - abar).sqrt() * eps
    expected = (eps - ref.model(x_i, i, c)).square().mean()
    torch.testing.assert_close(ref.loss(a, c, noise=eps, i=i), expected)


@pytest.mark.parametrize("mlp", ["gated", "plain"])
def test_adaln_zero_init(mlp):
    """DiT's adaLN-Zero: every residual block is exactly the identity and eps_hat is exactly 0."""
    torch.manual_seed(0)
    net = NoiseApproximator(A, hidden_dim=32, n_blocks=3, mlp=mlp, conditioning="adaln")
    x, c, i = torch.randn(8, A), torch.rand(8, A) * 2 - 1, torch.randint(1, 6, (8,))
    cond = net.cond_embed(i, c)
    h = torch.randn(8, 32)
    for block in net.blocks:
        assert torch.equal(block(h, cond), h)
    assert torch.equal(net(x, i, c), torch.zeros(8, A))
    # ... and it is not dead: the output layer learns first, then the modulations (3 steps)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    target = torch.randn(8, A)
    for _ in range(3):
        opt.zero_grad()
        (net(x, i, c) - target).square().mean().backward()
        opt.step()
    out = net(x, i, c)
    assert out.abs().max() > 1e-4
    assert (net(x, i, -c) - out).abs().max() > 1e-6  # the coarse-action condition matters


def test_in_context_init_outputs_zero():
    net = NoiseApproximator(A, conditioning="in_context")
    assert torch.equal(
        net(torch.randn(4, A), torch.tensor([1, 2, 3, 4]), torch.zeros(4, A)), torch.zeros(4, A)
    )


def _ln(z: torch.Tensor, eps: float) -> torch.Tensor:
    return (z - z.mean(-1, keepdim=True)) / torch.sqrt(z.var(-1, unbiased=False, keepdim=True) + eps)


def _gelu(z: torch.Tensor) -> torch.Tensor:
    return 0.5 * z * (1 + torch.erf(z / 2**0.5))


def _silu(z: torch.Tensor) -> torch.Tensor:
    return z / (1 + torch.exp(-z))


def _lin(layer: torch.nn.Linear, z: torch.Tensor) -> torch.Tensor:
    return z @ layer.weight.T + layer.bias


@pytest.mark.parametrize("mlp", ["gated", "plain"])
@pytest.mark.parametrize("conditioning", ["adaln", "in_context"])
def test_noise_approximator_is_the_written_formula(mlp, conditioning):
    """eps_theta written out by hand from its weights (all moved off their zero init), as the module
    docstring and the paper's Fig. 2 state it: c = MLP([sin/cos(i), cond]); per block
    h + gate * MLP(LN(h) (1 + scale) + shift) with the gated MLP Linear_out(GELU(Linear_a u) * Linear_b u)
    (or Linear_out(GELU(Linear_in u))); the in-context ablation h + MLP(LN(h)) over Linear([x, c])."""
    torch.manual_seed(0)
    H, C, N = 8, 5, 6
    net = NoiseApproximator(A, hidden_dim=H, n_blocks=2, mlp=mlp, conditioning=conditioning, freq_dim=6,
                            cond_dim=C).double()
    perturb(net, std=0.5)
    x, cond, i = torch.randn(7, A, dtype=torch.float64), torch.randn(7, C, dtype=torch.float64), torch.randint(1, N, (7,))
    freqs = torch.exp(-math.log(10000.0) * torch.arange(3) / 3).double()  # (the module's buffer: built in fp32)
    step = torch.cat((torch.sin(i[:, None] * freqs), torch.cos(i[:, None] * freqs)), dim=-1)
    emb = net.cond_embed.mlp
    c = _lin(emb[2], _silu(_lin(emb[0], torch.cat((step, cond), dim=-1))))

    def mlp_of(block, u):
        if mlp == "gated":
            a, b = _lin(block.mlp.fc_in, u).chunk(2, dim=-1)
            return _lin(block.mlp.fc_out, _gelu(a) * b)
        return _lin(block.mlp.fc_out, _gelu(_lin(block.mlp.fc_in, u)))

    with torch.no_grad():
        if conditioning == "adaln":
            h = _lin(net.x_embed, x)
            for block in net.blocks:
                shift, scale, gate = _lin(block.modulation[1], _silu(c)).chunk(3, dim=-1)
                h = h + gate * mlp_of(block, _ln(h, 1e-6) * (1 + scale) + shift)
            shift, scale = _lin(net.final.modulation[1], _silu(c)).chunk(2, dim=-1)
            expected = _lin(net.final.linear, _ln(h, 1e-6) * (1 + scale) + shift)
        else:
            h = _lin(net.x_embed, torch.cat((x, c), dim=-1))
            for block in net.blocks:
                h = h + mlp_of(block, _ln(h, block.norm.eps) * block.norm.weight + block.norm.bias)
            norm, out = net.final
            expected = _lin(out, _ln(h, norm.eps) * norm.weight + norm.bias)
        torch.testing.assert_close(net(x, i, cond), expected, atol=1e-10, rtol=0)
        # (and the sampler's batched path: the conditions of every step at once, modulations precomputed)
        steps = torch.arange(1, N, dtype=torch.long)
        every = net.cond_embed.all_steps(steps, cond)
        torch.testing.assert_close(every[i[0] - 1, 0], c[0], atol=1e-10, rtol=0)
        torch.testing.assert_close(net.denoise(x, c, net.modulations(c)), expected, atol=1e-10, rtol=0)


@pytest.mark.parametrize("freq_dim", [1, 15])
def test_an_odd_step_embedding_ends_with_a_zero_column(freq_dim):
    """DiT's convention for an odd embedding size: sin/cos of dim // 2 frequencies, then one zero."""
    half = freq_dim // 2
    emb = SinusoidalEmbedding(freq_dim)(torch.tensor([1, 4]))
    assert emb.shape == (2, freq_dim) and torch.equal(emb[:, -1], torch.zeros(2))
    if half:
        args = torch.tensor([[1.0], [4.0]]) * torch.exp(-math.log(10000.0) * torch.arange(half) / half)
        torch.testing.assert_close(emb[:, :-1], torch.cat((torch.sin(args), torch.cos(args)), dim=-1))
    ref = DiffusionRefiner(2, freq_dim=freq_dim, hidden_dim=8)
    assert torch.isfinite(ref.loss(torch.rand(3, 2) * 2 - 1, torch.rand(3, 2) * 2 - 1))
    with pytest.raises(ValueError, match="freq_dim"):
        SinusoidalEmbedding(0)


@pytest.mark.parametrize("mlp", ["gated", "plain"])
@pytest.mark.parametrize("conditioning", ["adaln", "in_context"])
def test_variants(mlp, conditioning):
    ref = DiffusionRefiner(A, approximator_kwargs={"mlp": mlp}, conditioning=conditioning, hidden_dim=16)
    inner = GatedMLP if mlp == "gated" else PlainMLP
    assert all(isinstance(b.mlp, inner) for b in ref.model.blocks)
    assert any(isinstance(b, AdaLNBlock) for b in ref.model.blocks) == (conditioning == "adaln")
    perturb(ref.model)
    coarse = torch.rand(5, A) * 2 - 1
    assert torch.isfinite(ref.loss(torch.rand(5, A) * 2 - 1, coarse))
    assert ref.sample(coarse).shape == (5, A)


def test_unknown_variants_are_refused():
    with pytest.raises(ValueError, match="mlp must be 'gated' or 'plain'"):
        NoiseApproximator(A, mlp="gated_mlp")
    with pytest.raises(ValueError, match="conditioning must be"):
        NoiseApproximator(A, conditioning="cross")
    assert isinstance(NoiseApproximator(A, mlp="plain", conditioning="in_context").final, torch.nn.Sequential)


def test_loss_gradient_reaches_coarse_action():
    ref = DiffusionRefiner(A)
    perturb(ref.model)
    coarse = (torch.rand(16, A) * 2 - 1).requires_grad_(True)
    loss = ref.loss(torch.rand(16, A) * 2 - 1, coarse)
    loss.backward()
    assert torch.isfinite(loss) and coarse.grad.abs().sum() > 0


@pytest.mark.parametrize("deterministic", [False, True])
def test_samples_in_bounds(deterministic):
    ref = DiffusionRefiner(A)
    perturb(ref.model, std=1.0)  # wild noise predictions
    out = ref.sample(4 * torch.randn(256, A), deterministic=deterministic)
    assert out.shape == (256, A) and torch.isfinite(out).all() and out.abs().max() <= 1.0


@pytest.mark.parametrize("conditioning", ["adaln", "in_context"])
def test_sample_is_the_ddpm_reverse_chain(conditioning):
    """sample() == a hand-written DDPM reverse chain (paper Alg. 2 with the posterior std), built from
    the betas alone and calling the approximator one step at a time; same noise draws."""
    torch.manual_seed(3)
    ref = DiffusionRefiner(A, n_steps=5, conditioning=conditioning).double()
    perturb(ref.model, std=0.05)
    coarse = (torch.rand(6, A, dtype=torch.float64) * 2 - 1) * 0.8
    betas = vp_beta_schedule(5).double()
    alphas, abar = 1 - betas, torch.cumprod(1 - betas, 0)
    for deterministic in (True, False):
        z = torch.randn((5, 6, A), generator=torch.Generator().manual_seed(7), dtype=torch.float64)
        a = torch.zeros(6, A, dtype=torch.float64) if deterministic else z[0]
        with torch.no_grad():
            for i in range(5, 0, -1):  # i = N..1
                eps = ref.model(a, torch.full((6,), i), coarse)
                a0 = ((a - (1 - abar[i - 1]).sqrt() * eps) / abar[i - 1].sqrt()).clamp(-1, 1)
                abar_prev = abar[i - 2] if i > 1 else torch.tensor(1.0, dtype=torch.float64)
                mean = (abar_prev.sqrt() * betas[i - 1] * a0 + alphas[i - 1].sqrt() * (1 - abar_prev) * a) / (1 - abar[i - 1])
                std = (betas[i - 1] * (1 - abar_prev) / (1 - abar[i - 1])).sqrt()
                a = mean + (0.0 if deterministic or i == 1 else std * z[i - 1])  # z[0] started the chain
            expected = a.clamp(-1, 1)
            got = ref.sample(coarse, deterministic=deterministic, generator=torch.Generator().manual_seed(7))
        assert (expected.abs() < 1).float().mean() > 0.3  # not only a comparison of clamped constants
        torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


def test_deterministic_sampling_reproducible_and_row_independent():
    torch.manual_seed(0)
    ref = DiffusionRefiner(A)
    perturb(ref.model, std=0.1)
    coarse = torch.rand(9, A) * 2 - 1
    with torch.no_grad():
        full = ref.sample(coarse, deterministic=True)
        torch.testing.assert_close(ref.sample(coarse, deterministic=True), full, atol=0, rtol=0)
        torch.testing.assert_close(ref.sample(coarse[:1], deterministic=True), full[:1], atol=1e-6, rtol=0)
        shuffled = ref.sample(coarse.flip(0), deterministic=True)
        torch.testing.assert_close(shuffled.flip(0), full, atol=1e-6, rtol=0)
        assert (full[0] - full[1]).abs().max() > 1e-4  # depends on the condition


def test_stochastic_sampling_uses_generator():
    ref = DiffusionRefiner(A)
    perturb(ref.model, std=0.1)
    coarse = torch.zeros(64, A)
    with torch.no_grad():
        s1 = ref.sample(coarse, generator=torch.Generator().manual_seed(5))
        s2 = ref.sample(coarse, generator=torch.Generator().manual_seed(5))
        s3 = ref.sample(coarse, generator=torch.Generator().manual_seed(6))
    assert torch.equal(s1, s2) and not torch.equal(s1, s3)
    assert s1.std(dim=0).min() > 1e-2  # rows really are different samples


def test_refiner_learns_a_bimodal_and_a_unimodal_conditional():
    """Condition A -> actions at +-(0.6, 0.6) (two modes), condition B -> (0.3, -0.5). The regression a
    coarse L1/L2 head would learn for A (the midpoint) is far from both modes; the refiner must not be."""
    torch.manual_seed(0)
    ref = DiffusionRefiner(2)
    c_a, c_b = torch.tensor([-0.5, 0.5]), torch.tensor([0.5, -0.5])
    modes, target_b = torch.tensor([[0.6, 0.6], [-0.6, -0.6]]), torch.tensor([0.3, -0.5])
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(ref.parameters(), lr=3e-3)
    losses = []
    for _ in range(300):
        which = torch.randint(0, 2, (128,), generator=g)
        actions = torch.cat([modes[which], target_b.expand(128, 2)]) + 0.05 * torch.randn(256, 2, generator=g)
        loss = ref.loss(actions.clamp(-1, 1), torch.cat([c_a.expand(128, 2), c_b.expand(128, 2)]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-30:]) / 30 < 0.15 * sum(losses[:5]) / 5

    with torch.no_grad():
        s_a = ref.sample(c_a.expand(1000, 2), generator=torch.Generator().manual_seed(1))
        s_b = ref.sample(c_b.expand(1000, 2), generator=torch.Generator().manual_seed(2))
    dist = torch.cdist(s_a, modes)  # (1000, 2)
    for m in range(2):  # both modes populated
        frac = ((dist.argmin(1) == m) & (dist.min(1).values < 0.2)).float().mean()
        assert 0.25 < frac < 0.6, (m, frac)
    assert ((s_b - target_b).norm(dim=1) < 0.2).float().mean() > 0.9
    torch.testing.assert_close(s_b.mean(0), target_b, atol=0.05, rtol=0)


def test_refiner_follows_a_continuous_coarse_action_quickly():
    """a = coarse + small noise, with coarse actions of small spread (as a DT3 head near a balanced
    state gives): after a short training the mean-path sample must track the coarse action. A refiner
    that cannot read its condition samples the marginal action distribution instead."""
    torch.manual_seed(0)
    refiner = DiffusionRefiner(2)
    opt = torch.optim.Adam(refiner.parameters(), lr=1e-3)
    for _ in range(300):
        coarse = 0.1 * torch.randn(256, 2)
        actions = coarse + 0.01 * torch.randn_like(coarse)
        loss = refiner.loss(actions, coarse)
        opt.zero_grad()
        loss.backward()
        opt.step()
    coarse = 0.1 * torch.randn(512, 2)
    with torch.no_grad():
        sample = refiner.sample(coarse, deterministic=True)
    marginal_error = (0.1 * torch.randn(512, 2) - coarse).abs().mean()  # ~0.11
    assert (sample - coarse).abs().mean() < 0.3 * marginal_error
