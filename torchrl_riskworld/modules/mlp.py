"""The multilayer perceptron every RiskWorld block is built from."""

from __future__ import annotations

from torch import Tensor, nn


class MLP(nn.Module):
    """Linear layers with LayerNorm + SiLU between them (none after the last).

    Args:
        in_dim: input width.
        hidden_dim: width of every hidden layer.
        out_dim: output width.
        num_layers: number of linear layers (>= 1; 1 is a single linear map).

    Shapes:
        x: [*, in_dim] -> [*, out_dim].

    Examples:
        >>> import torch
        >>> MLP(in_dim=3, hidden_dim=8, out_dim=2)(torch.zeros(5, 3)).shape
        torch.Size([5, 2])
    """

    def __init__(self, *, in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 2):
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.in_dim, self.out_dim = in_dim, out_dim
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(num_layers - 1):
            layers += [nn.Linear(width, hidden_dim), nn.LayerNorm(hidden_dim), nn.SiLU()]
            width = hidden_dim
        layers.append(nn.Linear(width, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        assert x.shape[-1] == self.in_dim, (x.shape, self.in_dim)
        return self.net(x)
