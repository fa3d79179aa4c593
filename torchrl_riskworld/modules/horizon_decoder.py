"""The "w/o future rollout" ablation: per-horizon features decoded from x̃ without recurrence."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP


class MultiHorizonDecoder(nn.Module):
    """h_k = MLP(W x̃ + E_k) for k = 1..H, with learned horizon embeddings E_k.

    Replaces :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout` in the ablation that
    removes the latent rollout: the same heads read its outputs, but no state evolves.
    Padded candidates' outputs are zero.

    Args:
        token_dim: D, width of x̃.
        belief_dim: width of the per-horizon features (the heads' input).
        hidden_dim: width of the MLP.
        horizon: H.

    Shapes:
        token: [*B, N, D]; mask: [*B, N] bool. Returns belief [*B, N, H, D_h].

    Examples:
        >>> import torch
        >>> dec = MultiHorizonDecoder(token_dim=5, belief_dim=6, hidden_dim=8, horizon=3)
        >>> dec(torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)).shape
        torch.Size([2, 4, 3, 6])
    """

    def __init__(self, *, token_dim: int, belief_dim: int, hidden_dim: int, horizon: int):
        super().__init__()
        self.token_dim, self.belief_dim, self.horizon = token_dim, belief_dim, horizon
        self.proj = nn.Linear(token_dim, hidden_dim)
        self.horizon_embedding = nn.Parameter(torch.randn(horizon, hidden_dim) * 0.02)
        self.mlp = MLP(in_dim=hidden_dim, hidden_dim=hidden_dim, out_dim=belief_dim)

    def forward(self, token: Tensor, mask: Tensor) -> Tensor:
        *B, N, D = token.shape
        assert D == self.token_dim, (token.shape, self.token_dim)
        assert mask.shape == (*B, N), (mask.shape, (*B, N))
        x = self.proj(token).unsqueeze(-2) + self.horizon_embedding  # [*B, N, H, hidden]
        return torch.tanh(self.mlp(x)).masked_fill(~mask[..., None, None], 0.0)
