"""Building blocks: one small concept per file."""

from tvfdit.layers.activations import LeakyGELU, make_activation
from tvfdit.layers.adaln import modulate, timestep_embedding
from tvfdit.layers.attention import Attention
from tvfdit.layers.mlp import Mlp
from tvfdit.layers.norms import GatedRMSNorm, RMSNorm

__all__ = [
    "Attention",
    "GatedRMSNorm",
    "LeakyGELU",
    "Mlp",
    "RMSNorm",
    "make_activation",
    "modulate",
    "timestep_embedding",
]
