"""The training fast path on a CUDA GPU (skipped without one).

On a GPU machine ``benchmarks/gpu_check.sh`` runs this file, and ``tests/test_precision.py`` with
``SB3_DRDT3_TEST_DEVICE=cuda``. The CPU suite covers the same options' numerics; what only a GPU can
show is here: a training step that never waits for the GPU (no host synchronisation: no ``.item()``,
no data-dependent shapes, batches copied asynchronously from pinned memory), with its results left on
the device, and TTT's dual form equal to its primal loop on the GPU's kernels.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from test_precision import Box5Env, fixed_buffer

from sb3_drdt3 import DRDT3, DT, DT3
from sb3_drdt3.nn.ttt import TTTLinear

pytestmark = pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")


def make(cls, precision: str, compile: bool):
    return cls("MlpSeqPolicy", Box5Env(), dataset=fixed_buffer(), batch_size=64, context_len=4, learning_rate=1e-3,
               warmup_steps=10, seed=0, precision=precision, compile=compile, device="cuda",
               policy_kwargs=dict(embed_dim=32, n_heads=2, dropout=0.1))


@pytest.mark.parametrize("compile", [False, True])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("cls", [DT, DT3, DRDT3])
def test_training_step_never_synchronises_with_the_host(cls, precision, compile):
    model = make(cls, precision, compile)
    model.setup_dataset()
    buffer = model._get_buffer()
    model.train_step(buffer)  # first step: compiles, allocates
    th.cuda.synchronize()
    before = [p.detach().clone() for p in model.policy.parameters()]
    th.cuda.set_sync_debug_mode("error")  # any synchronising CUDA call in the step raises
    try:
        outs = [model.train_step(buffer) for _ in range(3)]
    finally:
        th.cuda.set_sync_debug_mode("default")
    for out in outs:
        for name, value in out.items():
            if isinstance(value, th.Tensor):
                assert value.device.type == "cuda", name
    assert all(np.isfinite(float(v)) for v in outs[-1].values())
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters()))  # it did train


@pytest.mark.parametrize("inner", ["ln_residual", "wx"])
def test_ttt_dual_form_equals_primal_loop_on_the_gpu(inner):
    th.manual_seed(0)
    layer = TTTLinear(32, 4, mini_batch_size=8, inner=inner).cuda()
    with th.no_grad():
        layer.lr_bias.fill_(2.0)  # inner steps large enough to matter
    x = th.randn(4, 13, 32, device="cuda")
    mask = th.ones(4, 13, dtype=th.bool, device="cuda")
    mask[1, :3] = False  # one left-padded row
    with th.no_grad():
        dual, primal = layer(x, mask, form="dual"), layer(x, mask, form="primal")
        layer.lr_bias.fill_(-1e4)
        frozen = layer(x, mask, form="dual")
    th.testing.assert_close(dual[mask], primal[mask], atol=1e-4, rtol=1e-4)
    assert (dual - frozen)[mask].abs().max() > 1e-3  # the inner updates change the output
