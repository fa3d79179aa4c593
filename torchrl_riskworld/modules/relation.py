"""Masked relation attention over [ego, objects] (paper: RelAttn)."""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP


class RelationAttention(nn.Module):
    """One pre-norm transformer block: masked multi-head self-attention, then a feed-forward MLP.

    A token attends only to valid tokens (``mask`` True). A row with no valid token at all
    (possible only when the caller masks the ego too) passes through unchanged instead of
    producing NaN. Outputs at masked positions are finite but meaningless. No token (S = 0) or no
    row (a batch of 0) gives an empty output of the same shape.

    Args:
        dim: D, token width.
        num_heads: attention heads (D must be divisible by it).

    Shapes:
        tokens: [*B, S, D]; mask: [*B, S] bool. Returns [*B, S, D].

    Examples:
        >>> import torch
        >>> attn = RelationAttention(dim=8, num_heads=2)
        >>> attn(torch.randn(3, 5, 8), torch.tensor([True, True, False, True, False]).expand(3, 5)).shape
        torch.Size([3, 5, 8])
    """

    def __init__(self, *, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.dim, self.num_heads = dim, num_heads
        self.norm_attn = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = MLP(in_dim=dim, hidden_dim=2 * dim, out_dim=dim)

    def forward(self, tokens: Tensor, mask: Tensor) -> Tensor:
        *B, S, D = tokens.shape
        assert D == self.dim, (tokens.shape, self.dim)
        assert mask.shape == (*B, S), (mask.shape, (*B, S))
        R = math.prod(B)  # rows; not -1 in the reshapes: with S = 0 or R = 0 it would be ambiguous
        x = tokens.reshape(R, S, D)  # [R, S, D]
        m = mask.reshape(R, S)  # [R, S]
        any_valid = m.any(-1)  # [R]
        # An all-masked row would softmax over nothing: let it attend everywhere, then drop the update.
        key_mask = m | ~any_valid.unsqueeze(-1)
        q, k, v = self.qkv(self.norm_attn(x)).chunk(3, dim=-1)  # 3 × [R, S, D]
        heads = (R, S, self.num_heads, D // self.num_heads)
        q, k, v = (t.reshape(heads).transpose(1, 2) for t in (q, k, v))  # [R, h, S, D/h]
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask[:, None, None, :])
        attended = attended.transpose(1, 2).reshape(R, S, D)  # [R, S, D]
        x = x + self.proj(attended) * any_valid[:, None, None]
        x = x + self.ff(self.norm_ff(x)) * any_valid[:, None, None]
        return x.reshape(*B, S, D)
