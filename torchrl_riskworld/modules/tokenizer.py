"""Object and ego state encoders (MLP on the current state + masked GRU over the history) and fusion.

Paper §"Object-state encoding" and §"Object-scene relational fusion": e^i, e^ego from explicit
states; x^i = fuse(e^i, v^i, s) and x^ego = fuse(e^ego, s) through one shared MLP.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP
from torchrl_riskworld.modules.quantization import plain_float
from torchrl_riskworld.modules.rssm import _gru_update


class MaskedGRU(nn.Module):
    """A GRU over a sequence that skips unobserved frames: the hidden state is carried unchanged.

    Padded frames therefore change nothing, whatever their values (they are zeroed before the
    cell so that a NaN in padding cannot reach the weights' gradients either).

    Args:
        input_dim: feature width.
        hidden_dim: hidden width.

    Shapes:
        x: [R, K, F]; mask: [R, K] bool. Returns the last hidden state [R, D].

    Examples:
        >>> import torch
        >>> gru = MaskedGRU(input_dim=3, hidden_dim=4)
        >>> gru(torch.randn(2, 5, 3), torch.ones(2, 5, dtype=torch.bool)).shape
        torch.Size([2, 4])
    """

    def __init__(self, *, input_dim: int, hidden_dim: int):
        super().__init__()
        self.hidden_dim = hidden_dim
        self.cell = nn.GRUCell(input_dim, hidden_dim)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        R, K, F = x.shape
        assert mask.shape == (R, K), (mask.shape, (R, K))
        x = x.masked_fill(~mask.unsqueeze(-1), 0.0)
        cell = self.cell
        if not plain_float(cell):  # a quantised cell (modules.quantization): no weights to read, call it
            h = x.new_zeros(R, self.hidden_dim)
            for x_k, m_k in zip(x.unbind(1), mask.unbind(1), strict=True):
                h = torch.where(m_k.unsqueeze(-1), cell(x_k, h), h)
            return h
        # The input side of every frame in one matmul; then per frame only the hidden side (nn.GRUCell's
        # arithmetic, as _gru_update does it, on these two affine maps).
        gates_x = nn.functional.linear(x, cell.weight_ih, cell.bias_ih)  # [R, K, 3 D]
        h = x.new_zeros(R, self.hidden_dim)
        for g_k, m_k in zip(
            gates_x.unbind(1), mask.unbind(1), strict=True
        ):  # unbind: indexing slows backward
            new = _gru_update(g_k, nn.functional.linear(h, cell.weight_hh, cell.bias_hh), h)
            h = torch.where(m_k.unsqueeze(-1), new, h)
        return h


class StateEncoder(nn.Module):
    """e = MLP([MLP(current state), masked-GRU(history)]), used for candidates and for the ego.

    Inputs are divided by a fixed per-feature scale first, so that metres, m/s and one-hot
    fields enter the network at comparable magnitudes.

    Args:
        feature_dim: F, input features per frame.
        hidden_dim: D, width of the GRU, the MLPs and the output.
        feature_scale: F positive numbers; feature f is divided by ``feature_scale[f]``.

    Shapes:
        state: [*B, F]; history: [*B, K, F]; history_mask: [*B, K] bool. Returns [*B, D].

    Examples:
        >>> import torch
        >>> enc = StateEncoder(feature_dim=3, hidden_dim=8, feature_scale=[1.0, 1.0, 1.0])
        >>> enc(torch.zeros(2, 5, 3), torch.zeros(2, 5, 4, 3), torch.ones(2, 5, 4, dtype=torch.bool)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(self, *, feature_dim: int, hidden_dim: int, feature_scale: Sequence[float]):
        super().__init__()
        if len(feature_scale) != feature_dim or min(feature_scale) <= 0:
            raise ValueError(f"feature_scale needs {feature_dim} positive values, got {list(feature_scale)}")
        self.feature_dim, self.hidden_dim = feature_dim, hidden_dim
        self.register_buffer("inv_scale", 1.0 / torch.tensor(feature_scale, dtype=torch.float32))
        self.current = MLP(in_dim=feature_dim, hidden_dim=hidden_dim, out_dim=hidden_dim)
        self.history = MaskedGRU(input_dim=feature_dim, hidden_dim=hidden_dim)
        self.out = MLP(in_dim=2 * hidden_dim, hidden_dim=hidden_dim, out_dim=hidden_dim)

    def forward(self, state: Tensor, history: Tensor, history_mask: Tensor) -> Tensor:
        *B, F = state.shape
        K = history.shape[-2]
        assert F == self.feature_dim, (state.shape, self.feature_dim)
        assert history.shape == (*B, K, F), (history.shape, (*B, K, F))
        assert history_mask.shape == (*B, K), (history_mask.shape, (*B, K))
        current = self.current(state * self.inv_scale)  # [*B, D]
        past = self.history(
            (history * self.inv_scale).reshape(-1, K, F),  # [R, K, F]
            history_mask.reshape(-1, K),
        ).reshape(*B, self.hidden_dim)  # [*B, D]
        return self.out(torch.cat((current, past), dim=-1))


class Fusion(nn.Module):
    """The shared fusion MLP: x^i = MLP(W_e e^i + W_v v^i + W_s s + r_obj), x^ego = MLP(W_e e^ego + W_s s +
    r_ego).

    ``r_obj`` / ``r_ego`` are learned role embeddings telling the shared MLP which token it reads.
    Visual features are layer-normalised first (backbones differ in scale).

    Args:
        hidden_dim: D, width of encodings and tokens.
        visual_dim: D_v, width of the backbone features.
        use_scene: read the scene feature s (the "w/o world features" ablation turns it off).
        use_object_visual: read the object feature v^i (needs ``use_scene``).

    Shapes:
        object_encoding: [*B, N, D]; ego_encoding: [*B, D]; scene: [*B, D_v] or None;
        object_visual: [*B, N, D_v] or None. Returns (x_objects [*B, N, D], x_ego [*B, D]).
    """

    def __init__(self, *, hidden_dim: int, visual_dim: int, use_scene: bool, use_object_visual: bool):
        super().__init__()
        if use_object_visual and not use_scene:
            raise ValueError("use_object_visual needs use_scene: both come from the world features")
        self.hidden_dim, self.visual_dim = hidden_dim, visual_dim
        self.use_scene, self.use_object_visual = use_scene, use_object_visual
        self.encoding_proj = nn.Linear(hidden_dim, hidden_dim)
        self.role = nn.Parameter(torch.zeros(2, hidden_dim))  # [ego, object]
        if use_scene:
            self.scene_proj = nn.Sequential(nn.LayerNorm(visual_dim), nn.Linear(visual_dim, hidden_dim))
        if use_object_visual:
            self.object_proj = nn.Sequential(nn.LayerNorm(visual_dim), nn.Linear(visual_dim, hidden_dim))
        self.mlp = MLP(in_dim=hidden_dim, hidden_dim=hidden_dim, out_dim=hidden_dim)

    def forward(
        self,
        object_encoding: Tensor,
        ego_encoding: Tensor,
        scene: Tensor | None = None,
        object_visual: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        *B, N, D = object_encoding.shape
        assert D == self.hidden_dim, (object_encoding.shape, self.hidden_dim)
        assert ego_encoding.shape == (*B, D), (ego_encoding.shape, (*B, D))
        x_obj = self.encoding_proj(object_encoding) + self.role[1]  # [*B, N, D]
        x_ego = self.encoding_proj(ego_encoding) + self.role[0]  # [*B, D]
        if self.use_scene:
            assert scene is not None and scene.shape == (*B, self.visual_dim), (
                None if scene is None else scene.shape,
                (*B, self.visual_dim),
            )
            s = self.scene_proj(scene)  # [*B, D]
            x_obj = x_obj + s.unsqueeze(-2)
            x_ego = x_ego + s
        if self.use_object_visual:
            assert object_visual is not None and object_visual.shape == (*B, N, self.visual_dim), (
                None if object_visual is None else object_visual.shape,
                (*B, N, self.visual_dim),
            )
            x_obj = x_obj + self.object_proj(object_visual)
        return self.mlp(x_obj), self.mlp(x_ego)
