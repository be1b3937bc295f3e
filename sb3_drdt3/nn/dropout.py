"""Dropout with a cheaper random mask on CPU.

On CPU, ``torch.nn.Dropout`` draws one Bernoulli sample per element, and that draw is the single
most expensive op of a DRDT3 training step at batch 256 (about 10 ms for a (256, 18, 128)
activation: 20 % of the step, more than all Linear layers' forward). :class:`Dropout` draws 64
random bits per four elements instead and drops element ``j`` when its signed 16-bit integer is
one of the ``round(p * 2**16)`` smallest values; the mask costs about 4x less. The drop probability is
therefore ``p`` rounded to a multiple of ``2**-16`` (0.1 -> 0.100006). Kept elements are scaled by
``1 / (1 - p)`` as in ``torch.nn.Dropout``, and the masks come from torch's default generator, so
``torch.manual_seed`` makes them reproducible. On other devices it is ``torch.nn.functional.dropout``.

Under ``torch.compile`` on CPU the same rule is drawn out of place (:func:`traceable_dropout_mask`,
64 random bits per four elements), so the graph does not break and inductor fuses the comparison and
the scaling into their neighbours. DRDT3 compiles with inductor's ``fallback_random``, which keeps
torch's own random kernels: inductor's per-element generator, and ``F.dropout``'s Bernoulli draw,
cost more than the fusion saves on CPU (one-process A/B in ``benchmarks/README.md``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_LEVELS = 1 << 16


def dropout_mask(shape: torch.Size, p: float, device: torch.device) -> torch.Tensor:
    """A bool tensor of ``shape``, True (keep) with probability ``1 - round(p * 2**16) / 2**16``."""
    n = shape.numel()
    bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(2**63), 2**63 - 1)
    return _keep_mask(bits, shape, p)


def _keep_mask(bits: torch.Tensor, shape: torch.Size, p: float) -> torch.Tensor:
    """The keep mask of ``shape`` from random ``bits`` (any integer dtype, >= 16 bits per element):
    element ``j`` is dropped when its signed 16-bit lane is among the ``round(p * 2**16)`` smallest values."""
    threshold = -(_LEVELS // 2) + round(p * _LEVELS)  # int16 values below it are dropped
    return (bits.view(torch.int16)[: shape.numel()] >= threshold).view(shape)


def traceable_dropout_mask(shape: torch.Size, p: float, device: torch.device) -> torch.Tensor:
    """:func:`dropout_mask`'s rule with an out-of-place draw (``torch.randint``, int64 viewed as four
    int16 lanes), which ``torch.compile`` traces into its graph. Same keep probability.

    (int64 rather than int32: torch's CPU ``randint`` costs about the same per draw at either width, so
    four lanes per draw halve the mask's cost: 1.6 vs 3.1 ms for a (256, 18, 128) activation.)"""
    bits = torch.randint(-(2**63), 2**63 - 1, ((shape.numel() + 3) // 4,), dtype=torch.int64, device=device)
    return _keep_mask(bits, shape, p)


class Dropout(nn.Module):
    """Inverted dropout, ``(...) -> (...)``; see the module docstring for how the mask is drawn."""

    def __init__(self, p: float = 0.1) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0 or round(p * _LEVELS) >= _LEVELS:
            raise ValueError(f"dropout probability must be in [0, 1 - 2**-17), got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if x.device.type != "cpu":
            return F.dropout(x, self.p, training=True)
        p_drop = round(self.p * _LEVELS) / _LEVELS  # the probability the mask really has
        if torch.compiler.is_compiling():  # (inductor fuses the cast and the scaling: no scale tensor)
            return x * traceable_dropout_mask(x.shape, self.p, x.device).to(x.dtype) * (1.0 / (1.0 - p_drop))
        # The mask becomes the scale tensor (0 or 1/(1-p)) in x's dtype first: a bool * float product
        # takes torch's slow mixed-dtype path, forward and backward (2.4x the cost of the whole layer).
        scale = dropout_mask(x.shape, self.p, x.device).to(x.dtype).mul_(1.0 / (1.0 - p_drop))
        return x * scale

    def extra_repr(self) -> str:
        return f"p={self.p}"
