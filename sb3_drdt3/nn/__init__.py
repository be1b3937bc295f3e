"""Networks of DRDT3: the TTT-Linear layer, sequence blocks, the DT3 network, the noise approximator and
the diffusion refiner."""

from .attention import CausalSelfAttention
from .blocks import MLP, AttentionMambaBlock, AttentionTTTBlock, GPTBlock
from .diffusion import DiffusionRefiner, vp_beta_schedule
from .dropout import Dropout
from .dt3 import DT3Network
from .mamba import MambaLayer
from .noise_approximator import NoiseApproximator
from .ttt import TTTLinear
from .utils import num_parameters

__all__ = [
    "MLP",
    "DT3Network",
    "AttentionMambaBlock",
    "AttentionTTTBlock",
    "CausalSelfAttention",
    "DiffusionRefiner",
    "Dropout",
    "GPTBlock",
    "MambaLayer",
    "NoiseApproximator",
    "TTTLinear",
    "num_parameters",
    "vp_beta_schedule",
]
