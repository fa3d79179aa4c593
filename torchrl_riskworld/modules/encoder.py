"""From explicit states and visual features to relation-aware object tokens x̃."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_riskworld.modules.relation import RelationAttention
from torchrl_riskworld.modules.tokenizer import Fusion, StateEncoder


class ObjectTokenEncoder(nn.Module):
    """Encode candidates and ego, fuse with scene/object features, relate them: x̃ = RelAttn([x^ego, x^i], [1,
    ν^i]).

    Only valid candidates are encoded: each row's valid candidates are moved to the front and the
    candidate axis is cut to the largest valid count of the batch before fusion and relation
    attention (all permutation-equivariant over candidates), and the object state encoder runs on
    the valid rows alone. No value of a padded candidate, NaN included, can reach a valid output,
    and the padded tokens are zero.

    With :attr:`dense` set (``RiskWorldModel.set_dense``, for ``torch.compile``) every candidate slot
    is encoded instead, padding zeroed on entry and on exit: fixed shapes, no host sync, the same
    valid tokens to float tolerance (attention masks the padded keys out either way).

    Args:
        object_encoder: :class:`StateEncoder` over ``OBJECT_STATE_FIELDS``.
        ego_encoder: :class:`StateEncoder` over ``EGO_STATE_FIELDS`` (same output width).
        fusion: :class:`Fusion`.
        relation: :class:`RelationAttention`, or None for the "w/o relation attention" ablation.

    Shapes:
        object_state: [*B, N, F_obj]; object_history: [*B, N, K, F_obj]; object_history_mask: [*B, N, K];
        object_mask: [*B, N]; ego_state: [*B, F_ego]; ego_history: [*B, K, F_ego]; ego_history_mask: [*B, K];
        scene: [*B, D_v] or None; object_visual: [*B, N, D_v] or None. Returns [*B, N, D].
    """

    def __init__(
        self,
        *,
        object_encoder: StateEncoder,
        ego_encoder: StateEncoder,
        fusion: Fusion,
        relation: RelationAttention | None,
    ):
        super().__init__()
        if (
            object_encoder.hidden_dim != ego_encoder.hidden_dim
            or object_encoder.hidden_dim != fusion.hidden_dim
        ):
            raise ValueError("object encoder, ego encoder and fusion must share hidden_dim")
        self.object_encoder, self.ego_encoder = object_encoder, ego_encoder
        self.fusion, self.relation = fusion, relation
        self.hidden_dim = fusion.hidden_dim
        self.dense = False  # encode every slot (masked) instead of the valid ones: see the class docstring

    def forward(
        self,
        object_state: Tensor,
        object_history: Tensor,
        object_history_mask: Tensor,
        object_mask: Tensor,
        ego_state: Tensor,
        ego_history: Tensor,
        ego_history_mask: Tensor,
        scene: Tensor | None = None,
        object_visual: Tensor | None = None,
    ) -> Tensor:
        *B, N, _ = object_state.shape
        assert object_mask.shape == (*B, N), (object_mask.shape, (*B, N))
        if self.dense:
            # Padding may hold NaN: zeroed before any arithmetic, so that neither the valid outputs
            # nor the weights' gradients can see it (a 0 weight times NaN is NaN).
            padded = ~object_mask.unsqueeze(-1)  # [*B, N, 1]
            object_state = object_state.masked_fill(padded, 0.0)
            object_history = object_history.masked_fill(padded.unsqueeze(-1), 0.0)  # [*B, N, K, F_obj]
            return self._tokens(
                object_state,
                object_history,
                object_history_mask,
                object_mask,
                ego_state,
                ego_history,
                ego_history_mask,
                scene,
                object_visual,
            )
        count = int(object_mask.sum(-1).max()) if object_mask.numel() else 0
        if 0 < count < N:
            # Valid candidates to the front of each row and the rest cut off: every stage below is
            # permutation-equivariant over candidates, so only the cost changes, not the tokens.
            order = torch.sort((~object_mask).to(torch.uint8), dim=-1, stable=True).indices[
                ..., :count
            ]  # [*B, N']

            def take(x: Tensor) -> Tensor:  # [*B, N, ...] -> [*B, N', ...] at the valid candidates
                index = order.view(*order.shape, *(1,) * (x.dim() - len(B) - 1))
                return x.gather(len(B), index.expand(*order.shape, *x.shape[len(B) + 1 :]))

            compact = self._tokens(
                take(object_state),
                take(object_history),
                take(object_history_mask),
                take(object_mask),
                ego_state,
                ego_history,
                ego_history_mask,
                scene,
                None if object_visual is None else take(object_visual),
            )
            tokens = compact.new_zeros(*B, N, compact.shape[-1])
            return tokens.scatter_(len(B), order.unsqueeze(-1).expand_as(compact), compact)
        return self._tokens(
            object_state,
            object_history,
            object_history_mask,
            object_mask,
            ego_state,
            ego_history,
            ego_history_mask,
            scene,
            object_visual,
        )

    def _tokens(
        self,
        object_state,
        object_history,
        object_history_mask,
        object_mask,
        ego_state,
        ego_history,
        ego_history_mask,
        scene,
        object_visual,
    ) -> Tensor:
        valid = object_mask.unsqueeze(-1)  # [*B, N, 1]
        if object_visual is not None:
            object_visual = object_visual.masked_fill(~valid, 0.0)
        e_obj = self._encode_valid(
            object_state, object_history, object_history_mask, object_mask
        )  # [*B, N, D]
        e_ego = self.ego_encoder(ego_state, ego_history, ego_history_mask)  # [*B, D]
        x_obj, x_ego = self.fusion(e_obj, e_ego, scene, object_visual)
        if self.relation is not None:
            tokens = torch.cat((x_ego.unsqueeze(-2), x_obj), dim=-2)  # [*B, 1 + N, D]
            mask = torch.cat(
                (object_mask.new_ones(*object_mask.shape[:-1], 1), object_mask), dim=-1
            )  # [*B, 1 + N]
            x_obj = self.relation(tokens, mask)[..., 1:, :]
        return x_obj.masked_fill(~valid, 0.0)

    def _encode_valid(self, state: Tensor, history: Tensor, history_mask: Tensor, mask: Tensor) -> Tensor:
        """The object encoder on the valid candidates only: [*B, N, ...] -> [*B, N, D], zero for padding."""
        if self.dense:  # every slot, padding (zeroed by forward) set to zero after
            return self.object_encoder(state, history, history_mask).masked_fill(~mask.unsqueeze(-1), 0.0)
        if bool(mask.all()):
            return self.object_encoder(state, history, history_mask)
        packed = self.object_encoder(state[mask], history[mask], history_mask[mask])  # [R, D]
        encoding = packed.new_zeros(*mask.shape, packed.shape[-1])
        encoding[mask] = packed
        return encoding
