import torch

from torchrl_riskworld.modules.relation import RelationAttention


def test_masked_tokens_do_not_reach_valid_outputs():
    torch.manual_seed(0)
    attn = RelationAttention(dim=8, num_heads=2)
    tokens = torch.randn(2, 5, 8)
    mask = torch.tensor([[True, True, False, True, False], [True, False, False, False, False]])
    out = attn(tokens, mask)
    garbage = tokens.clone()
    garbage[~mask] = torch.randn(int((~mask).sum()), 8) * 100
    torch.testing.assert_close(attn(garbage, mask)[mask], out[mask])


def test_all_masked_row_passes_through_without_nan():
    attn = RelationAttention(dim=8, num_heads=4)
    tokens = torch.randn(3, 4, 8)
    mask = torch.zeros(3, 4, dtype=torch.bool)
    mask[1, :2] = True
    out = attn(tokens, mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0], tokens[0])
    torch.testing.assert_close(out[2], tokens[2])


def test_leading_batch_dims_and_permutation_equivariance():
    attn = RelationAttention(dim=8, num_heads=2)
    tokens = torch.randn(2, 3, 6, 8)
    mask = torch.rand(2, 3, 6) > 0.3
    out = attn(tokens, mask)
    assert out.shape == (2, 3, 6, 8)
    perm = torch.randperm(6)
    torch.testing.assert_close(attn(tokens[..., perm, :], mask[..., perm]), out[..., perm, :])


def test_no_token_and_no_row_give_empty_outputs():
    attn = RelationAttention(dim=8, num_heads=2)
    for shape in ((3, 0), (0, 4), (2, 0, 4), (0, 0)):
        out = attn(torch.randn(*shape, 8), torch.zeros(*shape, dtype=torch.bool))
        assert out.shape == (*shape, 8)
