import pytest
import torch

from torchrl_riskworld.modules.encoder import ObjectTokenEncoder
from torchrl_riskworld.modules.relation import RelationAttention
from torchrl_riskworld.modules.tokenizer import Fusion, MaskedGRU, StateEncoder


def test_masked_gru_skips_unobserved_frames():
    torch.manual_seed(0)
    gru = MaskedGRU(input_dim=3, hidden_dim=5)
    observed = torch.randn(1, 3, 3)
    # The same three observations, with unobserved frames (holding garbage and NaN) in between.
    x = torch.full((1, 6, 3), float("nan"))
    x[0, [1, 3, 4]] = observed[0]
    x[0, 0] = 1e6
    mask = torch.tensor([[False, True, False, True, True, False]])
    compact = gru(observed, torch.ones(1, 3, dtype=torch.bool))
    torch.testing.assert_close(gru(x, mask), compact)


def test_masked_gru_nan_in_padding_gives_finite_gradients():
    gru = MaskedGRU(input_dim=2, hidden_dim=3)
    x = torch.randn(2, 4, 2)
    x[:, 0] = float("nan")
    mask = torch.tensor([[False, True, True, True], [False, False, True, True]])
    gru(x, mask).sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in gru.parameters())


def test_masked_gru_no_observation_is_zero():
    gru = MaskedGRU(input_dim=2, hidden_dim=3)
    assert gru(torch.randn(2, 4, 2), torch.zeros(2, 4, dtype=torch.bool)).abs().sum() == 0


@pytest.mark.parametrize("batch", [[3], [2, 3]])
def test_state_encoder_shapes(batch):
    enc = StateEncoder(feature_dim=4, hidden_dim=8, feature_scale=[1.0, 2.0, 3.0, 4.0])
    out = enc(torch.randn(*batch, 4), torch.randn(*batch, 5, 4), torch.ones(*batch, 5, dtype=torch.bool))
    assert out.shape == (*batch, 8)


def test_state_encoder_scale_is_applied():
    enc = StateEncoder(feature_dim=2, hidden_dim=4, feature_scale=[10.0, 1.0])
    same = StateEncoder(feature_dim=2, hidden_dim=4, feature_scale=[1.0, 1.0])
    same.load_state_dict({k: v for k, v in enc.state_dict().items() if k != "inv_scale"}, strict=False)
    state, history = torch.tensor([[10.0, 1.0]]), torch.tensor([[[10.0, 1.0]]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    torch.testing.assert_close(
        enc(state, history, mask),
        same(state / torch.tensor([10.0, 1.0]), history / torch.tensor([10.0, 1.0]), mask),
    )


def test_state_encoder_rejects_bad_scale_and_shapes():
    with pytest.raises(ValueError, match="feature_scale"):
        StateEncoder(feature_dim=2, hidden_dim=4, feature_scale=[1.0])
    enc = StateEncoder(feature_dim=2, hidden_dim=4, feature_scale=[1.0, 1.0])
    with pytest.raises(AssertionError):
        enc(torch.randn(3, 2), torch.randn(3, 5, 3), torch.ones(3, 5, dtype=torch.bool))


def test_fusion_switches():
    e_obj, e_ego = torch.randn(2, 4, 8), torch.randn(2, 8)
    scene, visual = torch.randn(2, 6), torch.randn(2, 4, 6)
    full = Fusion(hidden_dim=8, visual_dim=6, use_scene=True, use_object_visual=True)
    x_obj, x_ego = full(e_obj, e_ego, scene, visual)
    assert x_obj.shape == (2, 4, 8) and x_ego.shape == (2, 8)
    blind = Fusion(hidden_dim=8, visual_dim=6, use_scene=False, use_object_visual=False)
    assert not any("scene" in name or "object_proj" in name for name, _ in blind.named_parameters())
    blind(e_obj, e_ego)  # no features needed
    with pytest.raises(ValueError, match="use_scene"):
        Fusion(hidden_dim=8, visual_dim=6, use_scene=False, use_object_visual=True)
    with pytest.raises(AssertionError):
        full(e_obj, e_ego, None, visual)


def test_token_encoder_encodes_valid_candidates_only():
    torch.manual_seed(0)
    D, F, K = 8, 5, 3
    encoder = ObjectTokenEncoder(
        object_encoder=StateEncoder(feature_dim=F, hidden_dim=D, feature_scale=[1.0] * F),
        ego_encoder=StateEncoder(feature_dim=2, hidden_dim=D, feature_scale=[1.0, 1.0]),
        fusion=Fusion(hidden_dim=D, visual_dim=4, use_scene=False, use_object_visual=False),
        relation=None,
    )
    state, history = torch.randn(2, 4, F), torch.randn(2, 4, K, F)
    history_mask = torch.rand(2, 4, K) > 0.3
    mask = torch.tensor([[True, False, True, False], [False, True, True, True]])
    packed = encoder._encode_valid(state, history, history_mask, mask)
    dense = encoder.object_encoder(state, history, history_mask)  # the reference: every row
    torch.testing.assert_close(packed[mask], dense[mask])
    assert (packed[~mask] == 0).all()
    calls = []
    encoder.object_encoder.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    encoder._encode_valid(state, history, history_mask, mask)
    assert calls == [int(mask.sum())]  # one pass over the 5 valid rows, none over padding


@pytest.mark.parametrize("with_relation", [True, False])
def test_token_encoder_compacts_candidates_without_changing_tokens(with_relation):
    torch.manual_seed(0)
    D, F, K = 8, 5, 3
    encoder = ObjectTokenEncoder(
        object_encoder=StateEncoder(feature_dim=F, hidden_dim=D, feature_scale=[1.0] * F),
        ego_encoder=StateEncoder(feature_dim=2, hidden_dim=D, feature_scale=[1.0, 1.0]),
        fusion=Fusion(hidden_dim=D, visual_dim=4, use_scene=True, use_object_visual=True),
        relation=RelationAttention(dim=D, num_heads=2) if with_relation else None,
    )
    B, N = 3, 6
    mask = torch.tensor(
        [
            [False, True, False, True, False, False],
            [True, False, False, False, False, True],
            [False, False, False, False, False, False],
        ]
    )
    inputs = (
        torch.randn(B, N, F),
        torch.randn(B, N, K, F),
        torch.rand(B, N, K) > 0.3,
        mask,
        torch.randn(B, 2),
        torch.randn(B, K, 2),
        torch.ones(B, K, dtype=torch.bool),
        torch.randn(B, 4),
        torch.randn(B, N, 4),
    )
    compact = encoder(*inputs)  # 2 of 6 candidates per row at most: the axis is cut to 2
    dense = encoder._tokens(*inputs)  # the reference: every candidate slot
    torch.testing.assert_close(compact, dense)
    assert (compact[~mask] == 0).all()


def _reference_masked_gru(gru, x, mask):
    # The plain definition: nn.GRUCell frame by frame, the hidden state carried over unobserved frames.
    x = x.masked_fill(~mask.unsqueeze(-1), 0.0)
    h = x.new_zeros(x.shape[0], gru.hidden_dim)
    for k in range(x.shape[1]):
        h = torch.where(mask[:, k, None], gru.cell(x[:, k], h), h)
    return h


def test_masked_gru_equals_the_gru_cell_loop_with_gradients():
    torch.manual_seed(0)
    gru = MaskedGRU(input_dim=6, hidden_dim=16)
    x, mask = torch.randn(9, 7, 6), torch.rand(9, 7) > 0.3
    grads = []
    for fn in (gru, lambda x_, m_: _reference_masked_gru(gru, x_, m_)):
        gru.zero_grad()
        x_ = x.clone().requires_grad_()
        out = fn(x_, mask)
        (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
        grads.append((out.detach(), x_.grad, *(p.grad.clone() for p in gru.parameters())))
    for fast, reference in zip(*grads, strict=True):
        torch.testing.assert_close(fast, reference)
