"""Building blocks and the initialisation of the original implementation."""

from __future__ import annotations

import math

import torch
from torch import nn

TANH_GAIN = 5.0 / 3.0  # torch.nn.init.calculate_gain("tanh")


def init_weights(module: nn.Module) -> None:
    """Orthogonal init, gain 5/3 for Linear/Conv layers and 1 for recurrent weights, zero biases."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d)):
            nn.init.orthogonal_(m.weight, gain=TANH_GAIN)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.GRUCell, nn.GRU, nn.LSTMCell, nn.LSTM)):
            for name, p in m.named_parameters():
                if "weight" in name:
                    nn.init.orthogonal_(p, gain=1.0)
                else:
                    nn.init.zeros_(p)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int | None = None, out_act: bool = False) -> nn.Sequential:
    """Linear-tanh stack; a final Linear to out_dim when given (tanh after it if out_act)."""
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.Tanh()]
        d = h
    if out_dim is not None:
        layers.append(nn.Linear(d, out_dim))
        if out_act:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class ActionSequenceEncoder(nn.Module):
    """Encodes n actions (B, n, act) with time as input channels: two Conv1d over the action
    dimensions (kernel 3, stride 1, padding 1, 5 filters each, ReLU), flatten, Linear -> out."""

    def __init__(self, n: int, act_dim: int, filters: tuple[int, ...] = (5, 5), kernel: int = 3, out_dim: int = 64):
        super().__init__()
        layers, c = [], n
        for f in filters:
            layers += [nn.Conv1d(c, f, kernel, stride=1, padding=kernel // 2), nn.ReLU()]
            c = f
        self.conv = nn.Sequential(*layers)
        self.out = nn.Linear(c * act_dim, out_dim)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.out(self.conv(actions).flatten(1))


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (-0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
