"""The CPU dropout: drop rate, scaling, gradient, reproducibility, identity in eval mode."""

import math

import pytest
import torch

from sb3_drdt3.nn import Dropout


@pytest.mark.parametrize("p", [0.1, 0.5, 0.03])
def test_drop_rate_and_scaling(p):
    torch.manual_seed(0)
    n = 1_000_003  # not a multiple of 4: the last 64-bit draw is only partly used
    x = torch.rand(n) + 1.0
    y = Dropout(p).train()(x)
    dropped = y == 0
    sigma = math.sqrt(p * (1 - p) / n)
    assert abs(dropped.float().mean().item() - p) < 5 * sigma + 2**-16
    torch.testing.assert_close(y[~dropped], x[~dropped] / (1 - p), rtol=1e-4, atol=0)
    # every one of the four 16-bit lanes of a 64-bit draw drops at rate p (no biased sign bit)
    lanes = dropped[: n - n % 4].view(-1, 4).float().mean(0)
    assert (lanes - p).abs().max().item() < 5 * math.sqrt(p * (1 - p) / (n // 4)) + 2**-16


def test_gradient_is_the_mask_scaled():
    torch.manual_seed(1)
    x = torch.rand(64, 18, 32, requires_grad=True)
    y = Dropout(0.2).train()(x + 1.0)
    y.sum().backward()
    keep = y.detach() != 0
    torch.testing.assert_close(x.grad, keep.float() / (1 - 0.2), rtol=1e-4, atol=0)


def test_seeded_masks_repeat_and_fresh_masks_differ():
    x = torch.ones(10_000)
    drop = Dropout(0.1).train()
    torch.manual_seed(3)
    a, b = drop(x), drop(x)
    torch.manual_seed(3)
    assert torch.equal(drop(x), a) and not torch.equal(a, b)


def test_eval_mode_and_zero_p_are_the_identity():
    x = torch.randn(5, 7)
    assert Dropout(0.5).eval()(x) is x
    assert Dropout(0.0).train()(x) is x
    for p in (1.0, 0.999995, -0.1):  # 0.999995 would round to dropping everything
        with pytest.raises(ValueError, match="dropout probability"):
            Dropout(p)


def test_compiled_dropout_keeps_rate_scaling_and_gradient():
    """Under torch.compile (CPU, fallback_random as DRDT3 compiles) the mask is drawn in the graph: same
    drop rate, the same 1 / (1 - p) scaling, gradient = the mask scaled, fresh masks per call."""
    p, n = 0.1, 200_003
    drop = Dropout(p).train()
    fn = torch.compile(lambda x: drop(x) * 2.0, options={"fallback_random": True})
    torch.manual_seed(4)
    x = (torch.rand(n) + 1.0).requires_grad_(True)
    y = fn(x)
    y.sum().backward()
    dropped = y.detach() == 0
    assert abs(dropped.float().mean().item() - p) < 5 * math.sqrt(p * (1 - p) / n) + 2**-16
    torch.testing.assert_close(y.detach()[~dropped], 2.0 * x.detach()[~dropped] / (1 - p), rtol=1e-4, atol=0)
    torch.testing.assert_close(x.grad, 2.0 * (~dropped).float() / (1 - p), rtol=1e-4, atol=0)
    assert not torch.equal(fn(x.detach()) == 0, dropped)  # a new mask every call


def test_traceable_mask_is_the_eager_mask_from_the_same_seed():
    """The compiled path's out-of-place draw gives exactly the eager mask under the same seed, for sizes that
    are and are not multiples of the four lanes per draw (so lane slicing drops nothing and reuses nothing)."""
    from sb3_drdt3.nn.dropout import dropout_mask, traceable_dropout_mask

    for shape in [(0,), (1,), (3,), (5,), (4, 4), (257, 18, 129)]:
        torch.manual_seed(7)
        eager = dropout_mask(torch.Size(shape), 0.1, torch.device("cpu"))
        torch.manual_seed(7)
        traced = traceable_dropout_mask(torch.Size(shape), 0.1, torch.device("cpu"))
        assert eager.shape == traced.shape == shape
        assert torch.equal(eager, traced)
