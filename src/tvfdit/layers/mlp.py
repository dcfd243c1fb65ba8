"""Feed-forward block: Linear -> activation -> Linear."""

from __future__ import annotations

import torch
from torch import nn

from tvfdit.layers.activations import make_activation


class Mlp(nn.Module):
    def __init__(
        self,
        dim: int,
        hidden: int,
        activation: str = "leaky_gelu",
        leaky_slope: float = 0.01,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = make_activation(activation, leaky_slope)
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(self.act(self.fc1(x))))
