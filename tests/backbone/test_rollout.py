"""Attention rollout: against the explicit matrix product, normalisation, gradients."""

import warnings

import pytest
import torch

from gaft.backbone import RandomInitWarning, attention_rollout, build_backbone


def random_attention(B: int, N: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(B, N, N, generator=gen) * 2.0, dim=-1)


def explicit_rollout(attentions):
    """Ã_L ··· Ã_1 as full matrices, newest block on the left."""
    eye = torch.eye(attentions[0].shape[-1])
    product = eye.expand_as(attentions[0])
    for attn in attentions:  # oldest first, each new block multiplies from the left
        tilde = 0.5 * attn + 0.5 * eye
        tilde = tilde / tilde.sum(-1, keepdim=True)
        product = tilde @ product
    return product


def test_three_block_toy_matches_explicit_product():
    attentions = [random_attention(2, 5, seed) for seed in range(3)]  # CLS + 2×2 patches
    a, R = attention_rollout(attentions, num_prefix_tokens=1, grid=(2, 2), out_size=None)
    A1, A2, A3 = attentions
    eye = torch.eye(5)
    t1, t2, t3 = (0.5 * A + 0.5 * eye for A in (A1, A2, A3))  # rows already sum to one
    expected = (t3 @ t2 @ t1)[:, 0, 1:]
    torch.testing.assert_close(a, expected)
    torch.testing.assert_close(a, explicit_rollout(attentions)[:, 0, 1:])
    # the order matters: the reversed product gives other weights
    assert not torch.allclose(a, (t1 @ t2 @ t3)[:, 0, 1:], atol=1e-4)
    assert R.shape == (2, 2, 2)


def test_rownorm_applies_to_unnormalised_rows():
    attentions = [random_attention(1, 5, seed) * (1.0 + seed) for seed in range(3)]  # rows sum to 1, 2, 3
    a, _ = attention_rollout(attentions, num_prefix_tokens=1, grid=(2, 2), out_size=None)
    torch.testing.assert_close(a, explicit_rollout(attentions)[:, 0, 1:])


def test_hand_computed_single_block():
    # CLS attends 0.5 to itself and 0.5 to patch 2: Ã row 0 = 0.5·[.5, 0, .5, 0, 0] + 0.5·e_0
    A = torch.eye(5)[None].clone()
    A[0, 0] = torch.tensor([0.5, 0.0, 0.5, 0.0, 0.0])
    a, R = attention_rollout([A], num_prefix_tokens=1, grid=(2, 2), out_size=None)
    torch.testing.assert_close(a, torch.tensor([[0.0, 0.25, 0.0, 0.0]]))
    torch.testing.assert_close(R, torch.tensor([[[0.0, 1.0], [0.0, 0.0]]]), atol=1e-6, rtol=0)


def test_prompt_tokens_are_skipped():
    attentions = [random_attention(3, 1 + 4 + 6, seed) for seed in range(4)]  # CLS, 4 prompts, 2×3 patches
    a, R = attention_rollout(attentions, num_prefix_tokens=5, grid=(2, 3), out_size=(14, 21))
    torch.testing.assert_close(a, explicit_rollout(attentions)[:, 0, 5:])
    assert R.shape == (3, 14, 21)


def test_minmax_and_upsampling():
    attentions = [random_attention(4, 17, seed) for seed in range(3)]
    _, grid_R = attention_rollout(attentions, 1, (4, 4), out_size=None)
    torch.testing.assert_close(grid_R.amin(dim=(1, 2)), torch.zeros(4))
    torch.testing.assert_close(grid_R.amax(dim=(1, 2)), torch.ones(4), atol=1e-6, rtol=0)
    _, R = attention_rollout(attentions, 1, (4, 4), out_size=(8, 8))
    # bilinear ×2 with align_corners=False: output pixel (1, 1) = 0.75²·g00 + 0.75·0.25·(g01 + g10) + 0.25²·g11
    g = grid_R
    expected = 0.5625 * g[:, 0, 0] + 0.1875 * (g[:, 0, 1] + g[:, 1, 0]) + 0.0625 * g[:, 1, 1]
    torch.testing.assert_close(R[:, 1, 1], expected)


def test_shape_errors():
    with pytest.raises(ValueError, match="grid"):
        attention_rollout([random_attention(1, 17, 0)], 1, (3, 3))
    with pytest.raises(ValueError, match="block 1 attention has shape"):
        attention_rollout([random_attention(1, 17, 0), random_attention(1, 10, 0)], 1, (4, 4))


def test_gradients_reach_attention_logits():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        model = build_backbone("tiny")
    model.requires_grad_(False)
    qkv = [block.attn.qkv.weight for block in model.blocks]
    for weight in qkv:
        weight.requires_grad_(True)
    out = model(torch.randn(2, 3, 224, 224), return_attention=True)
    _, R = attention_rollout(out.attentions, out.num_prefix_tokens, model.grid_size)
    target = torch.rand(2, 224, 224, generator=torch.Generator().manual_seed(0))
    ((R - target) ** 2).mean().backward()
    for weight in qkv:
        assert weight.grad is not None and weight.grad.abs().sum() > 0
