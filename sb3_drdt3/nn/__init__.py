"""Networks of DRDT3: the TTT-Linear layer, sequence blocks, the DT3 model and the diffusion refiner."""

from .attention import CausalSelfAttention
from .blocks import MLP, AttentionMambaBlock, AttentionTTTBlock, GPTBlock
from .diffusion import (
    DiffusionRefiner,
    GatedMLPNoiseApproximator,
    MLPNoiseApproximator,
    NoiseApproximator,
    vp_beta_schedule,
)
from .dropout import Dropout
from .dt3 import DT3
from .mamba import MambaLayer
from .ttt import TTTLinear
from .utils import num_parameters

__all__ = [
    "MLP",
    "DT3",
    "AttentionMambaBlock",
    "AttentionTTTBlock",
    "CausalSelfAttention",
    "DiffusionRefiner",
    "Dropout",
    "GPTBlock",
    "GatedMLPNoiseApproximator",
    "MLPNoiseApproximator",
    "MambaLayer",
    "NoiseApproximator",
    "TTTLinear",
    "num_parameters",
    "vp_beta_schedule",
]
