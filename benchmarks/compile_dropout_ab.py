"""How ``compile=True`` draws dropout masks on CPU: a one-process A/B of the compiled DRDT3 training step.

Variants of the masks inside the compiled graph (every model compiles with inductor's
``fallback_random``, as ``compile=True`` does on CPU), each timed against the eager bf16 step in the
same process, all alternating within each round:

- ``randint``: the library's choice (``sb3_drdt3.nn.dropout.traceable_dropout_mask``: 64 random bits
  per four elements, drawn out of place with ``torch.randint``, compared and scaled inside the fused
  kernels);
- ``randint32``: the same rule from 32 random bits per two elements (the choice before session 5);
- ``randint+explicit``: the library's mask, and an explicit softmax attention whose attention dropout
  uses it too (in place of SDPA's Bernoulli dropout);
- ``F.dropout``: torch's own dropout (a Bernoulli draw per element);
- ``hash``: a counter-based hash mask (murmur3's finaliser twice over the element index, keyed by two
  seeds): pure elementwise work inductor can fuse;
- ``hash+explicit``: the hash mask and an explicit softmax attention whose attention dropout uses it
  too (in place of SDPA's Bernoulli dropout).

Prints CPU ms per step and the ratio to eager bf16. Usage::

    OMP_NUM_THREADS=1 python benchmarks/compile_dropout_ab.py [--rounds 10] [--model DRDT3]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from sb3_drdt3.nn import attention as attention_module  # noqa: E402
from sb3_drdt3.nn import dropout as dropout_module  # noqa: E402

DATASET = "d4rl-local/hopper/medium-v0"
MASK32 = 0xFFFFFFFF


def fmix32(h: torch.Tensor) -> torch.Tensor:
    h = h ^ (h >> 16)
    h = (h * 0x85EBCA6B) & MASK32
    h = h ^ (h >> 13)
    h = (h * 0xC2B2AE35) & MASK32
    return h ^ (h >> 16)


def hash_mask(shape: torch.Size, p: float, device) -> torch.Tensor:
    seeds = torch.randint(0, 2**32, (2,), dtype=torch.int64, device=device)
    index = torch.arange(shape.numel(), dtype=torch.int64, device=device)
    return (fmix32(fmix32(index ^ seeds[0]) ^ seeds[1]) >= round(p * 2**32)).view(shape)


VARIANTS = ("randint", "randint32", "randint+explicit", "F.dropout", "hash", "hash+explicit")
library_forward = dropout_module.Dropout.forward
library_attend = attention_module.CausalSelfAttention._attend


def int32_mask(shape: torch.Size, p: float, device) -> torch.Tensor:
    """The library's rule from 32 random bits per two elements, drawn out of place."""
    bits = torch.randint(-(2**31), 2**31 - 1, ((shape.numel() + 1) // 2,), dtype=torch.int32, device=device)
    return dropout_module._keep_mask(bits, shape, p)


def dropout_forward(self, x: torch.Tensor) -> torch.Tensor:
    variant = getattr(self, "variant", "randint")
    if not (self.training and self.p > 0.0 and torch.compiler.is_compiling()) or variant in ("randint", "randint+explicit"):
        return library_forward(self, x)
    if variant == "F.dropout":
        return F.dropout(x, self.p, training=True)
    if variant == "randint32":
        return x * int32_mask(x.shape, self.p, x.device).to(x.dtype) * (1.0 / (1.0 - self.p))
    return x * hash_mask(x.shape, self.p, x.device).to(x.dtype) * (1.0 / (1.0 - self.p))


def attend(self, q, k, v, mask, p):
    variant = getattr(self, "variant", "")
    if not (variant.endswith("+explicit") and p > 0.0 and torch.compiler.is_compiling()):
        return library_attend(self, q, k, v, mask, p)
    if mask is None:
        mask = torch.ones(q.shape[0], q.shape[-2], dtype=torch.bool, device=q.device)
    scores = (q @ k.transpose(-1, -2)) * (q.shape[-1] ** -0.5)
    weights = torch.softmax(scores.masked_fill(~self._attn_mask(mask.bool()), float("-inf")), dim=-1)
    mask_fn = dropout_module.traceable_dropout_mask if variant.startswith("randint") else hash_mask
    keep = mask_fn(weights.shape, p, weights.device)
    weights = weights * keep.to(weights.dtype) * (1.0 / (1.0 - p))
    return weights @ v


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="DRDT3", choices=["DT", "DT3", "DRDT3"])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    args = parser.parse_args()
    import gymnasium as gym

    import sb3_drdt3
    from sb3_drdt3.data import load_trajectories

    dropout_module.Dropout.forward = dropout_forward
    attention_module.CausalSelfAttention._attend = attend
    torch.set_num_threads(1)
    buffer = load_trajectories(DATASET, seed=0)
    variants = ["eager", *args.variants]
    models = {}
    for variant in variants:
        model = getattr(sb3_drdt3, args.model)(
            "MlpSeqPolicy", gym.make("Hopper-v5"), dataset=buffer, batch_size=256, context_len=6,
            learning_rate=3e-4, warmup_steps=100, seed=0, target_return=3600, device="cpu", precision="bf16",
            compile=variant != "eager", policy_kwargs=dict(embed_dim=128, n_layers=1, dropout=0.1))
        model.setup_dataset()
        for module in model.policy.modules():
            if isinstance(module, (dropout_module.Dropout, attention_module.CausalSelfAttention)):
                module.variant = variant
        t0 = time.perf_counter()
        model.train_step(buffer)
        model.train_step(buffer)
        print(f"{variant}: first two steps {time.perf_counter() - t0:.0f} s", flush=True)
        models[variant] = model
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.rounds):
        for variant, model in models.items():
            c0 = time.process_time()
            model.train_step(buffer)
            times[variant].append(time.process_time() - c0)
    eager = float(np.median(times["eager"]))
    print(f"{args.model}, batch 256, bf16, load {os.getloadavg()[0]:.1f}: CPU ms per training step (median of "
          f"{args.rounds}), ratio to the eager bf16 step")
    for variant in variants:
        ms = 1000 * float(np.median(times[variant]))
        print(f"  {variant:14s} {ms:7.1f} ms  {eager * 1000 / ms:.2f}x")


if __name__ == "__main__":
    main()
