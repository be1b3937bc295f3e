"""Parameter budget at Hopper sizes (obs 11, act 3, K=6, embed 128, 1 layer), checked against closed forms.

Run with ``-s`` to see the table next to the paper's counts.
"""

import math

import pytest

from sb3_drdt3.nn import DiffusionRefiner, DT3Network, num_parameters

OBS, ACT, K, D, T = 11, 3, 6, 128, 1000


def embeddings() -> int:
    return (1 + 1) * D + (OBS + 1) * D + (ACT + 1) * D + T * D + 2 * D  # + embedding LN


def head() -> int:
    return 2 * D + D * ACT + ACT  # final LN + action head


def attention() -> int:
    return 4 * D * D + 4 * D


def ttt(heads: int = 1, chunk: int = 3 * K) -> int:
    d = D // heads
    return 4 * D * D + heads * d * d + heads * d + heads * D + heads + chunk + 2 * heads * d + 2 * D


def mamba(n_state: int = 16, conv: int = 4) -> int:
    E, R = 2 * D, math.ceil(D / 16)
    return D * 2 * E + E * conv + E + E * (R + 2 * n_state) + R * E + E + E * n_state + E + E * D


def mlp() -> int:
    return (D * 4 * D + 4 * D) + (4 * D * D + D)


def gpt_block() -> int:
    return 2 * D + attention() + 2 * D + mlp()


def refiner(hidden: int = 64, expansion: int = 2, freq: int = 16) -> int:
    H, M = hidden, expansion * hidden
    cond = (freq + ACT) * H + H + H * H + H
    block = (H * 3 * H + 3 * H) + 2 * (H * M + M) + (M * H + H)
    final = (H * 2 * H + 2 * H) + (H * ACT + ACT)
    return cond + (ACT * H + H) + block + final


EXPECTED = {
    "attention_ttt": embeddings() + attention() + 2 * D + ttt() + 2 * D + head(),
    "gpt": embeddings() + gpt_block() + head(),
    "attention_mamba": embeddings() + attention() + 2 * D + mamba() + 2 * D + head(),
}
PAPER = {"attention_ttt": ("DT3 234.6K", "DRDT3 235K"), "gpt": ("DT 226.8K", "w/ GPT-2 218K"),
         "attention_mamba": ("-", "w/ Attention-Mamba 329K")}  # fmt: skip


@pytest.mark.parametrize("sequence_model", list(EXPECTED))
def test_parameter_counts_match_closed_form(sequence_model):
    model = DT3Network(OBS, ACT, context_len=K, embed_dim=D, n_layers=1, n_heads=1, max_timestep=T,
                sequence_model=sequence_model)  # fmt: skip
    ref = DiffusionRefiner(ACT)
    assert model.num_parameters() == EXPECTED[sequence_model]
    assert num_parameters(ref) == refiner()
    if sequence_model == "attention_ttt":  # the option beyond the paper: + GPT-2's MLP and its Add & Norm
        with_mlp = DT3Network(OBS, ACT, context_len=K, embed_dim=D, n_layers=1, n_heads=1, max_timestep=T,
                              block_mlp=True)  # fmt: skip
        assert with_mlp.num_parameters() == EXPECTED[sequence_model] + mlp() + 2 * D
    seq, full = model.num_parameters(), model.num_parameters() + num_parameters(ref)
    print(
        f"\n[{sequence_model:>15}] sequence model alone {seq / 1e3:6.1f}K | + refiner {full / 1e3:6.1f}K "
        f"(refiner {num_parameters(ref) / 1e3:.1f}K, timestep table {T * D / 1e3:.1f}K) | paper: "
        + " / ".join(PAPER[sequence_model])
    )
